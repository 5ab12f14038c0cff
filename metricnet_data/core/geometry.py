"""SE(2) helpers. Convention: the local frame of a pose has x forward and y to the left."""

from __future__ import annotations

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a, dtype=np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def rotation(yaw: float | np.ndarray) -> np.ndarray:
    """2x2 rotation matrix (or a stack of them) for yaw in radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def to_local(points: np.ndarray, origin: np.ndarray, yaw: float | np.ndarray) -> np.ndarray:
    """Express world points (..., 2) in the frame of the pose (origin, yaw): x forward, y left.

    ``origin`` (..., 2) and ``yaw`` (...) broadcast against the points, so many frames go in one call."""
    d = np.asarray(points, dtype=np.float64) - np.asarray(origin, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    x = c * d[..., 0] + s * d[..., 1]
    y = -s * d[..., 0] + c * d[..., 1]
    return np.stack([x, y], axis=-1)


def to_world(points: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    """Inverse of :func:`to_local`."""
    p = np.asarray(points, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    x = c * p[..., 0] - s * p[..., 1] + origin[0]
    y = s * p[..., 0] + c * p[..., 1] + origin[1]
    return np.stack([x, y], axis=-1)


def yaw_from_quaternion(x: np.ndarray, y: np.ndarray, z: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Heading (rotation about z) of unit quaternions (x, y, z, w)."""
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def step_lengths(points: np.ndarray) -> np.ndarray:
    """Lengths of consecutive steps of a polyline (..., N, 2) -> (..., N-1)."""
    return np.linalg.norm(np.diff(points, axis=-2), axis=-1)


def path_length(points: np.ndarray) -> float:
    return float(step_lengths(points).sum())
