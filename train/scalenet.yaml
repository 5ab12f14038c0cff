# MetricNet (`scalenet`) with the paper's settings (specs/method.md). Override any key with --set a.b=value.
kind: scalenet
model:
  image_size: 224            # 4:3 centre crop -> 224 x 224, ImageNet normalisation
  horizon: 8
  d_model: 384
  num_layers: 3
  num_heads: 6
  ff_dim: 1536
  dropout: 0.1
  loss_lambda: 1.0e-3        # loss = lambda * MSE in millimetres
  use_depth: true
  encoder: effnet            # or lite0: EfficientNet-Lite0 from the installed ImageNet weights (BatchNorm kept,
                             # trained end to end; 7 x 7 x 1280 tokens at 224 as B0), no --weights-effnet file
  effnet: {name: efficientnet-b0}   # 7 x 7 x 1280 tokens at 224
  depth:                      # Depth-Anything-V2 ViT-S/14 encoder: 16 x 16 tokens of 384 at 224
    hidden_size: 384
    num_hidden_layers: 12
    num_attention_heads: 6
    patch_size: 14
    pretrain_image_size: 518
    mlp_ratio: 4
    frozen: true              # the paper; the released code trains it
    allow_random_frozen: false  # training refuses frozen random tokens without --weights-depth
data:
  weights: null               # per-dataset sampling weights for several --data folders
  loader: {}                  # extra keyword arguments for MetricNetDataset
baselines:
  constant_phi: 0.05          # hand-tuned v_max / f: NoMaD's 0.2 m/s at 4 Hz
train:
  epochs: 15
  batch_size: 1024
  lr: 1.0e-4
  weight_decay: 0.01
  warmup_epochs: 0
  min_lr_ratio: 0.0
  seed: 0
  checkpoint_every_steps: 500
  keep_checkpoints: 3
  amp: true                   # bf16 autocast on CUDA
  compile: true               # torch.compile on CUDA
  eval_batch_size: 256
  workers: 8
