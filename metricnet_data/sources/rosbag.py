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

import bisect
import logging
import os
import re
import struct
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..core.geometry import wrap_angle, yaw_from_quaternion
from ..core.trajectory import SourceError, Trajectory
from ..store.builder import Source
from .common import camera_for, card, dataset_name, frame_policy, motion_config, trajectory_attrs
from .discovery import check_refused, discover, safe_id
from .jpeg import SOI, is_complete, jpeg_size
from .motion import MotionConfig, clean, split_ranges, traj_suffix

log = logging.getLogger("metricnet_data.sources")

COMPRESSED = "sensor_msgs/msg/CompressedImage"
RAW = "sensor_msgs/msg/Image"
ODOMETRY = "nav_msgs/msg/Odometry"
IMAGE_TYPES = (COMPRESSED, RAW)
RAW_ENCODINGS = {"bgr8": 3, "rgb8": 3, "mono8": 1, "bgra8": 4, "rgba8": 4}
BAG_SUFFIXES = (".bag", ".mcap", ".db3")

_STORES: dict = {}


def is_bag_file(path: Path) -> bool:
    return path.suffix.lower() in BAG_SUFFIXES


def is_ros2_folder(path: Path) -> bool:
    return (path / "metadata.yaml").is_file()


def discover_bags(src: str | Path, cfg: dict | None = None, exclude=None) -> tuple[Path, list[Source]]:
    """ROS1 ``*.bag`` files, ROS2 bag folders (with ``metadata.yaml``) and bare ``*.mcap`` / ``*.db3`` files."""
    return discover(src, is_bag_file, is_ros2_folder, exclude=exclude)


# ---------------------------------------------------------------------------------------------------- bag access


def _typestore(ros2: bool):
    from rosbags.typesys import Stores, get_typestore

    key = "ros2" if ros2 else "ros1"
    if key not in _STORES:
        _STORES[key] = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    return _STORES[key]


