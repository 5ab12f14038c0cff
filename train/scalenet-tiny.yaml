# A tiny scalenet on images for the unit tests (toy data, 32-64 px): the same structure as the paper recipe with small encoders. Not for real use: see scalenet-cpu.yaml.
kind: scalenet
model:
  image_size: 64
  d_model: 64
  num_layers: 2
  num_heads: 2
  ff_dim: 128
  dropout: 0.0
  loss_lambda: 1.0e-3
  use_depth: false            # no random frozen depth tokens (the loop refuses them without --weights-depth)
  effnet: {name: efficientnet-b0, width_coefficient: 0.25, depth_coefficient: 0.25}   # 2 x 2 x 320 tokens
  depth: {hidden_size: 32, num_hidden_layers: 1, num_attention_heads: 2, patch_size: 16, pretrain_image_size: 64,
          mlp_ratio: 2, frozen: true}                                                     # 4 x 4 tokens
data:
  weights: null
  loader: {}
baselines:
  constant_phi: 0.05
train:
  epochs: 6
  batch_size: 32
  lr: 2.0e-3
  weight_decay: 0.01
  seed: 0
  checkpoint_every_steps: 0
  keep_checkpoints: 2
  eval_batch_size: 64
  workers: 0
