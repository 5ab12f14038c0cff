# NoMaD with the paper's / released settings (specs/method.md).
#
# Matches the official training recipe, visualnav-transformer train/config/nomad.yaml (robodhruv/
# visualnav-transformer @ dca79815b704e5aa9c6bdc3082351f9e3b2848c2), which the MetricNet paper's baselines used:
# 100 epochs, batch 256, AdamW lr 1e-4 (weight decay 0.01, torch's default there), 4 warm-up epochs then cosine,
# transformer dropout 0.1, U-Net kernel 3 with FiLM shift only (cond_predict_scale: False), EfficientNet-B0 with
# its pooled-feature dropout 0.2 and GroupNorm(C/16, eps 1e-5), 10 DDPM steps, EMA power 0.75, goal masking 0.5,
# alpha 1e-4, 4 frames of context (their context_size 3 + the current frame), distance classes 0..20, actions
# for 3 < d < 20. `metricnet-data import nomad` writes exactly this architecture for the released nomad.pth.
#
# Where we deviate, and why:
# - the learning-rate schedule steps per batch (linear warm-up over 4 epochs' batches, cosine to min_lr_ratio);
#   the original steps once per epoch (GradualWarmupScheduler + CosineAnnealingLR). Same shape, smoother.
# - amp (bfloat16) and torch.compile on CUDA: throughput only; the original trains in float32 without compile.
# - negative mining: the original draws a negative goal whenever its goal offset is sampled out of range; our
#   loader draws one with probability data.loader.negative_prob (0.05 by default).
# - data: our format-v1 datasets and their own action statistics (the original uses its data_config.yaml
#   constants, delta min (-2.5, -4), max (5, 4)); set data.loader.action_stats to keep the original space.
kind: nomad
model:
  image_size: 96
  context: 4                  # frames including the current one, oldest first
  horizon: 8
  encoding: 256
  num_layers: 4
  num_heads: 4
  ff_mult: 4
  dropout: 0.1                # transformer dropout (official: torch's default 0.1)
  goal_mask_prob: 0.5
  max_goal_dist: 20           # distance classes 0..20
  alpha: 1.0e-4               # loss = alpha * distance MSE + (1 - alpha) * diffusion MSE
  down_dims: [64, 128, 256]
  time_embed_dim: 256
  unet_kernel: 3              # official: diffusion_policy's default, NoMaD does not pass kernel_size
  unet_groups: 8
  cond_predict_scale: false   # official: FiLM without scale (a per-channel shift)
  pool_dropout: 0.2           # official: EfficientNet-B0's dropout on the pooled features (include_top)
  groupnorm_eps: 1.0e-5       # official: nn.GroupNorm's default in replace_bn_with_gn
  num_steps: 10               # DDPM, squared cosine, epsilon prediction, clipped samples
  beta_schedule: squaredcos_cap_v2
  ema_power: 0.75
  effnet: {name: efficientnet-b0}   # random init, BatchNorm -> GroupNorm
data:
  weights: null
  loader: {}                  # e.g. {negative_prob: 0.05}
train:
  epochs: 100                 # the official recipe's count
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
