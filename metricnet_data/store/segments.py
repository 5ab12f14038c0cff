"""Build the segment index (one row per trajectory, current frame and stride) from stored poses."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import pandas as pd

from ..core.labels import PHI_DEFINITION, deltas, segment_phis
from ..core.geometry import to_local
from ..core.normalization import MinMax
from ..core.splits import SPLIT_RULE, assign_group_splits
from .shard_reader import TrajectoryPoses

SEGMENT_COLUMNS = ["traj_id", "shard", "t", "stride", "phi_gt", "split", "dataset", "group"]


@dataclass(frozen=True)
class LabelConfig:
    horizon: int = 8  # T_A future waypoints
    context: int = 4  # frames of context including the current one
    strides: tuple[int, ...] = (1, 2, 3, 4, 5)
    min_phi: float = 0.01  # metres; segments below it are stationary and excluded
    seed: int = 0
    test_fraction: float = 0.1

    @classmethod
    def from_dict(cls, d: dict | None) -> "LabelConfig":
        from ..core.settings import BOUNDS, MAX_LIST, check_section, defaults_of

        d = dict(d or {})
        if "strides" in d:
            s = d["strides"]
            lo, hi = BOUNDS["strides"]
            if isinstance(s, str):  # "1-5" or "1,2,3"
                if "-" in s:
                    a, b = s.split("-")
                    a, b = int(a), int(b)
                    if not lo <= a <= b <= hi:
                        raise ValueError(f"labels.strides: a range {s!r} outside {lo:g}..{hi:g}")
                    s = list(range(a, b + 1))
                else:
                    s = [int(x) for x in s.split(",")[:MAX_LIST + 1]]
            if isinstance(s, int) and not isinstance(s, bool):
                s = [s]
            d["strides"] = check_section({"strides": s}, {"strides": [1]}, "labels")["strides"]
        d = {**d, **check_section({k: v for k, v in d.items() if k in cls.__dataclass_fields__ and k != "strides"},
                                  defaults_of(cls), "labels")}
        if "strides" in d:
            d["strides"] = tuple(int(x) for x in d["strides"])
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        cfg = cls(**known)
        if cfg.horizon < 1 or cfg.context < 1 or not cfg.strides or min(cfg.strides) < 1:
            raise ValueError(f"invalid label configuration {cfg}")
        return cfg

    def to_dict(self) -> dict:
        d = asdict(self)
        d["strides"] = list(self.strides)
        d["phi_definition"] = PHI_DEFINITION
        d["split_rule"] = SPLIT_RULE
        return d


@dataclass
class SegmentStats:
    excluded_stationary: int = 0
    excluded_target: int = 0
    per_dataset: dict = field(default_factory=dict)


def group_of(tp: TrajectoryPoses) -> str:
    """The split group of a trajectory: its scene or recording (attribute ``group``, else ``source``)."""
    return str(tp.attrs.get("group") or tp.attrs.get("source") or tp.traj_id)


def split_map(poses: list[TrajectoryPoses], cfg: LabelConfig) -> dict[str, str]:
    """{traj_id: split}: drawn per group (``core.splits``), so no scene or recording is on both sides."""
    keys = {tp.traj_id: (str(tp.attrs.get("dataset", "")), group_of(tp)) for tp in poses}
    fixed = {keys[tp.traj_id]: tp.attrs.get("split") for tp in poses if tp.attrs.get("split") in ("train", "test")}
    by_group = assign_group_splits(keys.values(), cfg.seed, cfg.test_fraction, fixed)
    return {tid: by_group[k] for tid, k in keys.items()}


def trajectory_split(tp: TrajectoryPoses, cfg: LabelConfig, splits: dict[str, str] | None = None) -> str:
    """One trajectory's split; pass ``splits`` (:func:`split_map` over the whole dataset) for the exact rule."""
    if splits is not None:
        return splits[tp.traj_id]
    return split_map([tp], cfg)[tp.traj_id]