class Bag:
    """One bag opened with rosbags' own reader; deserialisers chosen per connection."""

    def __init__(self, path: str, key: str):
        self.path = Path(path)
        self.key = key
        self.ros2 = self.path.is_dir() or self.path.suffix.lower() in (".mcap", ".db3")
        self.reader = None
        self._stores: dict[int, object] = {}

    def __enter__(self) -> "Bag":
        try:
            if self.ros2:
                from rosbags.rosbag2 import Reader
            else:
                from rosbags.rosbag1 import Reader
            self.reader = Reader(self.path)
            self.reader.open()
        except Exception as e:  # rosbags raises ReaderError, but a damaged file can raise anything
            self.reader = None
            raise SourceError(self.key, f"not a readable {'ROS2' if self.ros2 else 'ROS1'} bag "
                                        f"({type(e).__name__}: {e}); the file may be truncated or still being copied")
        return self

    def __exit__(self, *exc):
        if self.reader is not None:
            try:
                self.reader.close()
            except Exception:
                pass
            self.reader = None
        return False

    @property
    def topics(self) -> dict:
        return self.reader.topics

    def choose(self, candidates: list, role: str, allowed: tuple[str, ...]) -> tuple[str, str, list]:
        """The first candidate topic with messages and an allowed type: (topic, msgtype, connections)."""
        topics = self.topics
        tried = []
        for cand in candidates:
            topic = cand["topic"] if isinstance(cand, dict) else str(cand)
            want = cand.get("type") if isinstance(cand, dict) else None
            info = topics.get(topic)
            if info is None or not info.msgcount:
                tried.append(f"{topic} (absent)" if info is None else f"{topic} (no messages)")
                continue
            conns = [c for c in info.connections if c.msgtype in allowed and (want is None or c.msgtype == want)]
            if not conns:
                have = sorted({c.msgtype for c in info.connections})
                tried.append(f"{topic} (type {', '.join(have)}, expected {want or ' or '.join(allowed)})")
                continue
            return topic, conns[0].msgtype, conns
        present = ", ".join(f"{t} ({i.msgtype})" for t, i in sorted(topics.items())) or "none"
        raise SourceError(self.key, f"no usable {role} topic: tried {'; '.join(tried) or 'nothing'}. "
                                    f"Topics in the bag: {present}. Set the {role} topics in the pipeline file")

    def _store_for(self, conn):
        st = self._stores.get(conn.id)
        if st is not None:
            return st
        st = _typestore(self.ros2)
        if not self.ros2 and conn.digest and conn.msgtype in st.fielddefs:
            if st.generate_msgdef(conn.msgtype)[1] != conn.digest and conn.msgdef.data:
                from rosbags.typesys import Stores, get_types_from_msg, get_typestore

                st = get_typestore(Stores.EMPTY)  # the bag embeds a different definition: use the bag's own
                st.register(get_types_from_msg(conn.msgdef.data, conn.msgtype))
        self._stores[conn.id] = st
        return st

    def deserialize(self, raw: bytes, conn):
        st = self._store_for(conn)
        if self.ros2:
            return st.deserialize_cdr(raw, conn.msgtype)
        return st.deserialize_ros1(raw, conn.msgtype)

    def messages(self, conns: list, start: int | None = None, stop: int | None = None):
        try:
            yield from self.reader.messages(connections=conns, start=start, stop=stop)
        except SourceError:
            raise
        except Exception as e:
            raise SourceError(self.key, f"bag data is corrupt ({type(e).__name__}: {e}); the file may be truncated")

    # -- the message index: receive times without reading data (ROS1), random access to chosen messages

    def _direct(self):
        """Random access into a ROS1 bag through the index rosbags already parsed; None for ROS2."""
        if self.ros2:
            return None
        if not hasattr(self, "_ros1"):
            try:
                self._ros1 = Ros1Direct(self.reader)
            except (AttributeError, ImportError, KeyError):  # another rosbags layout: use the generic path
                self._ros1 = None
        return self._ros1

    def index(self, conns: list) -> "MessageIndex":
        """Receive times of every message on ``conns`` in message order. ROS1: read from the bag's index only;
        ROS2: one pass over the raw messages, keeping the header stamps read from their first bytes."""
        d = self._direct()
        if d is not None:
            entries = d.entries(conns)
            return MessageIndex(np.fromiter((e.time for e in entries), dtype=np.int64, count=len(entries)), entries, None)
        recv, stamps = array("q"), array("q")
        for _, t, raw in self.messages(conns):
            recv.append(t)
            try:
                stamps.append(header_stamp_ns(raw, True))
            except ValueError:
                raise SourceError(self.key, f"message {len(recv) - 1} on {conns[0].topic} is truncated")
        return MessageIndex(np.frombuffer(recv, np.int64).copy(), None, np.frombuffer(stamps, np.int64).copy())

    def read(self, index: "MessageIndex", conns: list, ks) -> Iterator[tuple[int, object, int, bytes]]:
        """(k, connection, receive time, raw) for the messages at positions ``ks`` (ascending) of ``index``."""
        ks = [int(k) for k in ks]
        if not ks:
            return
        d = self._direct()
        if d is not None:
            for k in ks:
                try:
                    conn, raw = d.read(index.entries[k])
                except SourceError:
                    raise
                except Exception as e:
                    raise SourceError(self.key, f"bag data is corrupt at message {k} of {conns[0].topic} "
                                                f"({type(e).__name__}: {e}); the file may be truncated")
                yield k, conn, index.entries[k].time, raw
            return
        k = bisect.bisect_left(index.recv.tolist(), int(index.recv[ks[0]]))
        want = iter(ks)
        nxt = next(want)
        for conn, t, raw in self.messages(conns, start=int(index.recv[ks[0]]), stop=int(index.recv[ks[-1]]) + 1):
            if k == nxt:
                yield k, conn, t, raw
                nxt = next(want, None)
                if nxt is None:
                    return
            k += 1
        raise SourceError(self.key, f"{conns[0].topic}: message {nxt} is missing; the bag changed while reading")

    def stamps(self, index: "MessageIndex", conns: list, ks) -> np.ndarray:
        """Header stamps of the messages at positions ``ks``: from the first bytes of each record only."""
        if index.stamps is not None:
            return index.stamps[np.asarray(ks, dtype=np.int64)]
        d = self._direct()
        out = np.empty(len(ks), dtype=np.int64)
        for j, k in enumerate(ks):
            try:
                head = d.read(index.entries[int(k)], limit=12)[1]
                out[j] = header_stamp_ns(head, False)
            except ValueError:
                raise SourceError(self.key, f"message {int(k)} on {conns[0].topic} is truncated")
            except SourceError:
                raise
            except Exception as e:
                raise SourceError(self.key, f"bag data is corrupt at message {int(k)} of {conns[0].topic} "
                                            f"({type(e).__name__}: {e}); the file may be truncated")
        return out

    def all_raw(self, conns: list) -> Iterator[tuple[object, int, bytes]]:
        """Every message on ``conns`` (ROS1: one small read per record, other topics' data never read)."""
        d = self._direct()
        if d is None:
            yield from self.messages(conns)
            return
        index = self.index(conns)
        for _, conn, t, raw in self.read(index, conns, range(len(index.recv))):
            yield conn, t, raw


