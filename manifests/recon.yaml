# Dataset card: RECON. Facts from ../shared/specs/datasets.md; licence and URL not checked from this machine.
name: recon
robot: clearpath_jackal
environment: outdoor
camera:
  model: pinhole            # stereo pair; the left image is used
  width: 640
  height: 480
  intrinsics: null          # not shipped with the navigation keys
licence: "see the RECON release page (not verified offline)"
download: "https://sites.google.com/view/recon-robot (recon_release/*.hdf5)"
expected_layout: |
  recon_release/jackal_2019-12-19-14-24-48_0_r00.hdf5 ...   one file per trajectory
    images/rgb_left      |S<n> zero-padded JPEG strings, 640x480
    jackal/position      (T, 3) metres, odometry frame
    jackal/yaw           (T,) radians
    collision/{any,physical,close,flipped,stuck,outside_geofence}, commands/*, jackal/*_velocity, gps/*, imu/*
rate_hz: "roughly 3-4 Hz (undocumented)"
metric_waypoint_spacing: 0.25   # the community's hand-typed constant; ingest measures and prints the real one
