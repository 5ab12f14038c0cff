"""Small files in the real raw formats (written with h5py, rosbags' own writers and pickle), plus what they encode.

Every writer returns the ground truth it wrote, so tests compare the ingested dataset against it exactly.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import h5py
import numpy as np

NS = 1_000_000_000
T0_NS = 1_700_000_000 * NS  # bag clock origin


def frame_image(i: int, w: int = 64, h: int = 48) -> np.ndarray:
    """A deterministic BGR image that differs per frame."""
    yy, xx = np.mgrid[0:h, 0:w]
    img = np.stack([(xx * 4 + i * 7) % 256, (yy * 5 + i * 3) % 256, ((xx + yy) * 2 + i * 11) % 256], -1)
    return img.astype(np.uint8)


def jpeg(i: int, w: int = 64, h: int = 48) -> bytes:
    ok, buf = cv2.imencode(".jpg", frame_image(i, w, h), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def straight_path(n: int, step: float, heading: float, start=(1.0, -2.0)) -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(n, dtype=np.float64)
    pos = np.stack([start[0] + k * step * np.cos(heading), start[1] + k * step * np.sin(heading)], 1)
    return pos, np.full(n, heading)


# -------------------------------------------------------------------------------------------------------- RECON


def write_recon(path: Path, n: int = 30, step: float = 0.25, heading: float = 0.3, collision_at: int | None = None,
                position: np.ndarray | None = None, yaw: np.ndarray | None = None, bad_frame: int | None = None) -> dict:
    """An HDF5 file laid out like RECON: |S<n> zero-padded JPEGs, (T, 3) positions, yaw, collision flags."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if position is None:
        position, yaw = straight_path(n, step, heading)
    n = len(position)
    jpegs = [jpeg(i) for i in range(n)]
    if bad_frame is not None:
        jpegs[bad_frame] = b"\x00garbage, not a jpeg"
    width = max(len(b) for b in jpegs) + 17  # fixed length with zero padding, like the release
    coll = np.zeros(n, dtype=bool)
    if collision_at is not None:
        coll[collision_at] = True
    with h5py.File(path, "w") as f:
        f.create_dataset("images/rgb_left", data=np.array(jpegs, dtype=f"S{width}"))
        f.create_dataset("images/rgb_right", data=np.array(jpegs, dtype=f"S{width}"))
        f.create_dataset("images/thermal", data=np.zeros((n, 32, 32), dtype=np.float32))
        pos3 = np.concatenate([position, np.full((n, 1), 0.5)], 1)
        f.create_dataset("jackal/position", data=pos3)
        f.create_dataset("jackal/yaw", data=yaw)
        f.create_dataset("jackal/linear_velocity", data=np.full(n, 0.9))
        f.create_dataset("jackal/angular_velocity", data=np.linspace(-0.1, 0.1, n))
        f.create_dataset("commands/linear_velocity", data=np.full(n, 1.0))
        f.create_dataset("commands/angular_velocity", data=np.zeros(n))
        for k in ("any", "physical", "close", "flipped", "stuck", "outside_geofence"):
            f.create_dataset(f"collision/{k}", data=coll if k in ("any", "physical") else np.zeros(n, bool))
        f.create_dataset("gps/latlong", data=np.zeros((n, 2)))
        f.create_dataset("bumpy", data=np.zeros(n, bool))
    return {"position": position, "yaw": yaw, "jpegs": jpegs, "collision": coll}


# -------------------------------------------------------------------------------------------------------- bags

RACEPAK_MSG = """float64 throttle
float64 brake
string note
"""


@dataclass
class BagSpec:
    """What a fixture bag contains. Odometry follows ``pos(t) = start + v * (t - t_start)`` (linear, so
    interpolation is exact), images are stamped at ``image_rate`` Hz from ``image_t0`` seconds."""

    image_topic: str = "/image_raw/compressed"
    image_type: str = "sensor_msgs/msg/CompressedImage"
    odom_topic: str = "/odom"
    duration_s: float = 6.0
    image_rate: float = 20.0
    image_t0: float = 0.1
    odom_rate: float = 50.0
    odom_t0: float = 0.007
    velocity: tuple[float, float] = (0.6, 0.2)
    yaw_offset_in_bag: float = 0.0  # the bag's yaw = heading - this (TartanDrive: pi/2)
    yaw_rate: float = 0.0  # rad/s added to the heading (for unwrap tests; positions stay linear)
    encoding: str = "bgr8"
    step_pad: int = 8  # raw images: extra bytes per row (step > width * channels)
    width: int = 64
    height: int = 48
    receive_delay_s: float = 0.03  # bag (receive) time = header stamp + delay
    extra_topics: bool = True  # /cmd (Twist) and /racepak (custom type) on the side
    jump_at_s: float | None = None  # odometry jumps by 50 m at this time
    nan_at_s: tuple[float, float] | None = None  # odometry is NaN between these times
    stamp_reset_at: int | None = None  # image index from which header stamps restart stamp_reset_s earlier
    stamp_reset_s: float = 1.0
    stop_between: tuple[float, float] | None = None  # the robot stands still between these times
    reverse_between: tuple[float, float] | None = None  # the robot drives backwards between these times
    zero_stamps: bool = False
    n_images_override: int | None = None
    image_times: list = field(default_factory=list)


