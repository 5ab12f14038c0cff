"""A reader of the GNM layout as the ViNT/NoMaD and MetricNet training code reads it, for the export tests.

Written from their documented reading steps (``visualnav-transformer`` ``train/vint_train/data/vint_dataset.py``
and ``utn-air/metricnet`` ``metricnet/data/dataset.py``); their code is not a dependency:

- a split folder holds ``traj_names.txt``: the text split at newlines, the empty name dropped;
- ``<data_folder>/<traj>/traj_data.pkl`` holds ``position`` (T, 2) and ``yaw`` (T,); frame t is
  ``<data_folder>/<traj>/<t>.jpg``;
- ViNT: samples are the current frames ``context_size * ws <= t < T - end_slack - len_traj_pred * ws``, context
  frames ``t - context_size * ws .. t`` every ``ws``; the waypoints are the poses ``t + k * ws`` (k = 1..len_traj_pred)
  in the frame of pose t (past the end, the last pose repeats), divided by ``metric_waypoint_spacing * ws`` when
  normalised; a goal is ``t + offset * ws`` with ``1 <= offset <= min(max_dist_cat * ws, T - t - 1)``;
- MetricNet: samples are ``0 <= t < T - len_traj_pred * min(ws)`` with ``max_wd = (T - t) // len_traj_pred``; a
  sample draws a stride among the sorted ``waypoint_spacing`` up to ``max_wd`` (the smallest if none fits); phi
  is the mean distance between consecutive local waypoints, the origin (pose t) first.
"""

from __future__ import annotations

from bisect import bisect_right
from pathlib import Path

import numpy as np

from metricnet_data.sources.gnm import load_plain_pickle


def traj_names(split_folder: str | Path) -> list[str]:
    names = (Path(split_folder) / "traj_names.txt").read_text().split("\n")
    if "" in names:
        names.remove("")  # they drop one empty name: the one after the final newline
    assert "" not in names, f"{split_folder}: an empty line inside traj_names.txt would be read as a trajectory"
    return names


def traj_data(data_folder: str | Path, name: str) -> dict:
    d = load_plain_pickle(Path(data_folder) / name / "traj_data.pkl", name)
    return {"position": np.asarray(d["position"]), "yaw": np.asarray(d["yaw"])}


def frame_path(data_folder: str | Path, name: str, t: int) -> Path:
    return Path(data_folder) / name / f"{t}.jpg"


def local(points: np.ndarray, origin: np.ndarray, yaw: float) -> np.ndarray:
    """World points (..., 2) in the frame of a pose at ``origin`` heading ``yaw`` (x forward, y left)."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(points, dtype=np.float64) - origin
    return np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], axis=-1)


def _future(data: dict, t: int, ws: int, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    pos, yaw = data["position"][t : t + horizon * ws + 1 : ws], np.ravel(data["yaw"])[t : t + horizon * ws + 1 : ws]
    if len(pos) < horizon + 1:
        pad = horizon + 1 - len(pos)
        pos = np.concatenate([pos, np.repeat(pos[-1:], pad, axis=0)])
        yaw = np.concatenate([yaw, np.repeat(yaw[-1:], pad)])
    return pos, yaw


def vint_samples(n: int, context_size: int, ws: int, horizon: int, end_slack: int, max_dist_cat: int):
    """(t, max goal offset) of every sample of one trajectory of ``n`` frames."""
    return [(t, min(max_dist_cat * ws, n - t - 1)) for t in range(context_size * ws, n - end_slack - horizon * ws)]


def vint_context(t: int, context_size: int, ws: int) -> list[int]:
    return list(range(t - context_size * ws, t + 1, ws))


def vint_waypoints(data: dict, t: int, ws: int, horizon: int) -> np.ndarray:
    pos, yaw = _future(data, t, ws, horizon)
    return local(pos, pos[0], yaw[0])[1:]


def vint_goal(data: dict, t: int, offset: int, ws: int) -> tuple[int, np.ndarray]:
    g = t + int(offset * ws)
    pos = data["position"]
    return g, local(pos[min(g, len(pos) - 1)], pos[t], float(np.ravel(data["yaw"])[t]))


def metricnet_samples(n: int, horizon: int, strides) -> list[tuple[int, int]]:
    return [(t, (n - t) // horizon) for t in range(n - horizon * min(strides))]


def metricnet_strides(strides, max_wd: int) -> list[int]:
    ws = sorted(strides)
    return ws[: bisect_right(ws, max_wd)] if max_wd > ws[0] else ws[:1]


def metricnet_phi(data: dict, t: int, stride: int, horizon: int) -> float:
    pos, yaw = _future(data, t, stride, horizon)
    wp = local(pos, pos[0], yaw[0])
    return float(np.mean(np.linalg.norm(np.diff(wp, axis=0), axis=1)))
