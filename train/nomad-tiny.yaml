# A tiny nomad on images for the unit tests (toy data, 32-64 px): the same structure as the paper recipe with small encoders. Not for real use: see nomad-cpu.yaml.
kind: nomad
model:
  image_size: 32
  context: 4
  encoding: 32
  num_layers: 1
  num_heads: 2
  ff_mult: 2
  down_dims: [16, 32, 64]
  time_embed_dim: 32
  unet_groups: 4
  num_steps: 10
  effnet: {name: efficientnet-b0, width_coefficient: 0.25, depth_coefficient: 0.25}
data:
  weights: null
  loader: {}
train:
  epochs: 4
  batch_size: 32
  lr: 1.0e-3
  weight_decay: 0.01
  warmup_epochs: 1
  seed: 0
  checkpoint_every_steps: 0
  keep_checkpoints: 2
  eval_batch_size: 64
  workers: 0
