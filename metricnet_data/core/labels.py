"""Segment labels: the metric scale phi_gt, normalised trajectories and action deltas.

Definitions follow ``specs/method.md``: the waypoints of a segment are the ``horizon`` future poses
``t + k*stride`` (k = 1..horizon) in the local frame of the current pose ``t``; phi_gt is the mean of the
``horizon`` step lengths starting at the current pose (origin -> wp1 -> ... -> wp_horizon).
"""

from __future__ import annotations

import numpy as np

from .geometry import to_local

PHI_DEFINITION = "mean of the T_A step lengths from the current pose through the T_A future waypoints (metres)"


def local_waypoints(position: np.ndarray, yaw: np.ndarray, t: int, stride: int, horizon: int) -> np.ndarray:
    """Future waypoints (horizon, 2) of frame t at the given stride, in the local frame of frame t."""
    idx = t + stride * np.arange(1, horizon + 1)
    return to_local(position[idx], position[t], float(yaw[t]))


def phi_from_waypoints(waypoints: np.ndarray) -> np.ndarray:
    """phi of waypoints (..., H, 2) expressed relative to the current pose (the origin)."""
    wp = np.asarray(waypoints, dtype=np.float64)
    origin = np.zeros(wp.shape[:-2] + (1, 2))
    full = np.concatenate([origin, wp], axis=-2)
    return np.linalg.norm(np.diff(full, axis=-2), axis=-1).mean(axis=-1)


def phi_gt(position: np.ndarray, t: int, stride: int, horizon: int) -> float:
    """phi_gt of one segment; rotation invariant so computed directly on world positions."""
    idx = t + stride * np.arange(0, horizon + 1)
    steps = np.linalg.norm(np.diff(position[idx], axis=0), axis=1)
    return float(steps.mean())


def segment_phis(position: np.ndarray, ts: np.ndarray, stride: int, horizon: int) -> np.ndarray:
    """Vectorised phi_gt for many current frames ``ts`` of one trajectory at one stride."""
    ts = np.asarray(ts, dtype=np.int64)
    if ts.size == 0:
        return np.zeros(0)
    idx = ts[:, None] + stride * np.arange(0, horizon + 1)[None, :]
    pts = position[idx]  # (N, H+1, 2)
    return np.linalg.norm(np.diff(pts, axis=1), axis=2).mean(axis=1)


def normalise_trajectory(waypoints: np.ndarray, phi: np.ndarray | float) -> np.ndarray:
    """A~ = A / phi (per segment)."""
    phi = np.asarray(phi, dtype=np.float64)
    return np.asarray(waypoints, dtype=np.float64) / phi[..., None, None]


def renormalise_mean_step(waypoints: np.ndarray, eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Rescale normalised waypoints (..., H, 2) to mean step exactly 1; returns (waypoints, their old phi)."""
    phi = phi_from_waypoints(waypoints)
    return np.asarray(waypoints) / np.maximum(phi, eps)[..., None, None], phi


def deltas(waypoints: np.ndarray) -> np.ndarray:
    """Per-step deltas (..., H, 2) of waypoints relative to the origin: wp1 - 0, wp2 - wp1, ..."""
    wp = np.asarray(waypoints, dtype=np.float64)
    origin = np.zeros(wp.shape[:-2] + (1, 2))
    return np.diff(np.concatenate([origin, wp], axis=-2), axis=-2)


def integrate_deltas(d: np.ndarray) -> np.ndarray:
    """Inverse of :func:`deltas`."""
    return np.cumsum(d, axis=-2)
