# SACSoN / HuRoN (UC Berkeley, indoor; RICOH THETA spherical camera). ROS1 bags, one per chunk.
dataset: sacson
card: sacson
rate_hz: 3.0                # the policy authors recommend about 3 frames per second
bag:
  image_topics:
    - {topic: /fisheye_image/compressed, type: sensor_msgs/msg/CompressedImage}
  odom_topics:
    - {topic: /odometry, type: nav_msgs/msg/Odometry}
  time_source: header
  yaw_offset: 0.0
  max_odom_gap_s: 0.5
  max_speed_mps: 2.0
images:
  crop: null
  resize: null
  quality: 95
motion:
  reversals: split          # split (the original processing cuts at backward motion) | keep
  stops: keep
  max_gap_s: 3.0
  min_frames: 2
labels:
  horizon: 8
  context: 4
  strides: [1, 2, 3, 4, 5]  # indoor: 1-5
  min_phi: 0.01
  seed: 0
  test_fraction: 0.1
store:
  sources_per_shard: 1