@dataclass
class MessageIndex:
    recv: np.ndarray  # receive (bag) time of each message, ns, in message order
    entries: list | None  # ROS1: rosbags' index entries (time, chunk position, offset)
    stamps: np.ndarray | None  # ROS2: header stamps of every message (read in the index pass)


class Ros1Direct:
    """Reads single ROS1 message records at index entries (rosbags parsed the index). Uncompressed chunks are read
    with one ``pread`` per record, only the bytes asked for; compressed chunks are decompressed once each (the
    last one is cached)."""

    _MSGDATA, _CONNECTION = 0x02, 0x07

    def __init__(self, reader):
        from rosbags.rosbag1 import reader as r1

        self.reader = reader
        self.r1 = r1
        self.identity = r1.decompressors["none"]
        self.conns = {c.id: c for c in reader.connections}
        self._chunk: tuple[int | None, bytes] = (None, b"")
        _ = reader.indexes, reader.chunks  # fail early (AttributeError) on another layout
        self.fd = reader.bio.fileno()

    def entries(self, conns: list) -> list:
        import heapq

        return list(heapq.merge(*(self.reader.indexes[c.id] for c in conns)))

    @staticmethod
    def _fields(buf: bytes, start: int, end: int) -> dict:
        out = {}
        pos = start
        while pos < end:
            (n,) = struct.unpack_from("<I", buf, pos)
            pos += 4
            name, sep, value = buf[pos : pos + n].partition(b"=")
            if not sep or pos + n > end:
                raise ValueError("damaged record header")
            out[name] = value
            pos += n
        return out

    def read(self, entry, limit: int | None = None) -> tuple[object, bytes]:
        chunk = self.reader.chunks[entry.chunk_pos]
        if chunk.decompressor is self.identity:
            fd, base = self.fd, chunk.datapos

            def get(pos: int, n: int) -> bytes:
                return os.pread(fd, n, base + pos)
        else:
            if self._chunk[0] != entry.chunk_pos:
                self.reader.bio.seek(chunk.datapos)
                self._chunk = (entry.chunk_pos, chunk.decompressor(self.r1.read_bytes(self.reader.bio, chunk.datasize)))
            data = self._chunk[1]

            def get(pos: int, n: int) -> bytes:
                return data[pos : pos + n]
        pos = entry.offset
        window = 256 + (1024 if limit is None else limit)  # header + small messages in one read
        while True:
            buf = get(pos, window)
            if len(buf) < 4:
                raise ValueError("record runs past the end of its chunk")
            (hlen,) = struct.unpack_from("<I", buf, 0)
            if len(buf) < 8 + hlen:
                buf = get(pos, 8 + hlen + (0 if limit is None else limit))
                if len(buf) < 8 + hlen:
                    raise ValueError("record runs past the end of its chunk")
            fields = self._fields(buf, 4, 4 + hlen)
            (dlen,) = struct.unpack_from("<I", buf, 4 + hlen)
            op = fields.get(b"op", b"\0")[0]
            if op != self._CONNECTION:
                break
            pos += 8 + hlen + dlen
        if op != self._MSGDATA:
            raise ValueError("expected a message record at an index entry")
        sec, nsec = struct.unpack("<II", fields[b"time"])
        if sec * 1_000_000_000 + nsec != entry.time:
            raise ValueError("index entry and message record disagree on the time")
        (conn,) = struct.unpack("<I", fields[b"conn"])
        n = dlen if limit is None else min(dlen, limit)
        start = 8 + hlen
        raw = buf[start : start + n] if start + n <= len(buf) else get(pos + start, n)
        if len(raw) < n:
            raise ValueError("message runs past the end of its chunk")
        return self.conns[conn], raw


