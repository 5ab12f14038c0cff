# Synthetic trajectories (metricnet-data synth). Paper: 20 trajectories per scene, double-sphere fisheye,
# camera height U(0.25, 1.0) m, 0.10 m spacing for MetricNet data, 0.25 m for policy data, no stairs.
dataset: null               # default: sim-<scenes>
image_size: [160, 120]      # width, height; --image-size WxH (4:3 like the 640x480 reference: no crop later)
jpeg_quality: 90            # frames are encoded once with OpenCV at this quality
speed_mps: 0.5              # time stamps: arc length / speed (rate_hz = speed / spacing)
scene_up: y                 # up axis of .glb scenes (glTF and Habitat scenes are y-up)
camera:                     # drawn per trajectory, recorded in the camera attribute
  model: double_sphere      # double_sphere | equidistant | pinhole
  xi: [0.0, 1.0]            # uniform
  alpha: 0.0
  focal_mean: 364.8         # px at reference_size, scaled by image width / reference width (square pixels)
  focal_std: 20.0
  reference_size: [640, 480]
  height_m: [0.25, 1.0]     # optical centre above the floor, uniform
  pitch_deg: [0.0, 0.0]
  max_fov_deg: 180.0        # rays further than half of this from the axis are black with depth 0
depth:
  store: float16            # float16 (metres) | uint16_mm | none; range along the ray (see sim/camera.py)
render:
  antialias: true           # re-cast triangle-boundary pixels with 4 sub-pixel rays
  batch: 64                 # poses per renderer call
  threads: null             # null: cores / workers
nav:
  cell_m: 0.05
  robot_radius_m: 0.17      # TurtleBot 4 footprint
  margin_m: 0.05
  floor_clearance_m: 0.05
  obstacle_top_m: 1.1       # above the highest camera
  min_geodesic_m: 7.5
  max_geodesic_m: 30.0
  max_height_range_m: 0.05  # stairs excluded
  # training paths: clearance (default) = prefer room to the walls: a cell within cost_clearance_m of the
  # clearance limit costs up to 1 + cost_weight times its length; geodesic = plain shortest paths (hug walls);
  # mixed = each path draws one of the two (the scalenet purpose's default, below).
  # Why clearance by default: docs/benchmark.md. Benchmark episodes always use BENCHMARK_NAV (below).
  path_cost: clearance
  cost_clearance_m: 0.6
  cost_weight: 3.0
  smoothing_m: 0.4
plan_tries: 10
procedural: {}              # overrides of the generator's parameters (sim/scenes.py DEFAULT_PARAMS)
purposes:
  # MetricNet data: half the paths geodesic (straight runs along walls), half clearance-keeping (curves), so the
  # path's shape says nothing about its scale and the network must read it from the image (docs/experiments.md)
  scalenet: {spacing_m: 0.10, nav: {path_cost: mixed}}
  policy: {spacing_m: 0.25}
  # the paper's benchmark: plain geodesic shortest paths for a 0.17 m robot (no margin, no smoothing),
  # "shortest paths that force the robot to navigate near walls" (sim/navgrid.py BENCHMARK_NAV)
  benchmark: {spacing_m: 0.25, nav: {path_cost: geodesic, margin_m: 0.0, smoothing_m: 0.0}}
labels:
  horizon: 8
  context: 4
  strides: [1, 2, 3, 4, 5, 6, 7, 8, 9, 10]
  min_phi: 0.01
  seed: 0
  test_fraction: 0.1
store:
  sources_per_shard: 1
