"""Cleaning a pose sequence before it becomes a trajectory: splits at bad data, the stop/reversal policy,
the backward-motion check and the measured frame spacing. Pure functions on arrays."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

log = logging.getLogger("metricnet_data.sources")

REVERSAL_POLICIES = ("keep", "split")
STOP_POLICIES = ("keep", "split")


@dataclass
class MotionConfig:
    """The ``motion:`` section of a pipeline file."""

    reversals: str = "keep"  # keep: backward steps stay in the trajectory; split: cut there (both ends kept)
    stops: str = "keep"  # keep: stationary steps stay (labels drop stationary segments); split: cut there
    stop_eps_m: float = 0.005  # a step whose forward motion is below this (in absolute value) is a stop
    max_step_m: float | None = None  # a step longer than this is a pose jump: split
    max_speed_mps: float | None = None  # with time stamps: a step faster than this is a pose jump: split
    max_gap_s: float | None = None  # with time stamps: a gap longer than this splits
    min_frames: int = 2  # pieces shorter than this are dropped (counted)
    backward_warn_fraction: float = 0.5  # warn when more than this fraction of moving steps goes backwards

    @classmethod
    def from_dict(cls, d: dict | None) -> "MotionConfig":
        d = dict(d or {})
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise ValueError(f"unknown keys in the motion section of the pipeline: {', '.join(unknown)}")
        cfg = cls(**known)
        if cfg.reversals not in REVERSAL_POLICIES:
            raise ValueError(f"motion.reversals must be one of {REVERSAL_POLICIES} (got {cfg.reversals!r})")
        if cfg.stops not in STOP_POLICIES:
            raise ValueError(f"motion.stops must be one of {STOP_POLICIES} (got {cfg.stops!r})")
        return cfg


@dataclass
class Cleaned:
    """Pieces (half-open frame ranges) of one pose sequence, with what was removed and why."""

    pieces: list[tuple[int, int]]
    counts: dict = field(default_factory=dict)  # reason -> number of splits / dropped frames
    backward_fraction: float = 0.0
    warning: str = ""

    def notes(self) -> dict:
        out = {k: int(v) for k, v in sorted(self.counts.items()) if v}
        out["backward_fraction"] = round(float(self.backward_fraction), 4)
        return out


def forward_motion(position: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Per step, the displacement projected on the heading at the step's start (n-1,)."""
    d = np.diff(position, axis=0)
    return d[:, 0] * np.cos(yaw[:-1]) + d[:, 1] * np.sin(yaw[:-1])


def split_ranges(n: int, bad_frame: np.ndarray | None = None, bad_step: np.ndarray | None = None) -> list[tuple[int, int]]:
    """Maximal ranges [a, b) of good frames with no bad step between consecutive frames."""
    good = np.ones(n, dtype=bool) if bad_frame is None else ~np.asarray(bad_frame, dtype=bool)
    cut = np.zeros(max(n - 1, 0), dtype=bool) if bad_step is None else np.asarray(bad_step, dtype=bool).copy()
    if n > 1:
        cut |= ~good[:-1] | ~good[1:]
    out, start = [], None
    for i in range(n):
        if not good[i]:
            if start is not None:
                out.append((start, i))
            start = None
            continue
        if start is None:
            start = i
        if i == n - 1 or cut[i]:
            out.append((start, i + 1))
            start = None
    return out


def backward_fraction(position: np.ndarray, yaw: np.ndarray, eps: float) -> tuple[float, int]:
    """Fraction of moving steps (|forward| > eps) that go backwards, and the number of moving steps."""
    if len(position) < 2:
        return 0.0, 0
    f = forward_motion(position, yaw)
    f = f[np.isfinite(f)]
    moving = np.abs(f) > eps
    if not moving.any():
        return 0.0, 0
    return float((f[moving] < 0).mean()), int(moving.sum())


