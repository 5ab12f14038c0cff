"""The robot the project assumes, and how it is driven: the one home of each of these numbers.

Every other module reads them from here (``tests/test_structure.py`` refuses a numeric literal for the radius or
T_W anywhere else):

* ``ROBOT_RADIUS_M``: the disc footprint (a TurtleBot 4). Synthesis plans with it unless the pipeline's
  ``nav.robot_radius_m`` says otherwise (``sim.navgrid.DEFAULT_NAV``); a benchmark episode records the radius it
  was planned for, and the closed loop scores it with that disc (``evaluation.sim_world.episode_robot_radius``).
* ``V_MAX``, ``W_MAX``, ``RATE_HZ``: NoMaD's deployment limits and control frequency (``eval sim --v-max --w-max
  --rate``; ``evaluation.controllers.ControlConfig``).
* ``CONSTANT_PHI``: the community's hand-tuned scale v_max / f, metres per normalised waypoint unit: the constant
  scale of the benchmark (``--scale constant``) and the constant baseline of MetricNet's training metrics.
* ``TARGET_INDEX``: T_W, the 0-based index of the last executed waypoint (position control drives through
  waypoints 0..T_W, velocity control steers at waypoint T_W); ``METRICNAV_VELOCITY_TARGET_INDEX``: the T_W the
  paper runs MetricNav with under velocity control.
"""

from __future__ import annotations

ROBOT_RADIUS_M = 0.17  # TurtleBot 4 footprint

V_MAX = 0.2  # m/s
W_MAX = 0.4  # rad/s
RATE_HZ = 4.0  # control frequency f
CONSTANT_PHI = V_MAX / RATE_HZ  # 0.05 m

TARGET_INDEX = 3  # T_W
METRICNAV_VELOCITY_TARGET_INDEX = 1
