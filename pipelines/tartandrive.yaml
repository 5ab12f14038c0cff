# TartanDrive (CMU ATV, off-road). ROS1 bags with raw Image (bgr8 assumed by others; we read msg.encoding/step).
dataset: tartandrive
card: tartandrive
rate_hz: 4.0
bag:
  image_topics:
    - {topic: /multisense/left/image_rect_color, type: sensor_msgs/msg/Image}
  odom_topics:
    - {topic: /odometry/filtered_odom, type: nav_msgs/msg/Odometry}
  time_source: header
  yaw_offset: pi/2          # the odometry frame's forward axis differs from the vehicle's (common processing)
  max_odom_gap_s: 0.5
  max_speed_mps: 20.0
images:
  crop: null
  resize: null
  quality: 95               # raw frames are encoded once with this quality
motion:
  reversals: split          # split (the original processing cuts at backward motion) | keep
  stops: keep
  max_gap_s: 2.0
  min_frames: 2
labels:
  horizon: 8
  context: 4
  strides: [1, 2]           # outdoor: up to 2 (paper); the released code used 1
  min_phi: 0.01
  seed: 0
  test_fraction: 0.1
store:
  sources_per_shard: 1
