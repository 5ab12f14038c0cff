name: tartandrive
robot: yamaha_atv
environment: outdoor
camera:
  model: pinhole            # multisense left, rectified
  width: 1024
  height: 512
  intrinsics: null
licence: "see the TartanDrive release (not verified offline)"
download: "https://github.com/castacks/tartan_drive (tar.gz archives of ROS1 bags, about 100 GB each)"
expected_layout: |
  *.bag (ROS1)
    /multisense/left/image_rect_color: sensor_msgs/Image, about 20 Hz (encoding read from msg.encoding)
    /odometry/filtered_odom: nav_msgs/Odometry, 50 Hz; yaw + pi/2 (pipeline bag.yaw_offset)
    other topics (/cmd, imu, height maps, racepak custom types) are ignored
metric_waypoint_spacing: 0.72