def header_stamp_ns(raw: bytes, ros2: bool) -> int:
    """``header.stamp`` of a raw message whose first field is a std_msgs/Header, without deserialising it."""
    if len(raw) < 12:
        raise ValueError("message shorter than its header")
    if ros2:
        fmt = "<iI" if raw[1] in (1, 3) else ">iI"  # CDR encapsulation: 0x0001 / 0x0003 little endian
        sec, nsec = struct.unpack_from(fmt, raw, 4)
    else:
        sec, nsec = struct.unpack_from("<II", raw, 4)
    return int(sec) * 1_000_000_000 + int(nsec)


# ---------------------------------------------------------------------------------------------------- planning


def parse_angle(v) -> float:
    """An angle in radians from a number or an expression like ``pi/2``, ``-pi``, ``0.5*pi``."""
    if isinstance(v, (int, float)):
        return float(v)
    s = str(v).replace(" ", "").lower()
    m = re.fullmatch(r"([+-]?)(\d*\.?\d*)\*?pi(?:/(\d*\.?\d+))?", s)
    if m:
        sign = -1.0 if m.group(1) == "-" else 1.0
        mult = float(m.group(2)) if m.group(2) else 1.0
        div = float(m.group(3)) if m.group(3) else 1.0
        return sign * mult * np.pi / div
    try:
        return float(s)
    except ValueError:
        raise ValueError(f"bag.yaw_offset: cannot read {v!r} as an angle (a number in radians, or pi/2, -pi, ...)")


@dataclass
class BagConfig:
    image_topics: list
    odom_topics: list
    yaw_offset: float = 0.0
    time_source: str = "header"  # header | receive
    max_odom_gap_s: float = 0.5  # an image farther than this from odometry on either side is dropped
    max_speed_mps: float = 10.0  # odometry faster than this between two samples is a jump: split
    robot_by_topic: dict | None = None  # image topic -> robot name (SCAND: Spot or Jackal, told by the topic)

    @classmethod
    def from_cfg(cls, cfg: dict) -> "BagConfig":
        b = dict(cfg.get("bag") or {})
        if not b.get("image_topics") or not b.get("odom_topics"):
            raise ValueError("the pipeline needs bag.image_topics and bag.odom_topics")
        off = parse_angle(b.get("yaw_offset", 0.0))
        c = cls(image_topics=list(b["image_topics"]), odom_topics=list(b["odom_topics"]), yaw_offset=float(off),
                time_source=str(b.get("time_source", "header")), max_odom_gap_s=float(b.get("max_odom_gap_s", 0.5)),
                max_speed_mps=float(b.get("max_speed_mps", 10.0)), robot_by_topic=dict(b.get("robot_by_topic") or {}))
        if c.time_source not in ("header", "receive"):
            raise ValueError(f"bag.time_source must be header or receive (got {c.time_source!r})")
        return c


def resample(stamps: np.ndarray, rate: float) -> np.ndarray:
    """Indices of the frames nearest to each tick t0 + k/rate (within half a period), unique and in order.

    Ticks are laid on the first frame's time, so the output rate is the nominal one and does not drift.
    """
    n = len(stamps)
    if n == 0 or rate <= 0:
        return np.arange(n)
    period = 1.0 / rate
    ticks = stamps[0] + period * np.arange(int(np.floor((stamps[-1] - stamps[0]) / period + 1e-9)) + 1)
    j = np.clip(np.searchsorted(stamps, ticks), 1, max(n - 1, 1))
    left = np.clip(j - 1, 0, n - 1)
    right = np.clip(j, 0, n - 1)
    pick = np.where(np.abs(stamps[left] - ticks) <= np.abs(stamps[right] - ticks), left, right)
    ok = np.abs(stamps[pick] - ticks) <= 0.5 * period + 1e-9
    return np.unique(pick[ok])


@dataclass
class Plan:
    topic: str
    msgtype: str
    keep: np.ndarray  # positions (in message order on the image topic) of the kept frames
    recv: np.ndarray  # receive time (ns) of every image message, in message order
    stamps_ns: np.ndarray  # stamp (ns) of each kept frame (header stamp, or receive time as a fallback)
    time: np.ndarray  # seconds, kept frames
    position: np.ndarray
    yaw: np.ndarray
    breaks: np.ndarray  # (kept-1,) bool: another odometry run / an image stamp reset between two kept frames
    by_receive: bool
    size: tuple[int, int] | None
    notes: dict


