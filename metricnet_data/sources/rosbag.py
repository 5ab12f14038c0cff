"""ROS bags (SCAND, TartanDrive, SACSoN): ROS1 ``.bag`` files, ROS2 bag folders, bare ``.mcap`` / ``.db3`` files.

Two streaming passes over each bag, so memory stays flat in bag length:

1. *Index pass*: odometry is read and deserialised in full (small, and every sample is needed to interpolate).
   Image frames are chosen from the message index alone: the image nearest to each tick of the pipeline's rate
   on the receive clock (ROS1: the index rosbags parsed, no image data read; ROS2: one pass over the raw
   messages). Only for the kept frames is ``header.stamp`` read, from the first bytes of the raw record (ROS1
   and CDR both put it at bytes 4..12), and odometry is interpolated at that stamp (position linearly, yaw
   linearly on the unwrapped angle).
2. *Frame pass* (lazy, driven by the store as it writes): only the kept messages are read and deserialised.
   JPEGs are copied; raw images are encoded once.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Iterator

import numpy as np

from ..core.trajectory import SourceError, Trajectory
from ..store.source_files import Source
from .common import camera_for, card, dataset_name, frame_policy, motion_config, trajectory_attrs
from .discovery import check_refused, discover, safe_id
from .jpeg import SOI, FrameError, is_complete
from .motion import MotionConfig, clean, traj_suffix
from .bag_io import COMPRESSED, RAW_ENCODINGS, Bag, MessageIndex, header_stamp_ns
from .bag_plan import BagConfig, plan_bag

log = logging.getLogger("metricnet_data.sources")

BAG_SUFFIXES = (".bag", ".mcap", ".db3")


def is_bag_file(path: Path) -> bool:
    return path.suffix.lower() in BAG_SUFFIXES


def is_ros2_folder(path: Path) -> bool:
    return (path / "metadata.yaml").is_file()


def discover_bags(src: str | Path, cfg: dict | None = None, exclude=None) -> tuple[Path, list[Source]]:
    """ROS1 ``*.bag`` files, ROS2 bag folders (with ``metadata.yaml``) and bare ``*.mcap`` / ``*.db3`` files."""
    return discover(src, is_bag_file, is_ros2_folder, exclude=exclude)


# ---------------------------------------------------------------------------------------------------- frames


def to_jpeg(msg, msgtype: str, policy, where: str, key: str) -> bytes:
    """One kept message as JPEG bytes: compressed JPEGs copied, everything else encoded once."""
    import cv2

    if msgtype == COMPRESSED:
        data = msg.data.tobytes()
        fmt = str(msg.format).lower()
        if data.startswith(SOI) or "jpeg" in fmt or "jpg" in fmt:
            if not is_complete(data):
                raise SourceError(key, f"{where}: compressed image is not a complete JPEG (corrupt or truncated)")
            try:
                return policy.from_jpeg(data)
            except FrameError as e:
                raise SourceError(key, f"{where}: JPEG does not decode: {e}") from None
        from ..core.jpeg import decode

        img = decode(data)
        if img is None:
            raise SourceError(key, f"{where}: compressed image ({msg.format!r}) does not decode")
        return policy.encode(img)
    enc = str(msg.encoding).lower()
    ch = RAW_ENCODINGS.get(enc)
    if ch is None:
        raise SourceError(key, f"{where}: raw image encoding {msg.encoding!r} is not supported "
                               f"({', '.join(RAW_ENCODINGS)}); convert the bag or choose another topic")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = msg.data
    if step < w * ch or len(data) < h * step:
        raise SourceError(key, f"{where}: {enc} image {w}x{h} with step {step} has {len(data)} bytes")
    img = np.asarray(data[: h * step]).reshape(h, step)[:, : w * ch].reshape(h, w, ch)
    if enc == "rgb8":
        img = img[:, :, ::-1]
    elif enc == "rgba8":
        img = img[:, :, [2, 1, 0]]
    elif enc == "bgra8":
        img = img[:, :, :3]
    elif ch == 1:
        img = img[:, :, 0]
    return policy.encode(img)


def _frames(path: str, key: str, cfg: dict, topic: str, msgtype: str, ks: np.ndarray, stamps: np.ndarray,
            recv: np.ndarray, by_receive: bool) -> Iterator[bytes]:
    """Frame pass: reopen the bag and read only the kept messages (ROS1: straight to each record; ROS2: from the
    first kept one on), deserialise each and turn it into JPEG bytes."""
    policy = frame_policy(cfg)
    if not len(ks):
        return
    with Bag(path, key) as bag:
        conns = [c for c in bag.topics[topic].connections if c.msgtype == msgtype]
        index = bag.index(conns) if bag._direct() is not None else MessageIndex(recv, None, None)
        for j, (k, conn, t, raw) in enumerate(bag.read(index, conns, ks)):
            where = f"{topic} message {k}"
            try:
                got = t if by_receive else header_stamp_ns(raw, bag.ros2)
            except ValueError:
                raise SourceError(key, f"{where} is truncated")
            if got != int(stamps[j]):
                raise SourceError(key, f"{where}: the bag changed between the index pass and the frame pass")
            try:
                msg = bag.deserialize(raw, conn)
            except Exception as e:
                raise SourceError(key, f"{where} does not deserialise ({type(e).__name__}: {e})")
            yield to_jpeg(msg, msgtype, policy, where, key)


def read_bag(source: Source, cfg: dict) -> Iterator[Trajectory]:
    check_refused(source)
    bc = BagConfig.from_cfg(cfg)
    policy = frame_policy(cfg)
    motion: MotionConfig = motion_config(cfg)
    with Bag(source.path, source.key) as bag:
        plan = plan_bag(bag, cfg, bc)
    if not len(plan.keep):
        raise SourceError(source.key, f"no image on {plan.topic} falls inside the odometry ({plan.notes})")
    cleaned = clean(plan.position, plan.yaw, motion, time=plan.time, source=source.key, breaks=plan.breaks)
    if not cleaned.pieces:
        raise SourceError(source.key, "no usable frames after cleaning " + str(cleaned.notes())
                          + (f"; {cleaned.warning}" if cleaned.warning else ""))
    c = card(cfg)
    base = safe_id(source.key)
    camera = camera_for(cfg, policy, plan.size)
    rate = float(cfg.get("rate_hz") or 0.0)
    for i, (a, b) in enumerate(cleaned.pieces):
        extra = {k: v for k, v in plan.notes.items()}
        extra["yaw_offset"] = bc.yaw_offset
        yield Trajectory(
            traj_id=base + traj_suffix(i, len(cleaned.pieces)),
            dataset=dataset_name(cfg),
            source=source.key,
            images=_frames(source.path, source.key, cfg, plan.topic, plan.msgtype, plan.keep[a:b],
                           plan.stamps_ns[a:b], plan.recv, plan.by_receive),
            position=plan.position[a:b],
            yaw=plan.yaw[a:b],
            time=plan.time[a:b],
            camera=camera,
            robot=str((bc.robot_by_topic or {}).get(plan.topic) or c.get("robot", "")),
            environment=str(c.get("environment", "")),
            rate_hz=rate,
            attrs=trajectory_attrs(cfg, plan.position[a:b], cleaned, extra),
        )
