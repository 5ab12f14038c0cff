# Fine-tune a NoMaD run folder (usually the authors' nomad.pth imported with `metricnet-data import nomad`) on our
# datasets with our loaders:
#   metricnet-data train nomad --config nomad-finetune --set train.init_from=runs/nomad-released \
#       --data data/mine --out runs/nomad-ft
# The model configuration and the action normalisation come from the init_from run (models.nomad.model / released.py
# give the official architecture), so the U-Net keeps predicting in the space it was trained in; a model: key
# here overrides one setting (e.g. dropout). Optimizer, schedule, EMA and step count start fresh.
kind: nomad
model: {}
data:
  weights: null
  loader: {}                  # action_stats: taken from the init_from run unless set here
train:
  init_from: <RUN>            # required: --set train.init_from=RUN
  epochs: 10
  batch_size: 256
  lr: 1.0e-5                  # a tenth of the official 1e-4: start from trained weights without undoing them
  weight_decay: 0.01
  warmup_epochs: 1
  seed: 0
  checkpoint_every_steps: 1000
  amp: true
  compile: true
  eval_batch_size: 256
  workers: 8
