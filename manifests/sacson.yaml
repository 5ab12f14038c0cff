name: sacson
robot: turtlebot_class
environment: indoor
camera:
  model: spherical          # RICOH THETA dual-fisheye / equirectangular
  intrinsics: null
licence: "see the SACSoN / HuRoN release page (not verified offline)"
download: "https://sites.google.com/view/sacson-review/huron-dataset (ROS1 bags, one per chunk)"
expected_layout: |
  Dec-06-2022-bww8/00000001.bag ...
    /fisheye_image/compressed: sensor_msgs/CompressedImage
    /odometry: nav_msgs/Odometry (wheel odometry)
metric_waypoint_spacing: 0.255
