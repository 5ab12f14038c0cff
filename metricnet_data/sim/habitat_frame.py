"""Habitat's world frame and ours: the one place positions, headings and fisheye principal points are converted.

Habitat (habitat-sim) is y-up: x right, y up, the agent looks along its local -z. Ours is z-up with the robot
looking along its +x (``sim/camera.py``). Positions map as (x, y, z) = (x_h, -z_h, y_h), the same rotation
``load_glb`` applies to a y-up glTF file, so a point keeps its place on the mesh whichever way Habitat stages it:

* a bare ``.glb`` (Matterport3D / HM3D scans) is staged z-up (``up`` [0, 0, 1], ``front`` [0, 1, 0]): Habitat
  rotates the file's (x, y, z) to (x, z, -y), and ``from_habitat`` gives back the file's own coordinates, i.e.
  those of ``load_scene(path, up="z")``;
* a y-up file staged unrotated (a stage config with ``up`` [0, 1, 0], ``front`` [0, 0, -1]) is Habitat's world
  as it is, and ``from_habitat`` gives the coordinates of ``load_scene(path, up="y")``.

Headings: an agent state's rotation is a unit quaternion, stored (x, y, z, w) in this order (Habitat's
``quat_from_coeffs`` / the coefficient order of its quaternions). A heading yaw psi (ours, about +z, 0 = +x) is
the rotation by psi - pi/2 about Habitat's +y: that turns -z_h (Habitat's forward) onto our (cos psi, sin psi).

Fisheye principal point: Habitat's double-sphere shader subtracts ``principal_point_offset`` from
``gl_FragCoord.xy`` (OpenGL window coordinates: pixel centres at +0.5, rows counted from the bottom); ours has
pixel centres at integers and rows counted from the top, so (cx, cy) = (ppo_x - 0.5, H - 0.5 - ppo_y).
"""

from __future__ import annotations

import math

import numpy as np


def to_habitat(xyz: np.ndarray) -> np.ndarray:
    """Our z-up points (..., 3) -> Habitat's y-up world: (x_h, y_h, z_h) = (x, z, -y)."""
    p = np.asarray(xyz, dtype=np.float64)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], -1)


def from_habitat(p: np.ndarray) -> np.ndarray:
    """Habitat's y-up world points (..., 3) -> ours: (x, y, z) = (x_h, -z_h, y_h)."""
    p = np.asarray(p, dtype=np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], -1)


def habitat_angle(yaw) -> np.ndarray:
    """Our heading(s) -> the rotation angle about Habitat's +y (radians)."""
    return np.asarray(yaw, dtype=np.float64) - math.pi / 2.0


def habitat_quaternion(yaw) -> np.ndarray:
    """Our heading(s) (...,) -> Habitat agent rotations (..., 4) as (x, y, z, w) unit quaternions."""
    half = 0.5 * habitat_angle(yaw)
    z = np.zeros_like(half)
    return np.stack([z, np.sin(half), z, np.cos(half)], -1)


def rotate(q_xyzw: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions (..., 4) given as (x, y, z, w)."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    u, w = q[..., :3], q[..., 3:4]
    v = np.broadcast_to(np.asarray(v, dtype=np.float64), u.shape)
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def yaw_from_habitat_quaternion(q_xyzw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Habitat agent rotations (..., 4) (x, y, z, w; normalised here) -> (our heading in (-pi, pi], tilt).

    The heading is that of the rotated forward axis (-z_h) projected on the floor; ``tilt`` is the angle (radians)
    between the rotated up axis and the vertical: 0 for the pure turns about +y that benchmark agents make."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / np.where(n > 0, n, 1.0)
    fwd = from_habitat(rotate(q, np.array([0.0, 0.0, -1.0])))
    up = from_habitat(rotate(q, np.array([0.0, 1.0, 0.0])))
    yaw = np.arctan2(fwd[..., 1], fwd[..., 0])
    tilt = np.arccos(np.clip(up[..., 2], -1.0, 1.0))
    return yaw, tilt


def habitat_principal_point(cx: float, cy: float, height: int) -> list[float]:
    """Our principal point (pixel centres at integers, rows down) -> Habitat's ``principal_point_offset``."""
    return [float(cx) + 0.5, float(height) - 0.5 - float(cy)]


def principal_point_from_habitat(ppo, height: int) -> tuple[float, float]:
    """Habitat's ``principal_point_offset`` (x, y in OpenGL window coordinates) -> our (cx, cy)."""
    return float(ppo[0]) - 0.5, float(height) - 0.5 - float(ppo[1])
