# FlowNav: NoMaD's encoder plus one depth token, conditional flow matching, 10 Euler steps.
kind: flownav
model:
  image_size: 96
  context: 4
  horizon: 8
  encoding: 256
  num_layers: 4
  num_heads: 4
  ff_mult: 4
  goal_mask_prob: 0.5
  max_goal_dist: 20
  alpha: 1.0e-4
  down_dims: [64, 128, 256]
  time_embed_dim: 256
  num_steps: 10               # Euler steps
  ema_power: 0.75
  encoder: effnet             # or lite0: EfficientNet-Lite0 from the installed ImageNet weights, GroupNorm,
                              # trained end to end (no --weights-effnet file needed)
  effnet: {name: efficientnet-b0}
  depth_image_size: 224       # the current frame resized for the frozen DINOv2 ViT-S depth token
  depth: {hidden_size: 384, num_hidden_layers: 12, num_attention_heads: 6, patch_size: 14,
          pretrain_image_size: 518, mlp_ratio: 4, frozen: true,
          allow_random_frozen: false}   # training refuses frozen random tokens without --weights-depth
data:
  weights: null
  loader: {}
train:
  epochs: 30
  batch_size: 512
  lr: 1.0e-4
  weight_decay: 0.01
  warmup_epochs: 4
  seed: 0
  checkpoint_every_steps: 1000
  amp: true
  compile: true
  eval_batch_size: 256
  workers: 8
