# NoMaD with the paper's / released settings (specs/method.md).
kind: nomad
model:
  image_size: 96
  context: 4                  # frames including the current one, oldest first
  horizon: 8
  encoding: 256
  num_layers: 4
  num_heads: 4
  ff_mult: 4
  goal_mask_prob: 0.5
  max_goal_dist: 20           # distance classes 0..20
  alpha: 1.0e-4               # loss = alpha * distance MSE + (1 - alpha) * diffusion MSE
  down_dims: [64, 128, 256]
  time_embed_dim: 256
  num_steps: 10               # DDPM, squared cosine, epsilon prediction, clipped samples
  beta_schedule: squaredcos_cap_v2
  ema_power: 0.75
  effnet: {name: efficientnet-b0}   # random init, BatchNorm -> GroupNorm
data:
  weights: null
  loader: {}                  # e.g. {negative_prob: 0.05}
train:
  epochs: 30
  batch_size: 256
  lr: 1.0e-4
  weight_decay: 0.01
  warmup_epochs: 4
  seed: 0
  checkpoint_every_steps: 1000
  amp: true
  compile: true
  eval_batch_size: 256
  workers: 8
