"""Build small, deterministic format-v1 datasets for tests (and the loader benchmark).

``make_dataset(path)`` writes a real dataset through the store (``metricnet_data.store.builder.build_dataset``):
``n_traj`` trajectories of ``frames`` frames each, one source per trajectory. Each trajectory is a smooth curve
(heading rate and speed vary sinusoidally, so phi_gt varies from segment to segment) starting at a random
world pose (so the local-frame transform is exercised), at ``rate_hz``. Frames are procedurally drawn JPEGs
(cv2.imencode): a horizon and vertical posts whose image position follows the robot's heading, a little
seeded noise, and the text ``<traj>:<frame>`` in a corner. Everything depends only on the arguments.

``trajectory_poses(index, frames, seed)`` gives the exact poses of trajectory ``index`` (tests compute expected
labels from them); ``traj_id(name, index)`` its id. Typical use::

    from dataset_factory import make_dataset, trajectory_poses
    root = make_dataset(tmp_path / "ds", n_traj=3, frames=40)

Roughly 5 ms per 160x120 frame on one core; keep fixtures at a few hundred frames.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np

from metricnet_data.core.trajectory import Trajectory
from metricnet_data.store.source_files import Source
from metricnet_data.store.builder import build_dataset

RATE_HZ = 4.0


def traj_id(name: str, index: int) -> str:
    return f"{name}_{index:03d}"


def trajectory_poses(index: int, frames: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(position (T, 2), yaw (T,)) of fixture trajectory ``index``: a smooth curve with varying speed."""
    rng = np.random.default_rng([seed, index, 1])
    dt = 1.0 / RATE_HZ
    j = np.arange(frames, dtype=np.float64)
    base = rng.uniform(0.4, 1.2)  # m/s
    speed = base * (1.0 + 0.6 * np.sin(2 * np.pi * j / rng.uniform(15, 40) + rng.uniform(0, 2 * np.pi)))
    omega = rng.uniform(0.2, 0.6) * np.sin(2 * np.pi * j / rng.uniform(20, 50) + rng.uniform(0, 2 * np.pi))
    yaw = rng.uniform(-np.pi, np.pi) + np.concatenate([[0.0], np.cumsum(omega[:-1] * dt)])
    step = speed[:-1, None] * dt * np.stack([np.cos(yaw[:-1]), np.sin(yaw[:-1])], axis=1)
    position = rng.uniform(-20, 20, size=2) + np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
    return position, yaw


