name: scand
robot: spot_or_jackal       # inferred per bag from the topic names
environment: mixed          # campus, indoor and outdoor
camera:
  model: pinhole
  intrinsics: null
licence: "see the SCAND release page (not verified offline)"
download: "https://www.cs.utexas.edu/~xiao/SCAND/SCAND.html (ROS1 .bag files)"
expected_layout: |
  *.bag (ROS1, noetic message store)
    /image_raw/compressed (Spot) or /camera/rgb/image_raw/compressed (Jackal): sensor_msgs/CompressedImage JPEG
    /odom (Spot) or /jackal_velocity_controller/odom (Jackal): nav_msgs/Odometry
  The common processing centre-crops to 4:3 and stores 160x120 (pipeline images.crop / images.resize).
metric_waypoint_spacing: 0.38
