# MetricNet for CPUs (the demo, tests): the paper's structure on cached, frozen ImageNet EfficientNet-Lite0
# features (installed with the package; no download). Deviations from the paper recipe (train/scalenet.yaml):
# Lite0 instead of B0 (its trunk frozen and cached, its 1x1 head trained from the pretrained values), the frame
# at its own 4:3 size (128x96 -> 4 x 3 tokens) instead of a 224 square, no depth tokens (no depth weights
# install with the package; pass --weights-depth with a B0 recipe for them), a smaller transformer, and a
# log-phi loss (errors relative to the scale). See docs/experiments.md.
kind: scalenet
model:
  d_model: 128
  num_layers: 2
  num_heads: 4
  ff_dim: 256
  dropout: 0.1
  loss: log_mse
  use_depth: false
  features: {encoder: lite0, input_size: [128, 96]}
data:
  weights: null
  loader: {}
baselines:
  constant_phi: 0.05
train:
  epochs: 5
  batch_size: 64
  lr: 5.0e-4
  weight_decay: 0.05
  warmup_epochs: 0.5
  min_lr_ratio: 0.05
  seed: 0
  checkpoint_every_steps: 0
  keep_checkpoints: 2
  eval_batch_size: 256
  workers: 0
  # the forward in bf16 where the CPU has it natively (AVX-512 BF16, AMX; fp32 elsewhere): faster steps, the
  # same held-out figures within their seed-to-seed spread (benchmarks/train.py)
  autocast: bf16
  # torch.compile of the training network (--set train.cpu_compile=default) gives MetricNet's step 0.56-0.97x
  # eager's here and costs minutes of compile with a cold cache: eager (benchmarks/train_compile.py)
  cpu_compile: none
  # noise on the input waypoints, sigma ~ U(0, 0.1) per sample: the closed loop feeds a policy's (or the expert's)
  # waypoints, not recorded paths; measured on the demo benchmark (oracle policy, position control, 8 unseen
  # episodes): 0.95 of the topomap with it, 0.76 without (docs/experiments.md)
  waypoint_noise: 0.1
