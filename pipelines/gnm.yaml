# Any dataset in the GNM layout: <dataset>/<trajectory>/{0.jpg..., traj_data.pkl}; --name sets the dataset name.
dataset: gnm
card: gnm                   # generic card; hand-typed spacings by dataset name in manifests/gnm.yaml
rate_hz: 0.0
images:
  crop: null
  resize: null
  quality: 95
motion:
  reversals: keep
  stops: keep
  max_step_m: 2.0
  min_frames: 2
labels:
  horizon: 8
  context: 4
  strides: [1, 2, 3, 4, 5]  # indoor default; use --set labels.strides=[1,2] for outdoor data
  min_phi: 0.01
  seed: 0
  test_fraction: 0.1
store:
  sources_per_shard: 64