def draw_frame(index: int, frame: int, yaw: float, size: tuple[int, int], seed: int = 0, noise: float = 8.0) -> np.ndarray:
    """A BGR uint8 image (size = (width, height)) for frame ``frame`` of trajectory ``index``."""
    w, h = size
    rng = np.random.default_rng([seed, index, frame, 2])
    img = np.empty((h, w, 3), dtype=np.uint8)
    horizon = h // 2 + int(0.1 * h * np.sin(0.7 * index + 0.05 * frame))
    sky = np.array([200, 170 + 7 * (index % 8), 120], dtype=np.uint8)
    ground = np.array([60 + 20 * (index % 5), 110, 90 + 13 * (index % 7)], dtype=np.uint8)
    img[:horizon] = sky
    img[horizon:] = ground
    # posts at fixed world bearings: their image column moves as the heading turns (60 degree field of view)
    for k in range(12):
        bearing = np.angle(np.exp(1j * (2 * np.pi * k / 12 - yaw)))
        if abs(bearing) < np.pi / 6:
            x = int((0.5 - bearing / (np.pi / 3)) * w)
            colour = tuple(int(c) for c in ((40 * k) % 255, (90 + 50 * k) % 255, (200 - 30 * k) % 255))
            cv2.rectangle(img, (x - w // 40, horizon - h // 4), (x + w // 40, horizon + h // 10), colour, -1)
    if noise > 0:  # grain at half resolution: texture like gravel or carpet, and cheap to draw
        n = rng.standard_normal(((h + 1) // 2, (w + 1) // 2, 3), dtype=np.float32) * np.float32(noise)
        n = cv2.resize(n, (w, h), interpolation=cv2.INTER_LINEAR)
        img = np.clip(img.astype(np.float32) + n, 0, 255).astype(np.uint8)
    scale = max(h / 240.0, 0.3)
    cv2.putText(img, f"{index}:{frame}", (2, int(14 * scale) + 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale,
                (255, 255, 255), 1, cv2.LINE_AA)
    return img


def _jpegs(p: dict, yaw: np.ndarray) -> Iterator[bytes]:
    for j in range(p["frames"]):
        img = draw_frame(p["index"], j, float(yaw[j]), tuple(p["size"]), p["seed"], p["noise"])
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(p["quality"])])
        assert ok
        yield buf.tobytes()


def read_fixture(source: Source, cfg: dict) -> Iterator[Trajectory]:
    """The read_fn of fixture sources (module level so worker processes can unpickle it)."""
    p = source.params
    position, yaw = trajectory_poses(p["index"], p["frames"], p["seed"])
    w, h = p["size"]
    yield Trajectory(
        traj_id=traj_id(p["name"], p["index"]),
        dataset=p["name"],
        source=source.key,
        images=_jpegs(p, yaw),
        position=position,
        yaw=yaw,
        camera={"model": "pinhole", "width": w, "height": h, "fx": 0.87 * w, "fy": 0.87 * w, "cx": w / 2,
                "cy": h / 2, "height_m": 0.5},
        robot="fixture",
        environment="sim",
        rate_hz=RATE_HZ,
        split=p["split"],
    )


def make_dataset(
    path: str | Path,
    n_traj: int = 4,
    frames: int = 60,
    image_size: tuple[int, int] = (160, 120),
    seed: int = 0,
    *,
    name: str = "fixture",
    strides: Sequence[int] = (1, 2),
    horizon: int = 8,
    context: int = 4,
    min_phi: float = 0.01,
    test_fraction: float = 0.0,
    splits: Sequence[str] | None = None,
    sources_per_shard: int = 2,
    jpeg_quality: int = 90,
    noise: float = 8.0,
    workers: int = 1,
    force: bool = False,
) -> Path:
    """Write a format-v1 dataset at ``path`` and return the path.

    ``image_size`` is (width, height). ``splits`` fixes each trajectory's split ("train"/"test"/"" = seeded
    rule with ``test_fraction``; the default 0.0 puts everything in train). ``frames`` may be an int or a
    sequence with one length per trajectory.
    """
    lengths = list(frames) if isinstance(frames, Sequence) else [int(frames)] * n_traj
    if len(lengths) != n_traj:
        raise ValueError(f"frames: {len(lengths)} lengths for {n_traj} trajectories")
    if splits is not None and len(splits) != n_traj:
        raise ValueError(f"splits: {len(splits)} entries for {n_traj} trajectories")
    sources = [
        Source(key=f"{name}/{traj_id(name, i)}",
               params={"name": name, "index": i, "frames": lengths[i], "size": [int(image_size[0]), int(image_size[1])],
                       "seed": seed, "quality": jpeg_quality, "noise": float(noise),
                       "split": splits[i] if splits is not None else ""})
        for i in range(n_traj)
    ]
    cfg = {
        "source": {"kind": "fixture", "name": name},
        "store": {"sources_per_shard": sources_per_shard},
        "labels": {"horizon": horizon, "context": context, "strides": [int(s) for s in strides], "min_phi": min_phi,
                   "seed": seed, "test_fraction": test_fraction},
    }
    result = build_dataset(path, name, sources, read_fixture, cfg, workers=workers, force=force)
    if not result.complete or result.rejected:
        raise RuntimeError(f"fixture dataset {path} not built: {result.rejected}")
    return Path(path)


def small_cached_run(root, size=(128, 96)):
    """A few dozen segments (3 trajectories of 24 frames at 64x48, stride 1, a third held out) with their
    stride-16 Lite0 feature cache at ``size``: a training run of a few steps."""
    from metricnet_data.models.encoders.frame_encoder import FrameEncoder
    from metricnet_data.training.features import build_cache

    root = make_dataset(root, n_traj=3, frames=24, image_size=(64, 48), strides=(1,), test_fraction=0.34)
    build_cache(root, FrameEncoder("lite0", size, layer="stride16"), say=lambda m: None)
    return root
