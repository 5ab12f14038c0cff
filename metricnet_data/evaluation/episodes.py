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

from ..core.checks import is_real
from ..store.dataset import open_dataset
from ..store.layout import DatasetError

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

        from ..core.jpeg import decode
        from ..store.shard_reader import ShardReader

        if self.root is None:
            raise DatasetError(f"episode {self.episode_id} has no dataset root to read its images from")
        rd = reader or ShardReader(self.root)
        out = []
        for jpg in rd.jpegs(self.shard, self.episode_id, range(self.num_nodes)):
            bgr = decode(jpg, cv2.IMREAD_COLOR)
            if bgr is None:
                raise DatasetError(f"{self.root}: undecodable topomap image in {self.shard}/{self.episode_id}")
            if size is not None and (bgr.shape[1], bgr.shape[0]) != tuple(size):
                bgr = cv2.resize(bgr, tuple(size), interpolation=cv2.INTER_AREA)
            out.append(np.ascontiguousarray(bgr[..., ::-1]))
        return out


MAX_NODES = 100_000  # topomap nodes per episode (0.25 m apart: 25 km)
MAX_COORD_M = 1e5


class EpisodeRejected(DatasetError):
    """One episode (or shard) of a benchmark dataset that cannot be evaluated: the file, the episode and why."""


def _maybe_json(v):
    if isinstance(v, (bytes, bytearray)):
        v = v.decode(errors="replace")
    if isinstance(v, str):
        s = v.strip()
        if s[:1] in "{[":
            try:
                return json.loads(s)
            except json.JSONDecodeError:
                return v
            except RecursionError:
                raise ValueError("an attribute's JSON is nested too deeply") from None
    return v


def _finite(a, what: str) -> np.ndarray:
    try:
        arr = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{what} is not numeric") from None
    if not np.isfinite(arr).all() or (np.abs(arr) > MAX_COORD_M).any():
        raise ValueError(f"{what} holds non-finite or implausibly large values (beyond {MAX_COORD_M:g} m)")
    return arr


