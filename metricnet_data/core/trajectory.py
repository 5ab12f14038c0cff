"""The one record every source yields and the store writes."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Iterable, Sequence

import numpy as np


class SourceError(Exception):
    """A raw source that cannot be converted. Always names the file and the reason."""

    def __init__(self, path, reason: str):
        self.path = str(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}")


@dataclass
class Trajectory:
    """A trajectory: one JPEG per frame plus poses, in a world/odometry frame.

    ``images`` may be a list of JPEG byte strings or any iterable that yields exactly ``len(position)`` of
    them (streamed readers: the store consumes it lazily, so a long bag never sits in memory).
    """

    traj_id: str  # unique within the dataset, filesystem-safe: [A-Za-z0-9_.-]
    dataset: str
    source: str  # path of the raw file relative to the input root (posix)
    images: Sequence[bytes] | Iterable[bytes]
    position: np.ndarray  # (T, 2) float64 metres
    yaw: np.ndarray  # (T,) float64 radians
    time: np.ndarray | None = None  # (T,) float64 seconds; None -> frame index / rate_hz
    camera: dict = field(default_factory=dict)  # model, width, height, intrinsics, fisheye params, height_m
    robot: str = ""
    environment: str = ""  # indoor / outdoor / sim
    rate_hz: float = 0.0
    extras: dict[str, np.ndarray] = field(default_factory=dict)  # extra per-frame arrays (first dim T)
    target_ok: np.ndarray | None = None  # (T,) bool: frame may be a segment target (False after a collision)
    split: str = ""  # "train"/"test" when the source fixes it (GNM traj_names.txt), "" -> seeded rule
    attrs: dict = field(default_factory=dict)  # extra scalar/string attributes kept on the group

    def __post_init__(self):
        self.position = np.ascontiguousarray(self.position, dtype=np.float64).reshape(-1, 2)
        self.yaw = np.ascontiguousarray(self.yaw, dtype=np.float64).reshape(-1)
        n = len(self.position)
        if len(self.yaw) != n:
            raise ValueError(f"{self.source}: yaw has {len(self.yaw)} entries, position {n}")
        if self.time is None:
            rate = self.rate_hz if self.rate_hz > 0 else 1.0
            self.time = np.arange(n, dtype=np.float64) / rate
        self.time = np.ascontiguousarray(self.time, dtype=np.float64).reshape(-1)
        if len(self.time) != n:
            raise ValueError(f"{self.source}: time has {len(self.time)} entries, position {n}")
        if self.target_ok is not None:
            self.target_ok = np.asarray(self.target_ok, dtype=bool).reshape(-1)
        if self.split not in ("", "train", "test"):
            raise ValueError(f"split must be '', 'train' or 'test', got {self.split!r}")

    @property
    def num_frames(self) -> int:
        return len(self.position)

    def camera_json(self) -> str:
        return json.dumps(self.camera, sort_keys=True)
