name: gostanford
robot: turtlebot2
environment: indoor
camera:
  model: fisheye            # centre-cropped to 4:3 but not undistorted
  intrinsics: null
licence: "see the GONet / GoStanford release (not verified offline)"
download: "GoStanford2 'modified' as distributed for GNM training (GNM layout)"
expected_layout: |
  <trajectory>/0.jpg ... (T-1).jpg
  <trajectory>/traj_data.pkl     {"position": (T, 2), "yaw": (T,) or (T, 1)}
  <splits>/go_stanford/{train,test}/traj_names.txt
metric_waypoint_spacing: 0.12