def _odometry_runs(t: np.ndarray, x: np.ndarray, y: np.ndarray, bc: BagConfig) -> list[tuple[int, int]]:
    n = len(t)
    bad = ~(np.isfinite(t) & np.isfinite(x) & np.isfinite(y))
    if n < 2:
        return [(0, n)] if n and not bad[0] else []
    dt = np.diff(t)
    with np.errstate(invalid="ignore"):
        step = np.hypot(np.diff(x), np.diff(y))
        cut = (dt <= 0) | (dt > bc.max_odom_gap_s) | (step > bc.max_speed_mps * np.maximum(dt, 0) + 0.05)
    return [(a, b) for a, b in split_ranges(n, bad, cut) if b - a >= 2]


def odometry_fields(raw: bytes, ros2: bool) -> tuple[int, float, float, float, float, float, float]:
    """(stamp ns, x, y, qx, qy, qz, qw) read straight from a serialised nav_msgs/Odometry (standard layout)."""
    if ros2:
        e = "<" if raw[1] in (1, 3) else ">"
        sec, nsec = struct.unpack_from(e + "iI", raw, 4)
        pos = 4 + 8  # body offsets count from byte 4 (after the encapsulation header)
        for _ in range(2):  # header.frame_id, child_frame_id
            pos = 4 + ((pos - 4 + 3) & ~3)
            (n,) = struct.unpack_from(e + "I", raw, pos)
            pos += 4 + n
        pos = 4 + ((pos - 4 + 7) & ~7)
        x, y, _, qx, qy, qz, qw = struct.unpack_from(e + "7d", raw, pos)
    else:
        _, sec, nsec = struct.unpack_from("<3I", raw, 0)
        pos = 12
        for _ in range(2):
            (n,) = struct.unpack_from("<I", raw, pos)
            pos += 4 + n
        x, y, _, qx, qy, qz, qw = struct.unpack_from("<7d", raw, pos)
    return int(sec) * 1_000_000_000 + int(nsec), x, y, qx, qy, qz, qw


def _odometry_decoded(m) -> tuple[int, float, float, float, float, float, float]:
    q, p, st = m.pose.pose.orientation, m.pose.pose.position, m.header.stamp
    return (int(st.sec) * 1_000_000_000 + int(st.nanosec), float(p.x), float(p.y), float(q.x), float(q.y),
            float(q.z), float(q.w))