def _path_at(spec: BagSpec, t: np.ndarray) -> np.ndarray:
    """Distance-like parameter s(t) along the velocity direction (piecewise linear in t)."""
    s = np.array(t, dtype=np.float64)
    if spec.stop_between:
        a, b = spec.stop_between
        s = np.where(t < a, t, np.where(t < b, a, t - (b - a)))
    if spec.reverse_between:
        a, b = spec.reverse_between
        s = np.where(t < a, t, np.where(t < b, a - (t - a), a - (b - a) + (t - b)))
    return s


def odom_truth(spec: BagSpec, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position and heading (world, true) at times t (seconds from the bag origin)."""
    s = _path_at(spec, t)
    pos = np.stack([1.0 + spec.velocity[0] * s, -2.0 + spec.velocity[1] * s], 1)
    heading = np.arctan2(spec.velocity[1], spec.velocity[0]) + spec.yaw_rate * t
    return pos, heading


def image_stamps(spec: BagSpec) -> np.ndarray:
    n = spec.n_images_override or int(np.floor((spec.duration_s - spec.image_t0 - 0.1) * spec.image_rate)) + 1
    return spec.image_t0 + np.arange(n) / spec.image_rate


def _quat(yaw: float):
    return 0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))


def _ns(t: float) -> int:
    return T0_NS + int(round(t * NS))


def _stamp(ts_types, t_ns: int):
    return ts_types["builtin_interfaces/msg/Time"](sec=t_ns // NS, nanosec=t_ns % NS)


def _header(store, t_ns: int, frame: str, ros2: bool):
    H = store.types["std_msgs/msg/Header"]
    if ros2:
        return H(stamp=_stamp(store.types, t_ns), frame_id=frame)
    return H(seq=0, stamp=_stamp(store.types, t_ns), frame_id=frame)


def _image_msg(store, spec: BagSpec, i: int, t_ns: int, ros2: bool):
    hdr = _header(store, t_ns, "camera", ros2)
    if spec.image_type.endswith("CompressedImage"):
        data = np.frombuffer(jpeg(i, spec.width, spec.height), np.uint8)
        return store.types[spec.image_type](header=hdr, format="rgb8; jpeg compressed bgr8", data=data)
    img = frame_image(i, spec.width, spec.height)
    if spec.encoding == "rgb8":
        img = img[:, :, ::-1]
    elif spec.encoding == "mono8":
        img = img[:, :, :1]
    ch = img.shape[2]
    step = spec.width * ch + spec.step_pad
    rows = np.zeros((spec.height, step), np.uint8)
    rows[:, : spec.width * ch] = img.reshape(spec.height, -1)
    return store.types[spec.image_type](header=hdr, height=spec.height, width=spec.width, encoding=spec.encoding,
                                        is_bigendian=0, step=step, data=rows.reshape(-1))


def _odom_msg(store, t_ns: int, pos, yaw: float, ros2: bool):
    T = store.types
    qx, qy, qz, qw = _quat(yaw)
    pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=float(pos[0]), y=float(pos[1]), z=0.0),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))
    twist = T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                                         angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0))
    return T["nav_msgs/msg/Odometry"](
        header=_header(store, t_ns, "odom", ros2), child_frame_id="base_link",
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)))


def _messages(store, spec: BagSpec, ros2: bool):
    """(topic, receive ns, msg) in receive order; the ground truth of the images goes into spec.image_times."""
    out = []
    ist = image_stamps(spec)
    for i, t in enumerate(ist):
        stamp = t - spec.stamp_reset_s if (spec.stamp_reset_at is not None and i >= spec.stamp_reset_at) else t
        t_ns = 0 if spec.zero_stamps else _ns(stamp)
        out.append((spec.image_topic, _ns(t + spec.receive_delay_s), _image_msg(store, spec, i, t_ns, ros2)))
    n_odom = int(np.floor((spec.duration_s - spec.odom_t0) * spec.odom_rate)) + 1
    ot = spec.odom_t0 + np.arange(n_odom) / spec.odom_rate
    pos, heading = odom_truth(spec, ot)
    for j, t in enumerate(ot):
        p = pos[j].copy()
        if spec.jump_at_s is not None and t >= spec.jump_at_s:
            p = p + np.array([50.0, 0.0])
        if spec.nan_at_s is not None and spec.nan_at_s[0] <= t < spec.nan_at_s[1]:
            p = np.array([np.nan, np.nan])
        t_ns = 0 if spec.zero_stamps else _ns(t)
        out.append((spec.odom_topic, _ns(t + 0.002), _odom_msg(store, t_ns, p, heading[j] - spec.yaw_offset_in_bag, ros2)))
    if spec.extra_topics:
        T = store.types
        for k in range(int(spec.duration_s * 10)):
            t = k / 10
            tw = T["geometry_msgs/msg/Twist"](linear=T["geometry_msgs/msg/Vector3"](x=1.0, y=0.0, z=0.0),
                                             angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.1))
            out.append(("/cmd", _ns(t + 0.001), tw))
            out.append(("/racepak/controls", _ns(t + 0.004),
                        T["racepak_msgs/msg/RpControls"](throttle=0.5, brake=0.0, note="x")))
    out.sort(key=lambda m: m[1])
    return out


def _store(ros2: bool):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    store.register(get_types_from_msg(RACEPAK_MSG, "racepak_msgs/msg/RpControls"))
    return store


def write_ros1_bag(path: Path, spec: BagSpec, compression: str | None = None) -> BagSpec:
    from rosbags.rosbag1 import Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    store = _store(False)
    msgs = _messages(store, spec, ros2=False)
    w = Writer(path)
    if compression:
        w.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
    with w:
        conns = {}
        for topic, _, msg in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msg.__msgtype__, typestore=store)
        for topic, t, msg in msgs:
            w.write(conns[topic], t, store.serialize_ros1(msg, msg.__msgtype__))
    return spec


def write_ros2_bag(path: Path, spec: BagSpec, mcap: bool = False) -> BagSpec:
    from rosbags.rosbag2 import StoragePlugin, Writer

    path.parent.mkdir(parents=True, exist_ok=True)
    store = _store(True)
    msgs = _messages(store, spec, ros2=True)
    plugin = StoragePlugin.MCAP if mcap else StoragePlugin.SQLITE3
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conns = {}
        for topic, _, msg in msgs:
            if topic not in conns:
                conns[topic] = w.add_connection(topic, msg.__msgtype__, typestore=store)
        for topic, t, msg in msgs:
            w.write(conns[topic], t, store.serialize_cdr(msg, msg.__msgtype__))
    return spec


def expected_bag_frames(spec: BagSpec, rate: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(kept image indices, their positions, their headings) for a clean bag resampled at ``rate``."""
    ist = image_stamps(spec)
    every = int(round(spec.image_rate / rate))
    idx = np.arange(0, len(ist), every)
    pos, heading = odom_truth(spec, ist[idx])
    return idx, pos, np.angle(np.exp(1j * heading))


# -------------------------------------------------------------------------------------------------------- GNM


def write_gnm_traj(folder: Path, n: int = 25, step: float = 0.12, heading: float = -0.4, yaw_2d: bool = False,
                   data: object = None, bad_frame: int | None = None, missing_frame: int | None = None) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    pos, yaw = straight_path(n, step, heading, start=(0.0, 0.0))
    jpegs = []
    for i in range(n):
        b = jpeg(i)
        if i == bad_frame:
            b = b[: len(b) // 2]
        jpegs.append(b)
        if i != missing_frame:
            (folder / f"{i}.jpg").write_bytes(b)
    obj = data if data is not None else {"position": pos, "yaw": yaw[:, None] if yaw_2d else yaw}
    with open(folder / "traj_data.pkl", "wb") as f:
        pickle.dump(obj, f)
    return {"position": pos, "yaw": yaw, "jpegs": jpegs}


class _Boom:
    """Unpickling this runs ``os.system`` (writes a marker file): what a malicious traj_data.pkl does."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def write_malicious_gnm_traj(folder: Path, marker: Path) -> None:
    write_gnm_traj(folder, n=12, data={"position": np.zeros((12, 2)), "yaw": _Boom(marker)})


def write_splits(root: Path, name: str, train: list[str], test: list[str]) -> Path:
    for split, names in (("train", train), ("test", test)):
        d = root / name / split
        d.mkdir(parents=True, exist_ok=True)
        (d / "traj_names.txt").write_text("".join(f"{x}\n" for x in names))
    return root


def truncate(path: Path, fraction: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])


# -------------------------------------------------------------------------------------------------------- reading back


def read_dataset(root: Path) -> dict:
    """Everything a test checks: manifest, segments, and per trajectory its arrays, JPEG bytes and attributes."""
    import json

    import pandas as pd

    root = Path(root)
    manifest = json.loads((root / "manifest.json").read_text())
    trajs = {}
    for shard in manifest["shards"]:
        with h5py.File(root / "shards" / shard["file"], "r") as f:
            for tid, g in f["trajectories"].items():
                trajs[tid] = {
                    "shard": shard["file"],
                    **{k: g[k][()] for k in g.keys() if k != "images"},
                    "images": [g["images"][i].tobytes() for i in range(len(g["images"]))],
                    "attrs": {k: (v.decode() if isinstance(v, bytes) else v) for k, v in g.attrs.items()},
                }
    return {"manifest": manifest, "segments": pd.read_parquet(root / "segments.parquet"), "trajs": trajs}


def shard_hashes(root: Path) -> dict:
    import hashlib

    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted((Path(root) / "shards").glob("*.h5"))}
