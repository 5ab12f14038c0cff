name: gnm
robot: ""
environment: ""
camera:
  model: unknown
licence: "that of the dataset converted"
download: "any dataset processed by the GNM / ViNT / NoMaD scripts"
expected_layout: |
  <dataset>/<trajectory>/0.jpg ... (T-1).jpg and traj_data.pkl (restricted unpickler: plain data only)
  <splits>/<dataset>/{train,test}/traj_names.txt (optional, --splits)
metric_waypoint_spacing: null
metric_waypoint_spacing_by_name:   # hand-typed constants of the community's training code, by dataset name
  recon: 0.25
  scand: 0.38
  tartan_drive: 0.72
  go_stanford: 0.12
  sacson: 0.255
  cory_hall: 0.06
  seattle: 0.35
