"""Per-axis min/max statistics and the [-1, 1] mapping used for policy actions (NoMaD convention)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

# NoMaD's hand-set action normalisation (deltas in units of the waypoint spacing): the fallback.
NOMAD_DELTA_MIN = (-2.5, -4.0)
NOMAD_DELTA_MAX = (5.0, 4.0)


@dataclass(frozen=True)
class MinMax:
    min: tuple[float, ...]
    max: tuple[float, ...]
    count: int = 0

    @classmethod
    def empty(cls, dim: int = 2) -> "MinMax":
        return cls(tuple([np.inf] * dim), tuple([-np.inf] * dim), 0)

    @classmethod
    def of(cls, values: np.ndarray) -> "MinMax":
        v = np.asarray(values, dtype=np.float64).reshape(-1, np.shape(values)[-1])
        if v.shape[0] == 0:
            return cls.empty(v.shape[1])
        return cls(tuple(map(float, v.min(0))), tuple(map(float, v.max(0))), int(v.shape[0]))

    def merge(self, other: "MinMax") -> "MinMax":
        """Exact merge: min/max and counts of a union are those of the parts."""
        return MinMax(
            tuple(map(float, np.minimum(self.min, other.min))),
            tuple(map(float, np.maximum(self.max, other.max))),
            self.count + other.count,
        )

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "MinMax":
        return cls(tuple(d["min"]), tuple(d["max"]), int(d.get("count", 0)))

    @classmethod
    def nomad_default(cls) -> "MinMax":
        return cls(NOMAD_DELTA_MIN, NOMAD_DELTA_MAX, 0)


def to_unit_range(x: np.ndarray, stats: MinMax) -> np.ndarray:
    """Map x in [min, max] (per axis) to [-1, 1]."""
    lo, hi = np.asarray(stats.min), np.asarray(stats.max)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    return (np.asarray(x, dtype=np.float64) - lo) / span * 2.0 - 1.0


def from_unit_range(y: np.ndarray, stats: MinMax) -> np.ndarray:
    """Inverse of :func:`to_unit_range`."""
    lo, hi = np.asarray(stats.min), np.asarray(stats.max)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    return (np.asarray(y, dtype=np.float64) + 1.0) / 2.0 * span + lo