def _start_pose(attrs: dict, position: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    for key in ("start_pose", "start"):
        if key in attrs:
            v = _maybe_json(attrs[key])
            if isinstance(v, dict):
                if "x" not in v or "y" not in v:
                    raise ValueError(f"attribute {key} needs x and y, got keys {sorted(map(str, v))[:5]}")
                return _finite([v["x"], v["y"], v.get("yaw", yaw[0])], f"attribute {key}")
            arr = _finite(v, f"attribute {key}").reshape(-1)
            if arr.size >= 3:
                return arr[:3].copy()
            if arr.size == 2:
                return np.array([arr[0], arr[1], float(yaw[0])])
    return np.array([float(position[0, 0]), float(position[0, 1]), float(yaw[0])])


def check_scene_spec(scene, scene_dir: Path | None = None):
    """The scene spec, checked: a procedural spec's seed and params (``sim.procedural.check_params``), or a mesh
    path that must lie inside ``scene_dir`` (the folder the user passes: a crafted episode may name any file)."""
    from ..sim.procedural import check_params

    if isinstance(scene, str):
        scene = {"kind": "mesh", "path": scene}
    if not isinstance(scene, dict):
        raise ValueError(f"the scene spec must be a mapping, got {type(scene).__name__}")
    kind = scene.get("kind")
    if kind == "procedural":
        seed = scene.get("seed")
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**63:
            raise ValueError(f"procedural scene seed {seed!r}: must be an integer in [0, 2^63)")
        from ..sim.procedural import SPEC_GENERATOR

        gen = scene.get("generator", SPEC_GENERATOR)
        if not isinstance(gen, str):
            raise ValueError(f"procedural scene generator {gen!r}: must be a name")
        return dict(scene, params=check_params(scene.get("params"), gen))
    if kind == "mesh":
        path = scene.get("path")
        if not isinstance(path, str) or not path:
            raise ValueError("a mesh scene spec needs a path")
        if scene_dir is None:
            raise ValueError(f"its scene is the mesh {path!r}, outside the dataset: pass --scene-dir with the folder "
                             "that holds the meshes (the one synth read) to allow reading it")
        base = Path(scene_dir).resolve()
        p = Path(path)
        full = (p if p.is_absolute() else base / p).resolve()
        if not full.is_relative_to(base):
            raise ValueError(f"its mesh {path!r} lies outside --scene-dir {base}; refused")
        return dict(scene, path=str(full))
    raise ValueError(f"unknown scene spec kind {kind!r} (procedural or mesh)")


def _episode(tp, root: Path, scene_dir) -> Episode:
    from ..sim.camera import Camera
    from ..sim.navgrid import check_nav
    from .sim_world import episode_robot_radius

    attrs = {k: _maybe_json(v) for k, v in tp.attrs.items()}
    pos = _finite(tp.position, "position")
    if pos.ndim != 2 or pos.shape[1] not in (2, 3) or not 2 <= len(pos) <= MAX_NODES:
        raise ValueError(f"position has shape {pos.shape}: an episode needs 2 to {MAX_NODES:,} nodes (N, 2)")
    yaw = _finite(tp.yaw, "yaw").reshape(-1)
    if len(yaw) != len(pos):
        raise ValueError(f"{len(pos)} positions but {len(yaw)} yaws")
    cam = _maybe_json(attrs.get("camera", "{}") or "{}")
    if not isinstance(cam, dict):
        raise ValueError(f"the camera attribute must be a mapping, got {type(cam).__name__}")
    Camera.from_dict(cam)  # refuses a bad model, size, focal length or non-finite parameter
    scene = attrs.get("scene", attrs.get("scene_spec"))
    if scene is None:
        raise ValueError("no 'scene' attribute, so its scene cannot be rebuilt; evaluation needs a dataset written "
                         "by `metricnet-data synth --purpose benchmark`")
    scene = check_scene_spec(scene, scene_dir)
    attrs["scene"] = scene
    for k in ("level_z", "floor_z"):  # the floor level the episode was planned on (sim_world picks its grid by it)
        if k in attrs:
            v = attrs[k]
            if not is_real(v, -MAX_COORD_M, MAX_COORD_M):
                raise ValueError(f"attribute {k} = {v!r}: must be a finite height in metres")
    ep = attrs.get("episode")
    if isinstance(ep, dict) and "nav" in ep:
        check_nav(ep["nav"])
    episode_robot_radius(attrs)  # the disc it is scored with: a radius the grid supports, one record of it
    return Episode(episode_id=tp.traj_id, shard=tp.shard, positions=pos[:, :2].copy(), yaw=yaw, camera=cam,
                   scene=scene, start=_start_pose(attrs, pos, yaw), attrs=attrs, root=root)


def load_episodes(root: Path | str, limit: int | None = None, ids: list[str] | None = None,
                  scene_dir: Path | str | None = None, rejected: list | None = None) -> list[Episode]:
    """Every episode of a benchmark dataset, sorted by id (deterministic).

    Each shard and episode is checked (the file may be crafted): array shapes and values, the camera, the scene
    spec (a mesh only inside ``scene_dir``) and the navigation settings. A bad one raises ``EpisodeRejected``
    naming the file, the episode and the reason, or, when a ``rejected`` list is given, is appended to it and
    left out (the caller reports it)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such dataset folder (pass the folder `synth --purpose benchmark` wrote)")
    # the shards the manifest lists, never a leftover file beside them (which `verify` flags)
    ds = open_dataset(root, any_version=True, incomplete=f"rerun `metricnet-data synth --purpose benchmark --out "
                                                         f"{root}` to finish it")
    shards = sorted(ds.shard_names)
    if not shards:
        raise DatasetError(f"{root}: its manifest lists no shards")

    refused_ids: set = set()

    def reject(err: EpisodeRejected, tid: str | None = None):
        if rejected is None:
            raise err
        rejected.append(err)
        if tid is not None:
            refused_ids.add(tid)

    eps: list[Episode] = []
    for name in shards:
        sp = ds.shard_path(name)
        try:
            poses = ds.poses(name)
        except DatasetError as e:
            reject(EpisodeRejected(str(e)))
            continue
        for tp in poses:
            if ids and tp.traj_id not in ids:
                continue
            try:
                eps.append(_episode(tp, ds.root, scene_dir))
            except (ValueError, TypeError, KeyError, IndexError, OverflowError, RecursionError) as e:
                reject(EpisodeRejected(f"{sp}: episode {tp.traj_id!r}: {e}"), tp.traj_id)
    eps.sort(key=lambda e: e.episode_id)
    if ids:
        want = set(ids)
        missing = want - {e.episode_id for e in eps} - refused_ids
        if missing:
            raise DatasetError(f"{root}: no episode(s) {', '.join(sorted(missing))}")
    if limit is not None:
        eps = eps[: int(limit)]
    if not eps:
        why = f" ({len(rejected)} rejected; the first: {rejected[0]})" if rejected else ""
        raise DatasetError(f"{root}: the dataset holds no episode that can be evaluated{why}")
    return eps


def episode_seed(episode_id: str, seed: int) -> int:
    """A stable 63-bit seed per (episode, seed), independent of process, order and Python's hash salt."""
    import hashlib

    h = hashlib.sha256(f"{episode_id}:{int(seed)}".encode()).digest()
    return int.from_bytes(h[:8], "little") & ((1 << 63) - 1)