def read_odometry(bag: Bag, oconns: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Every odometry sample: (header stamp ns, receive ns, x, y, yaw); undecodable samples are counted.

    The fields are read straight from the serialised message; the first message of each connection is also
    deserialised with rosbags and must agree, otherwise that connection is deserialised message by message."""
    ot, orecv = array("q"), array("q")
    vals = array("d")  # x, y, qx, qy, qz, qw per sample
    fast: dict[int, bool] = {}
    bad = 0
    for conn, t, raw in bag.all_raw(oconns):
        try:
            if conn.id not in fast:
                ref = _odometry_decoded(bag.deserialize(raw, conn))
                try:
                    got = odometry_fields(raw, bag.ros2)
                    fast[conn.id] = all(a == b or (a != a and b != b) for a, b in zip(got, ref))  # NaN-aware
                except struct.error:
                    fast[conn.id] = False
                row = ref
            elif fast[conn.id]:
                row = odometry_fields(raw, bag.ros2)
            else:
                row = _odometry_decoded(bag.deserialize(raw, conn))
        except Exception:
            bad += 1
            continue
        ot.append(row[0])
        orecv.append(t)
        vals.extend(row[1:])
    v = np.frombuffer(vals, dtype=np.float64).reshape(-1, 6).copy()
    yaw = yaw_from_quaternion(v[:, 2], v[:, 3], v[:, 4], v[:, 5])
    return (np.frombuffer(ot, np.int64).copy(), np.frombuffer(orecv, np.int64).copy(), v[:, 0].copy(), v[:, 1].copy(),
            yaw, bad)


def plan_bag(bag: Bag, cfg: dict, bc: BagConfig) -> Plan:
    """Index pass: odometry read in full, image frames chosen from the message index, stamps of the kept only."""
    topic, msgtype, iconns = bag.choose(bc.image_topics, "image", IMAGE_TYPES)
    otopic, _, oconns = bag.choose(bc.odom_topics, "odometry", (ODOMETRY,))
    otime, orecv, oxa, oya, oyaw, bad_odom = read_odometry(bag, oconns)
    index = bag.index(iconns)
    recv = index.recv
    notes: dict = {"image_topic": topic, "odometry_topic": otopic, "image_messages": int(len(recv)),
                   "odometry_messages": int(len(otime))}
    if bad_odom:
        notes["odometry_undecodable"] = bad_odom
    if not len(recv):
        raise SourceError(bag.key, f"{topic} has no readable messages")
    if len(otime) < 2:
        raise SourceError(bag.key, f"{otopic} has {len(otime)} readable odometry messages; at least 2 are needed")
    # frames kept: the image nearest to each tick of the pipeline's rate, on the index's receive clock
    rate = float(cfg.get("rate_hz") or 0.0)
    keep = resample((recv - recv[0]).astype(np.float64) * 1e-9, rate)
    stamps = bag.stamps(index, iconns, keep)
    use_receive = bc.time_source == "receive"
    if not use_receive and (not stamps.any() or not otime.any()):
        use_receive = True
        notes["time_source"] = "receive (header stamps are zero)"
        log.warning("%s: header stamps are zero; pairing by receive time", bag.key)
    if use_receive:
        stamps = recv[keep].copy()
        otime = orecv
    notes.setdefault("time_source", "receive" if use_receive else "header")
    # interpolate on times relative to the bag's first stamp: epoch seconds in float64 only resolve ~0.2 us
    origin = int(min(stamps.min(), otime.min()))
    ti = (stamps - origin).astype(np.float64) * 1e-9
    to = (otime - origin).astype(np.float64) * 1e-9
    oyawa = oyaw + bc.yaw_offset
    runs = _odometry_runs(to, oxa, oya, bc)
    notes["odometry_runs"] = len(runs)
    if not runs:
        raise SourceError(bag.key, f"{otopic}: no run of valid odometry (non-finite values, jumps or stamps "
                                   f"that do not increase)")
    # an image stamp that does not increase (a camera clock reset) starts a new piece
    piece = np.concatenate([[0], np.cumsum(np.diff(ti) <= 0)]) if len(ti) else np.zeros(0, dtype=int)
    notes["image_stamp_resets"] = int(piece[-1]) if len(piece) else 0
    # pair each kept image with the one odometry run that covers its stamp
    run_of = np.full(len(keep), -1)
    covered = np.zeros(len(keep), dtype=int)
    for r, (a, b) in enumerate(runs):
        inside = (ti >= to[a]) & (ti <= to[b - 1])
        run_of[inside] = r
        covered += inside
    ok = covered == 1
    notes["frames_without_odometry"] = int((covered == 0).sum())
    notes["frames_ambiguous_odometry"] = int((covered > 1).sum())
    keep, piece, run_of, ti, stamps = keep[ok], piece[ok], run_of[ok], ti[ok], stamps[ok]
    pos = np.empty((len(keep), 2))
    yaw = np.empty(len(keep))
    for r, (a, b) in enumerate(runs):
        m = run_of == r
        if not m.any():
            continue
        tr = to[a:b]
        pos[m, 0] = np.interp(ti[m], tr, oxa[a:b])
        pos[m, 1] = np.interp(ti[m], tr, oya[a:b])
        yaw[m] = wrap_angle(np.interp(ti[m], tr, np.unwrap(oyawa[a:b])))
    breaks = (np.diff(run_of) != 0) | (np.diff(piece) != 0) if len(keep) > 1 else np.zeros(0, dtype=bool)
    t_abs = (stamps // 1_000_000_000).astype(np.float64) + (stamps % 1_000_000_000).astype(np.float64) * 1e-9
    size = _image_size(bag, index, iconns, keep[:1]) if len(keep) else None
    return Plan(topic, msgtype, keep, recv, stamps, t_abs, pos, yaw, breaks, use_receive, size, notes)


def _image_size(bag: Bag, index: MessageIndex, conns: list, ks) -> tuple[int, int] | None:
    for _, conn, _, raw in bag.read(index, conns, ks):
        try:
            m = bag.deserialize(raw, conn)
        except Exception:
            return None
        if conn.msgtype == RAW:
            return int(m.width), int(m.height)
        return jpeg_size(m.data.tobytes())
    return None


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
            out = policy.from_jpeg(data)
            if out is None:
                raise SourceError(key, f"{where}: JPEG does not decode")
            return out
        from .jpeg import decode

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
