"""Small scenes with known geometry for the simulator tests."""

from __future__ import annotations

import numpy as np

from metricnet_data.sim.scene_mesh import BOX_CORNERS, BOX_FACES, Scene

WALL_COLORS = {  # by the inward normal of the wall
    "+x": (200, 40, 40),  # the wall at x = -a (seen when looking back)
    "-x": (40, 200, 40),  # the wall at x = +a (straight ahead at yaw 0)
    "+y": (40, 40, 200),  # the wall at y = -b (the robot's right at yaw 0)
    "-y": (220, 220, 40),  # the wall at y = +b (the robot's left at yaw 0)
    "+z": (128, 128, 128),  # floor
    "-z": (250, 250, 250),  # ceiling
}


def box_room(a: float = 3.0, b: float = 2.0, c: float = 2.5) -> Scene:
    """The inside of the box [-a, a] x [-b, b] x [0, c] (normals pointing in), one colour per wall."""
    lo, hi = np.array([-a, -b, 0.0]), np.array([a, b, c])
    v = lo + BOX_CORNERS * (hi - lo)
    f = BOX_FACES[:, ::-1].copy()  # inward
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    cols = []
    for ni in n:
        k = int(np.argmax(np.abs(ni)))
        key = ("+" if ni[k] > 0 else "-") + "xyz"[k]
        cols.append(WALL_COLORS[key])
    return Scene(v, f, np.array(cols, np.uint8), spec={"kind": "test-box", "a": a, "b": b, "c": c})


def analytic_range(origin: np.ndarray, dirs: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    """Distance along unit rays from a point inside the box to its walls."""
    lo, hi = np.array([-a, -b, 0.0]), np.array([a, b, c])
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = (hi - origin) / dirs
        t_lo = (lo - origin) / dirs
    t = np.where(dirs > 0, t_hi, np.where(dirs < 0, t_lo, np.inf))
    return t.min(axis=-1)
