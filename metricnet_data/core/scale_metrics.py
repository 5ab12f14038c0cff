"""MetricNet's figures on a set of segments: overall, on turning and on straight segments, and per stride.

Part of phi is not determined by one image and a normalised shape (a straight path down a corridor fits any
scale), so one average hides where the scale matters. A segment *turns* when its heading changes by more than
``TURN_DEG`` over the horizon: one of its steps points more than that away from the robot's heading at the
segment's start, the +x axis of its robot-frame waypoints (``heading_change_deg``). Both ``train`` (each epoch's
test split) and ``eval scalenet`` (any dataset, e.g. scenes no model trained on) report these figures.
"""

from __future__ import annotations

import numpy as np

TURN_DEG = 30.0
MIN_STEP_SHARE = 0.05  # steps shorter than this share of the segment's mean step have no heading (a stop, jitter)


def heading_change_deg(waypoints: np.ndarray) -> np.ndarray:
    """(N, H, 2) robot-frame waypoints (any scale) -> (N,) heading change over the horizon in degrees, in [0, 180]:
    the largest absolute heading of any step (waypoint k minus waypoint k-1, the origin before the first) relative
    to the start heading (+x). Steps shorter than ``MIN_STEP_SHARE`` of the mean step are left out, so a robot that
    stops and jitters is not turning; a segment with no step left has 0."""
    wp = np.asarray(waypoints, dtype=np.float64)
    if wp.ndim != 3 or wp.shape[-1] != 2 or wp.shape[1] < 1:
        raise ValueError(f"waypoints: expected (N, H, 2), got {wp.shape}")
    steps = np.diff(np.concatenate([np.zeros_like(wp[:, :1]), wp], axis=1), axis=1)
    length = np.linalg.norm(steps, axis=-1)
    ang = np.degrees(np.abs(np.arctan2(steps[..., 1], steps[..., 0])))
    keep = np.isfinite(ang) & (length > MIN_STEP_SHARE * np.nanmean(length, axis=1, keepdims=True))
    return np.where(keep, ang, 0.0).max(axis=1)


def _block(g: np.ndarray, p: np.ndarray, base: float, constant: float) -> dict:
    if g.size == 0:
        return {"samples": 0}
    gg = np.maximum(g, 1e-9)
    mae = float(np.abs(p - g).mean())
    mean_mae = float(np.abs(base - g).mean())
    return {
        "samples": int(g.size),
        "mae_m": mae,
        "rel_err": float((np.abs(p - g) / gg).mean()),
        "baseline_mean_mae_m": mean_mae,
        "baseline_mean_rel_err": float((np.abs(base - g) / gg).mean()),
        "baseline_constant_mae_m": float(np.abs(constant - g).mean()),
        "baseline_constant_rel_err": float((np.abs(constant - g) / gg).mean()),
        "mae_over_mean_baseline": mae / mean_mae if mean_mae > 0 else None,
        # the share of predictions more than 1.5x off either way: the errors a position controller does not survive
        # (a non-finite prediction counts as off)
        "share_off_by_1_5x": float((~(np.maximum(p / gg, gg / np.maximum(p, 1e-9)) <= 1.5)).mean()),
    }


def scale_figures(phi_true, phi_pred, heading_deg, train_mean_phi: float, constant_phi: float,
                  strides=None) -> dict:
    """The figures of predictions against the truth (metres): overall, ``turning`` and ``straight`` blocks (each
    with the mean-phi and constant-phi baselines and the MAE's ratio to the mean-phi one), and ``by_stride``."""
    g = np.asarray(phi_true, dtype=np.float64)
    p = np.asarray(phi_pred, dtype=np.float64)
    h = np.asarray(heading_deg, dtype=np.float64)
    if not (g.shape == p.shape == h.shape) or g.ndim != 1:
        raise ValueError(f"phi_true {g.shape}, phi_pred {p.shape} and heading_deg {h.shape} must be equal 1-D shapes")
    base, const = float(train_mean_phi), float(constant_phi)
    out = _block(g, p, base, const)
    turn = h > TURN_DEG
    out["turn_threshold_deg"] = TURN_DEG
    out["turning"] = _block(g[turn], p[turn], base, const)
    out["straight"] = _block(g[~turn], p[~turn], base, const)
    if strides is not None:
        s = np.asarray(strides)
        if s.shape != g.shape:
            raise ValueError(f"strides {s.shape} must match phi_true {g.shape}")
        out["by_stride"] = {str(int(v)): _block(g[s == v], p[s == v], base, const) for v in np.unique(s)}
    return out


def flat_metrics(fig: dict) -> dict:
    """The scalar figures of ``scale_figures`` as flat keys (``turning_rel_err``, ...) for metrics.jsonl."""
    out = {}
    for part in ("turning", "straight"):
        for k in ("samples", "mae_m", "rel_err", "mae_over_mean_baseline"):
            if fig.get(part, {}).get(k) is not None:
                out[f"{part}_{k}"] = fig[part][k]
    for k in ("mae_over_mean_baseline", "share_off_by_1_5x"):
        if fig.get(k) is not None:
            out[k] = fig[k]
    return out
