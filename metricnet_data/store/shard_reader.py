"""Read shards: poses without images (cheap), single frames by index (random access)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np


@dataclass
class TrajectoryPoses:
    traj_id: str
    shard: str
    position: np.ndarray
    yaw: np.ndarray
    time: np.ndarray
    target_ok: np.ndarray | None
    attrs: dict

    @property
    def num_frames(self) -> int:
        return len(self.position)

    @property
    def camera(self) -> dict:
        return json.loads(self.attrs.get("camera", "{}") or "{}")


def _attrs(g: h5py.Group) -> dict:
    out = {}
    for k, v in g.attrs.items():
        if isinstance(v, bytes):
            v = v.decode()
        elif isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    return out


def read_poses(shard_path: Path, shard_name: str | None = None) -> list[TrajectoryPoses]:
    """Every trajectory's poses and attributes in a shard, in stored (sorted) order."""
    shard_name = shard_name or Path(shard_path).name
    out = []
    with h5py.File(shard_path, "r") as f:
        root = f["trajectories"]
        for tid in sorted(root.keys()):
            g = root[tid]
            out.append(
                TrajectoryPoses(
                    traj_id=tid,
                    shard=shard_name,
                    position=g["position"][()],
                    yaw=g["yaw"][()],
                    time=g["time"][()],
                    target_ok=g["target_ok"][()].astype(bool) if "target_ok" in g else None,
                    attrs=_attrs(g),
                )
            )
    return out


class ShardReader:
    """Random access to frames. Opens HDF5 files lazily and per process (safe with DataLoader workers)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self._files: dict[str, h5py.File] = {}
        self._pid = None

    def _file(self, shard: str) -> h5py.File:
        import os

        if self._pid != os.getpid():  # forked into a worker: never reuse the parent's handles
            self._files = {}
            self._pid = os.getpid()
        f = self._files.get(shard)
        if f is None:
            f = h5py.File(self.root / "shards" / shard, "r")
            self._files[shard] = f
        return f

    def group(self, shard: str, traj_id: str) -> h5py.Group:
        return self._file(shard)["trajectories"][traj_id]

    def jpeg(self, shard: str, traj_id: str, index: int) -> bytes:
        return self.group(shard, traj_id)["images"][index].tobytes()

    def jpegs(self, shard: str, traj_id: str, indices) -> list[bytes]:
        ds = self.group(shard, traj_id)["images"]
        return [ds[int(i)].tobytes() for i in indices]

    def array(self, shard: str, traj_id: str, name: str, index=None) -> np.ndarray:
        ds = self.group(shard, traj_id)[name]
        return ds[()] if index is None else ds[index]

    def close(self):
        for f in self._files.values():
            try:
                f.close()
            except Exception:
                pass
        self._files = {}

    def __getstate__(self):
        return {"root": self.root, "_files": {}, "_pid": None}

    def __del__(self):
        self.close()