def segments_for(tp: TrajectoryPoses, cfg: LabelConfig, stats: SegmentStats,
                 splits: dict[str, str] | None = None) -> pd.DataFrame:
    n = tp.num_frames
    split = trajectory_split(tp, cfg, splits)
    dataset = tp.attrs.get("dataset", "")
    rows_t, rows_s, rows_phi = [], [], []
    if tp.target_ok is not None:
        bad = np.concatenate([[0], np.cumsum(~tp.target_ok)])  # bad[i] = # invalid frames before i
    for s in cfg.strides:
        t0 = (cfg.context - 1) * s
        t1 = n - 1 - cfg.horizon * s  # inclusive
        if t1 < t0:
            continue
        ts = np.arange(t0, t1 + 1)
        if tp.target_ok is not None:
            # all of t+s .. t+H*s must be valid targets (frames after a collision never are)
            ok = (bad[ts + cfg.horizon * s + 1] - bad[ts + 1]) == 0
            stats.excluded_target += int((~ok).sum())
            ts = ts[ok]
        phi = segment_phis(tp.position, ts, s, cfg.horizon)
        keep = phi >= cfg.min_phi
        stats.excluded_stationary += int((~keep).sum())
        rows_t.append(ts[keep])
        rows_s.append(np.full(int(keep.sum()), s, dtype=np.int32))
        rows_phi.append(phi[keep])
    if not rows_t:
        return pd.DataFrame({c: [] for c in SEGMENT_COLUMNS})
    t = np.concatenate(rows_t).astype(np.int32)
    return pd.DataFrame(
        {
            "traj_id": tp.traj_id,
            "shard": tp.shard,
            "t": t,
            "stride": np.concatenate(rows_s),
            "phi_gt": np.concatenate(rows_phi),
            "split": split,
            "dataset": dataset,
            "group": group_of(tp),
        }
    )


def build_segments(poses: list[TrajectoryPoses], cfg: LabelConfig) -> tuple[pd.DataFrame, SegmentStats]:
    stats = SegmentStats()
    splits = split_map(poses, cfg)
    frames = [segments_for(tp, cfg, stats, splits) for tp in poses]
    frames = [f for f in frames if len(f)]
    if frames:
        df = pd.concat(frames, ignore_index=True)
    else:
        df = pd.DataFrame({c: pd.Series(dtype=t) for c, t in
                           zip(SEGMENT_COLUMNS, ["str", "str", "int32", "int32", "float64", "str", "str", "str"])})
    df = df.sort_values(["dataset", "traj_id", "stride", "t"], kind="stable").reset_index(drop=True)
    df["t"] = df["t"].astype(np.int32)
    df["stride"] = df["stride"].astype(np.int32)
    df["phi_gt"] = df["phi_gt"].astype(np.float64)
    return df, stats


def segment_waypoints(tp: TrajectoryPoses, t: np.ndarray, stride: np.ndarray, horizon: int) -> np.ndarray:
    """Metric future waypoints (N, H, 2) of segments, each in its current frame."""
    t = np.asarray(t, dtype=np.int64)
    stride = np.asarray(stride, dtype=np.int64)
    idx = t[:, None] + stride[:, None] * np.arange(1, horizon + 1)[None, :]
    pos = np.asarray(tp.position, dtype=np.float64)
    yaw = np.asarray(tp.yaw, dtype=np.float64)
    return to_local(pos[idx], pos[t][:, None, :], yaw[t][:, None]).reshape(len(t), horizon, 2)


def label_statistics(df: pd.DataFrame, poses: list[TrajectoryPoses], cfg: LabelConfig) -> dict:
    """phi_gt quantiles per dataset and the min/max of normalised deltas over the training split."""
    qs = [0.0, 0.01, 0.05, 0.25, 0.5, 0.75, 0.95, 0.99, 1.0]
    out: dict = {"phi_gt": {}, "delta": {}}
    for ds, part in df.groupby("dataset", sort=True):
        phi = part["phi_gt"].to_numpy()
        out["phi_gt"][ds] = {
            "count": int(len(phi)),
            "mean": float(phi.mean()),
            "std": float(phi.std()),
            "quantiles": {str(q): float(np.quantile(phi, q)) for q in qs},
            "per_stride_mean": {str(int(s)): float(g["phi_gt"].mean()) for s, g in part.groupby("stride")},
        }
    by_id = {tp.traj_id: tp for tp in poses}
    mm = MinMax.empty(2)
    train = df[df["split"] == "train"]
    for tid, part in train.groupby("traj_id", sort=True):
        wp = segment_waypoints(by_id[tid], part["t"].to_numpy(), part["stride"].to_numpy(), cfg.horizon)
        norm = wp / part["phi_gt"].to_numpy()[:, None, None]
        mm = mm.merge(MinMax.of(deltas(norm)))
    out["delta"] = mm.to_dict() if mm.count else MinMax.nomad_default().to_dict() | {"fallback": True}
    return out
