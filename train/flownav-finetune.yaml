# Fine-tune a FlowNav run folder (usually a released FlowNav imported with `metricnet-data import flownav`) on our
# datasets with our loaders:
#   metricnet-data train flownav --config flownav-finetune --set train.init_from=runs/flownav-released \
#       --data data/mine --out runs/flownav-ft
# The model configuration (depth_branch nomad_vint, flow_time_scale 1, 9 Euler steps, ...) and the action
# normalisation come from the init_from run, and so do the frozen depth encoder's weights (no --weights-depth);
# a model: key here overrides one setting (e.g. dropout). Optimizer, schedule, EMA and step count start fresh.
kind: flownav
model: {}
data:
  weights: null
  loader: {}                  # action_stats: taken from the init_from run unless set here
train:
  init_from: <RUN>            # required: --set train.init_from=RUN
  epochs: 10
  batch_size: 512
  lr: 1.0e-5                  # a tenth of the official 1e-4: start from trained weights without undoing them
  weight_decay: 0.01
  warmup_epochs: 1
  seed: 0
  checkpoint_every_steps: 1000
  amp: true
  compile: true
  eval_batch_size: 256
  workers: 8
