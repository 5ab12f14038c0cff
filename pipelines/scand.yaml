# SCAND (UT Austin; Spot and Jackal; campus). ROS1 bags with CompressedImage (JPEG) + Odometry.
dataset: scand
card: scand
rate_hz: 4.0                # frames resampled to this rate: nearest image to each tick (no drift)
bag:
  image_topics:             # the first candidate that has messages in a bag is used
    - {topic: /image_raw/compressed, type: sensor_msgs/msg/CompressedImage}            # Spot
    - {topic: /camera/rgb/image_raw/compressed, type: sensor_msgs/msg/CompressedImage} # Jackal
  odom_topics:
    - {topic: /odom, type: nav_msgs/msg/Odometry}                                      # Spot
    - {topic: /jackal_velocity_controller/odom, type: nav_msgs/msg/Odometry}           # Jackal
  time_source: header       # pair images and odometry by header stamps (receive: bag time)
  yaw_offset: 0.0           # radians (or "pi/2") added to the odometry yaw
  max_odom_gap_s: 0.5       # images with no odometry within this on both sides are dropped
  max_speed_mps: 5.0        # faster odometry between two samples is a jump: the trajectory is split
  robot_by_topic:           # the robot is told by the image topic the bag uses
    /image_raw/compressed: spot
    /camera/rgb/image_raw/compressed: clearpath_jackal
images:
  crop: null                # the common processing uses crop "4:3" and resize [160, 120]: set both to match it
  resize: null
  quality: 95
motion:
  reversals: split          # split (the original processing cuts at backward motion) | keep
  stops: keep
  max_gap_s: 2.0            # a gap between kept frames longer than this splits
  min_frames: 2
labels:
  horizon: 8
  context: 4
  strides: [1, 2]           # outdoor campus: up to 2 (paper); the released code used 1-3
  min_phi: 0.01
  seed: 0
  test_fraction: 0.1
store:
  sources_per_shard: 1