def clean(position: np.ndarray, yaw: np.ndarray, cfg: MotionConfig, time: np.ndarray | None = None,
          source: str = "", breaks: np.ndarray | None = None) -> Cleaned:
    """Split a pose sequence at non-finite values, jumps, non-increasing or gapped time stamps, and (by policy)
    at reversals and stops. Splitting at a step keeps both of its frames, so no piece loses its last frame."""
    position = np.asarray(position, dtype=np.float64)
    yaw = np.asarray(yaw, dtype=np.float64)
    n = len(position)
    counts: dict[str, int] = {}
    bad_frame = ~(np.isfinite(position).all(axis=1) & np.isfinite(yaw))
    if time is not None:
        bad_frame |= ~np.isfinite(time)
    counts["dropped_nonfinite_frames"] = int(bad_frame.sum())
    bad_step = np.zeros(max(n - 1, 0), dtype=bool)
    if breaks is not None:  # splits the reader already knows about (another odometry run, an image stamp reset)
        bad_step |= np.asarray(breaks, dtype=bool)
        counts["splits_source"] = int(np.asarray(breaks).sum())
    if n > 1:
        with np.errstate(invalid="ignore"):
            step = np.linalg.norm(np.diff(position, axis=0), axis=1)
            if cfg.max_step_m is not None:
                jump = step > cfg.max_step_m
                counts["splits_pose_jump"] = int(np.nansum(jump))
                bad_step |= jump
            if time is not None:
                dt = np.diff(time)
                nonmono = dt <= 0
                counts["splits_time_not_increasing"] = int(nonmono.sum())
                bad_step |= nonmono
                if cfg.max_speed_mps is not None:
                    fast = (step > cfg.max_speed_mps * np.maximum(dt, 0) + cfg.stop_eps_m) & ~nonmono
                    counts["splits_pose_jump"] = counts.get("splits_pose_jump", 0) + int((fast & ~bad_step).sum())
                    bad_step |= fast
                if cfg.max_gap_s is not None:
                    gap = dt > cfg.max_gap_s
                    counts["splits_time_gap"] = int(gap.sum())
                    bad_step |= gap
    good_steps = ~bad_step
    if n > 1:
        good_steps &= ~bad_frame[:-1] & ~bad_frame[1:]
    frac, moving = 0.0, 0
    if n > 1 and good_steps.any():
        f = forward_motion(position, yaw)
        fm = f[good_steps]
        mv = np.abs(fm) > cfg.stop_eps_m
        moving = int(mv.sum())
        frac = float((fm[mv] < 0).mean()) if moving else 0.0
        with np.errstate(invalid="ignore"):
            back = f < -cfg.stop_eps_m
            stop = np.abs(f) <= cfg.stop_eps_m
        if cfg.reversals == "split":
            counts["splits_reversal"] = int((back & good_steps).sum())
            bad_step |= back
        if cfg.stops == "split":
            counts["splits_stop"] = int((stop & good_steps).sum())
            bad_step |= stop
    ranges = split_ranges(n, bad_frame, bad_step)
    kept = [(a, b) for a, b in ranges if b - a >= max(1, cfg.min_frames)]
    counts["dropped_short_piece_frames"] = sum(b - a for a, b in ranges if b - a < max(1, cfg.min_frames))
    warning = ""
    if moving and frac > cfg.backward_warn_fraction:
        warning = (f"{frac:.0%} of the moving steps go backwards: the yaw offset is probably wrong "
                   f"(set yaw_offset in the pipeline; TartanDrive needs pi/2)")
        log.warning("%s: %s", source, warning)
    return Cleaned(kept, counts, frac, warning)


def mean_step(position: np.ndarray) -> float:
    """Measured spacing: mean distance between consecutive frames (0 for fewer than two)."""
    if len(position) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(position, axis=0), axis=1).mean())


def traj_suffix(i: int, n: int) -> str:
    return "" if n == 1 else f"_p{i:03d}"
