# NoMaD for CPUs (the demo, tests): the paper's structure on cached, frozen ImageNet EfficientNet-Lite0 features
# (installed with the package). Deviations from train/nomad.yaml: Lite0 frozen and cached (to stride 16) instead
# of a B0 trained from scratch, the goal fused late (current and goal feature maps side by side) instead of at
# pixel level, a smaller transformer and U-Net. See docs/experiments.md and models/feature_policy.py.
kind: nomad
model:
  context: 4
  encoding: 128
  num_layers: 2
  num_heads: 4
  ff_mult: 2
  dropout: 0.1
  down_dims: [32, 64, 128]
  time_embed_dim: 64
  unet_groups: 8
  num_steps: 10
  alpha: 2.0e-3               # distance-loss weight: 1e-4 (the paper) leaves the distance head at chance in a CPU run
  # Lite0 stopped at stride 16 (112 ch, 8x6 cells) and the goal fused by convolutions: against the trunk's 4x3
  # cells with a 1x1 fusion, a held-out path error 0.70 vs 0.84 of going straight's 0.91 (docs/experiments.md)
  features: {encoder: lite0, input_size: [128, 96], layer: stride16, goal_fusion: conv, obs_channels: 32,
             goal_channels: 64}
data:
  weights: null
  loader: {}
train:
  epochs: 12
  batch_size: 64
  lr: 1.0e-3
  weight_decay: 0.01
  warmup_epochs: 1
  min_lr_ratio: 0.05
  seed: 0
  checkpoint_every_steps: 0
  keep_checkpoints: 2
  eval_batch_size: 256
  workers: 0
  # the forward in bf16 where the CPU has it natively (AVX-512 BF16, AMX; fp32 elsewhere): faster steps, the
  # same held-out figures within their seed-to-seed spread (benchmarks/train.py)
  autocast: bf16
  # torch.compile of the training network (--set train.cpu_compile=default): at one thread a training (the demo's
  # setting) its step measured 0.87-2.5x eager's (2-core machine under load), its first compile takes 4-15 min
  # with a cold Inductor cache and about 30 s with a filled one; one epoch side by side took 424 s compiled (warm
  # cache) against 397 s eager, the same held-out loss: eager by default (benchmarks/train_compile.py)
  cpu_compile: none
