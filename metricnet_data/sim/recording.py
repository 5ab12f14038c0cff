"""One planned episode to one ``Trajectory``: the per-trajectory recording shared by every synthesis backend.

``synth.py`` (the Embree backend and the entry point) and ``habitat_backend.py`` both call these; neither
imports the other's internals. ``scene_seed`` and ``camera_for`` fix the randomness of trajectory k of a scene
(``default_rng([seed, scene_seed, k])``), ``trajectory_record`` renders the episode and wraps it with its
frames, depth, camera, scene and episode attributes.
"""

from __future__ import annotations

import hashlib
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..core.trajectory import Trajectory
from .camera import DEPTH_CONVENTION, Camera, sample_camera

ROBOT = "sim-disc-r0.17"


def scene_seed(seed: int, key: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{seed}:{key}".encode()).digest()[:4], "little")


def safe_name(key: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in key)


def traj_prefix(source) -> str:
    """procedural/scene-0007 -> procedural_scene-0007; mesh files -> <kind>_<scene folder>."""
    if source.path:
        kind = source.params.get("kind", "mesh")
        return safe_name(f"{kind}_{Path(source.key).parent.name or Path(source.key).stem}")
    return safe_name(source.key)


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:  # pragma: no cover - cv2 failure
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def encode_depth(depth: np.ndarray, kind: str) -> np.ndarray | None:
    if kind == "float16":
        return np.minimum(depth, 65000.0).astype(np.float16)
    if kind == "uint16_mm":
        return np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16)
    if kind in ("none", None, False):
        return None
    raise ValueError(f"depth.store must be float16, uint16_mm or none, got {kind!r}")


_ENCODER: list = []
_ENCODER_LOCK = threading.Lock()


def _encoder() -> ThreadPoolExecutor:
    """The process's frame-encoding thread (one: encoding is a small share of a frame's cost; in a forked
    worker a new one is started, threads do not survive the fork)."""
    with _ENCODER_LOCK:
        if not _ENCODER or _ENCODER[0][0] != os.getpid():
            _ENCODER[:] = [(os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="frame-encoder"))]
        return _ENCODER[0][1]


def _encode_batch(rgb: np.ndarray, depth: np.ndarray, quality: int, depth_kind) -> tuple[list[bytes], np.ndarray | None]:
    """JPEGs of a rendered batch (N, H, W, 3) and its depth (N, H, W) encoded as ``depth.store`` says."""
    return [encode_jpeg(im, quality) for im in rgb], encode_depth(depth, depth_kind)


def camera_for(rng, cfg) -> Camera:
    w, h = cfg["image_size"]
    return sample_camera(rng, cfg.get("camera"), width=w, height=h)


def trajectory_record(source, cfg, k, camera, ep, renderer, spec, *, backend, grid_cfg,
                       depth_convention=DEPTH_CONVENTION) -> Trajectory:
    """Render one planned episode and wrap it as a Trajectory (frames, depth, camera, scene and episode attrs)."""
    purpose = cfg["purpose"]
    spacing = cfg["spacing_m"]
    quality = int(cfg.get("jpeg_quality", 90))
    depth_kind = cfg.get("depth", {}).get("store", "float16")
    speed = float(cfg.get("speed_mps", 0.5))
    batch = int(cfg.get("render", {}).get("batch", 64))
    poses = np.c_[ep.position, ep.yaw]
    encode_depth(np.zeros(0, np.float32), depth_kind)  # an unknown depth.store fails before any rendering
    # batch i is encoded (JPEG, depth) on the encoder thread while batch i + 1 renders; cv2 and numpy release
    # the GIL, so the cores never wait on encoding
    pending = []
    for i in range(0, len(poses), batch):
        rgb, dep = renderer.render_batch(poses[i : i + batch], camera, floor_z=ep.floor_z[i : i + batch])
        pending.append(_encoder().submit(_encode_batch, rgb, dep, quality, depth_kind))
    images, depths = [], []
    for f in pending:
        jpegs, d = f.result()
        images.extend(jpegs)
        depths.append(d)
    extras = {}
    if depth_kind not in ("none", None, False):
        extras["depth"] = np.concatenate(depths)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ep.position, axis=0), axis=1))])
    attrs = {
        "scene": spec,
        "purpose": purpose,
        "backend": backend,
        "spacing_m": spacing,
        "depth_convention": depth_convention,
        "depth_encoding": depth_kind,
        "floor_z": float(ep.level_z),
        "geodesic_m": round(float(ep.geodesic_m), 6),
        "path_length_m": round(float(arc[-1]), 6),
        "path_cost": str(getattr(ep, "path_cost", "clearance")),
        "start": [float(ep.position[0, 0]), float(ep.position[0, 1]), float(ep.yaw[0])],
        "goal": [float(ep.position[-1, 0]), float(ep.position[-1, 1]), float(ep.yaw[-1])],
    }
    if purpose == "benchmark":
        attrs["episode"] = {
            "scene": spec,
            "start": attrs["start"],
            "goal": attrs["goal"],
            "floor_z": float(ep.level_z),
            "camera": camera.to_dict(),
            "robot_radius_m": float(grid_cfg.get("robot_radius_m", 0.17)),
            "nav": grid_cfg,
            "topomap_spacing_m": spacing,
            "geodesic_m": attrs["geodesic_m"],
            "path_length_m": attrs["path_length_m"],
            "backend": backend,
        }
    return Trajectory(
        traj_id=f"{traj_prefix(source)}_{k:03d}",
        dataset=cfg.get("dataset", "sim"),
        source=source.key,
        images=images,
        position=ep.position,
        yaw=ep.yaw,
        time=arc / speed,
        camera=camera.to_dict(),
        robot=ROBOT,
        environment="sim",
        rate_hz=speed / spacing,
        extras=extras,
        attrs=attrs,
    )
