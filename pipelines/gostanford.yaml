# GoStanford2 ("modified", TurtleBot2, indoor), shipped in the GNM layout (images centre-cropped to 4:3).
dataset: gostanford
card: gostanford
rate_hz: 0.0                # no time stamps in the layout; 0 = time is the frame index
images:
  crop: null
  resize: null
  quality: 95
motion:
  reversals: keep
  stops: keep
  max_step_m: 1.0
  min_frames: 2
labels:
  horizon: 8
  context: 4
  strides: [1, 2, 3, 4, 5]  # indoor: 1-5 (the released code used 1-10)
  min_phi: 0.01
  seed: 0
  test_fraction: 0.1
store:
  sources_per_shard: 64     # trajectory folders are small
