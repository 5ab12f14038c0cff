"""Benchmark episodes: the topological maps that ``synth --purpose benchmark`` writes (format v1).

Each trajectory of a benchmark dataset is one episode: topomap images every 0.25 m along a shortest path of at
least 7.5 m, their poses, and in the trajectory attributes everything needed to rebuild the scene (``scene``:
the scene spec for ``sim.scenes.load_scene``), the start pose and the camera. The agent spawns at node 0.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..store.layout import DatasetError, DatasetLayout

DEFAULT_SEEDS = 5


@dataclass
class Episode:
    episode_id: str
    shard: str
    positions: np.ndarray  # (N, 2) topomap node positions, world frame
    yaw: np.ndarray  # (N,)
    camera: dict
    scene: dict | str | None
    start: np.ndarray  # (3,) x, y, yaw
    attrs: dict = field(default_factory=dict)
    root: Path | None = None

    @property
    def num_nodes(self) -> int:
        return len(self.positions)

    @property
    def length(self) -> float:
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    @property
    def spacing(self) -> float:
        return self.length / max(self.num_nodes - 1, 1)

    def images(self, reader=None, size: tuple[int, int] | None = None) -> list[np.ndarray]:
        """Decode every topomap image (RGB uint8), optionally resized to (width, height)."""
        import cv2

        from ..store.shard_reader import ShardReader

        if self.root is None:
            raise DatasetError(f"episode {self.episode_id} has no dataset root to read its images from")
        rd = reader or ShardReader(self.root)
        out = []
        for jpg in rd.jpegs(self.shard, self.episode_id, range(self.num_nodes)):
            bgr = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise DatasetError(f"{self.root}: undecodable topomap image in {self.shard}/{self.episode_id}")
            if size is not None and (bgr.shape[1], bgr.shape[0]) != tuple(size):
                bgr = cv2.resize(bgr, tuple(size), interpolation=cv2.INTER_AREA)
            out.append(np.ascontiguousarray(bgr[..., ::-1]))
        return out


def _maybe_json(v):
    if isinstance(v, (bytes, bytearray)):
        v = v.decode()
    if isinstance(v, str):
        s = v.strip()
        if s[:1] in "{[":
            try:
                return json.loads(s)
            except json.JSONDecodeError:
                return v
    return v


def _start_pose(attrs: dict, position: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    for key in ("start_pose", "start"):
        if key in attrs:
            v = _maybe_json(attrs[key])
            if isinstance(v, dict):
                return np.array([float(v["x"]), float(v["y"]), float(v.get("yaw", yaw[0]))])
            arr = np.asarray(v, dtype=np.float64).reshape(-1)
            if arr.size >= 3:
                return arr[:3].copy()
            if arr.size == 2:
                return np.array([arr[0], arr[1], float(yaw[0])])
    return np.array([float(position[0, 0]), float(position[0, 1]), float(yaw[0])])


def load_episodes(root: Path | str, limit: int | None = None, ids: list[str] | None = None) -> list[Episode]:
    """Every episode of a benchmark dataset, sorted by id (deterministic)."""
    from ..store.shard_reader import read_poses

    lay = DatasetLayout(Path(root))
    if not lay.root.is_dir():
        raise FileNotFoundError(f"{lay.root}: no such dataset folder (pass the folder `synth --purpose benchmark` wrote)")
    if not lay.manifest.exists():
        raise DatasetError(
            f"{lay.root}: no manifest.json, so the dataset is incomplete; rerun `metricnet-data synth --purpose "
            f"benchmark --out {lay.root}` to finish it"
        )
    shards = sorted(lay.shards_dir.glob("part-*.h5"))
    if not shards:
        raise DatasetError(f"{lay.root}: no shards under {lay.shards_dir}")
    eps: list[Episode] = []
    for sp in shards:
        for tp in read_poses(sp):
            attrs = {k: _maybe_json(v) for k, v in tp.attrs.items()}
            scene = attrs.get("scene", attrs.get("scene_spec"))
            eps.append(
                Episode(
                    episode_id=tp.traj_id,
                    shard=tp.shard,
                    positions=np.asarray(tp.position, dtype=np.float64),
                    yaw=np.asarray(tp.yaw, dtype=np.float64),
                    camera=tp.camera,
                    scene=scene,
                    start=_start_pose(attrs, tp.position, tp.yaw),
                    attrs=attrs,
                    root=lay.root,
                )
            )
    eps.sort(key=lambda e: e.episode_id)
    if ids:
        want = set(ids)
        missing = want - {e.episode_id for e in eps}
        if missing:
            raise DatasetError(f"{lay.root}: no episode(s) {', '.join(sorted(missing))}")
        eps = [e for e in eps if e.episode_id in want]
    if limit is not None:
        eps = eps[: int(limit)]
    if not eps:
        raise DatasetError(f"{lay.root}: the dataset holds no episodes")
    for e in eps:
        if e.scene is None:
            raise DatasetError(
                f"{lay.root}: episode {e.episode_id} has no 'scene' attribute, so its scene cannot be rebuilt; "
                f"evaluation needs a dataset written by `metricnet-data synth --purpose benchmark`"
            )
    return eps


def episode_seed(episode_id: str, seed: int) -> int:
    """A stable 63-bit seed per (episode, seed), independent of process, order and Python's hash salt."""
    import hashlib

    h = hashlib.sha256(f"{episode_id}:{int(seed)}".encode()).digest()
    return int.from_bytes(h[:8], "little") & ((1 << 63) - 1)
