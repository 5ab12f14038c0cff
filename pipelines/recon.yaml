# RECON (Clearpath Jackal, off-road). One HDF5 file per trajectory; JPEG frames copied byte for byte.
dataset: recon
card: recon                 # manifests/recon.yaml: robot, camera, environment, hand-typed spacing
rate_hz: 4.0                # not documented by the release ("roughly 3-4 Hz"); frames carry no time stamps
keys:
  image: images/rgb_left    # fixed-length zero-padded |S<n> JPEG strings
  position: jackal/position # (T, 3); x, y kept
  yaw: jackal/yaw
collision_keys: [collision/any]   # frames from the first collision on are never segment targets
extras:                     # cheap per-frame arrays kept beside the frames ('/' becomes '_')
  - jackal/linear_velocity
  - jackal/angular_velocity
  - commands/linear_velocity
  - commands/angular_velocity
  - collision/any
  - collision/physical
  - collision/close
  - collision/flipped
  - collision/stuck
  - collision/outside_geofence
images:
  crop: null                # e.g. "4:3" to centre-crop (frames are then decoded and encoded once)
  resize: null              # e.g. [160, 120] (width, height)
  quality: 95               # JPEG quality, used only when frames are re-encoded
motion:
  reversals: keep           # keep | split (split cuts at backward steps; both ends of a cut are kept)
  stops: keep               # keep | split (stationary segments are excluded by labels.min_phi anyway)
  max_step_m: 2.0           # a jump longer than this between two frames splits the trajectory
  min_frames: 2
labels:
  horizon: 8
  context: 4
  strides: [1, 2]           # outdoor: up to 2 (paper); the released code used 1-5
  min_phi: 0.01
  seed: 0
  test_fraction: 0.1
store:
  sources_per_shard: 4
