# FlowNav with the paper's / released settings (specs/method.md): NoMaD's encoder plus one DINOv2 depth token,
# conditional flow matching.
#
# Matches the official training recipe, utn-air/flownav flownav/config/flownav.yaml and flownav/training/train.py,
# as the MetricNet benchmark runs it (utn-air/metricnet @ 6feb0a726964e89e1677af23539f668cc736d4b1:
# metricnet/config/flownav.yaml, models/nomad/nomad_vint.py, benchmark/evaluator_utils.py): 30 epochs, batch 512,
# AdamW lr 1e-4 (weight decay 0.01, torch's default there), 4 warm-up epochs then cosine, transformer dropout 0.1,
# U-Net kernel 3 with FiLM shift only (cond_predict_scale: False), EfficientNet-B0 with its pooled-feature
# dropout 0.2 and GroupNorm(C/16, eps 1e-5), EMA power 0.75, goal masking 0.5, alpha 1e-4, 4 frames of context
# (context_size 3 + the current frame), distance classes 0..20, actions for 3 < d < 20; flow matching with
# sigma 0 (torchcfm ConditionalFlowMatcher), the U-Net given t in [0, 1] itself (flow_time_scale 1), sampled by
# Euler over torch.linspace(0, 1, 10) (9 steps). The depth token is NoMaD_ViNT's (depth_branch nomad_vint): the
# frozen Depth-Anything-V2 ViT-S/14 on the current frame zero-padded 96 -> 98, its block-11 patch tokens after
# the final LayerNorm (dino_layer_idx [2, 5, 8, 11], the last used), AdaptiveAvgPool1d(64) over the 49 tokens,
# Linear(384 * 64 -> 256); token order [obs_1..obs_4, depth, goal]; NoMaD_ViNT's goal-masked average.
# `metricnet-data import flownav` writes exactly this architecture for a released FlowNav checkpoint.
#
# Where we deviate, and why:
# - the learning-rate schedule steps per batch (linear warm-up over 4 epochs' batches, cosine to min_lr_ratio);
#   the original steps once per epoch (GradualWarmupScheduler + CosineAnnealingLR). Same shape, smoother.
# - amp (bfloat16) and torch.compile on CUDA: throughput only; the original trains in float32 without compile.
# - the distance loss is the MSE over the samples whose goal is not masked; the original multiplies the batch
#   mean (masked samples included) by mean(unmasked) / (0.01 + mean(unmasked)).
# - sampling clamps the final actions to [-1, 1] (as our NoMaD does); the original leaves them unclamped.
# - negative mining: the original draws a negative goal whenever its goal offset is sampled out of range; our
#   loader draws one with probability data.loader.negative_prob (0.05 by default).
# - data: our format-v1 datasets and their own action statistics (the original uses its data_config.yaml
#   constants, delta min (-2.5, -4), max (5, 4)); set data.loader.action_stats to keep the original space.
# - the depth weights are not downloaded: pass --weights-depth depth_anything_v2_vits.pth (training refuses
#   frozen random depth tokens otherwise), as the original loads depth.weights_path.
kind: flownav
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
  alpha: 1.0e-4               # loss = alpha * distance MSE + (1 - alpha) * flow-matching MSE
  down_dims: [64, 128, 256]
  time_embed_dim: 256
  unet_kernel: 3              # official: diffusion_policy's default, FlowNav does not pass kernel_size
  unet_groups: 8
  cond_predict_scale: false   # official: FiLM without scale (a per-channel shift)
  pool_dropout: 0.2           # official: EfficientNet-B0's dropout on the pooled features (include_top)
  groupnorm_eps: 1.0e-5       # official: nn.GroupNorm's default in replace_bn_with_gn
  num_steps: 9                # Euler steps: official odeint over torch.linspace(0, 1, 10)
  flow_time_scale: 1.0        # official: the U-Net's sinusoidal embedding of t in [0, 1] itself
  ema_power: 0.75
  effnet: {name: efficientnet-b0}   # random init, BatchNorm -> GroupNorm
  depth_branch: nomad_vint    # official NoMaD_ViNT depth token (see above)
  depth_layer: 11             # official: dino_layer_idx.vits [2, 5, 8, 11], get_intermediate_layers(...)[-1]
  depth_pool: 64              # official: pool_dim
  depth_image_size: 98        # official: F.pad(frame, (1, 1, 1, 1)): 96 -> 98, 7 x 7 patches of 14
  depth: {hidden_size: 384, num_hidden_layers: 12, num_attention_heads: 6, patch_size: 14,
          pretrain_image_size: 518, mlp_ratio: 4, frozen: true,
          allow_random_frozen: false}   # training refuses frozen random tokens without --weights-depth
data:
  weights: null
  loader: {}
train:
  epochs: 30                  # official: 30
  batch_size: 512             # official: 512
  lr: 1.0e-4
  weight_decay: 0.01
  warmup_epochs: 4
  seed: 0
  checkpoint_every_steps: 1000
  amp: true
  compile: true
  eval_batch_size: 256
  workers: 8
