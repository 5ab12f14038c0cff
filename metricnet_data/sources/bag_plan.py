"""Planning a bag's trajectories from its index alone: the ``bag`` settings (``BagConfig``), odometry read in
full and cut into runs, image frames chosen nearest to each tick of the rate on the receive clock
(``resample``), and odometry interpolated at each kept frame's ``header.stamp`` (``plan_bag`` -> ``Plan``)."""

from __future__ import annotations

import logging
import re
import struct
from array import array
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from ..core.geometry import wrap_angle, yaw_from_quaternion
from ..core.trajectory import SourceError
from ..core.jpeg import jpeg_size
from .motion import split_ranges
from .bag_io import IMAGE_TYPES, ODOMETRY, RAW, Bag, MessageIndex

log = logging.getLogger("metricnet_data.sources")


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


def odometry_decoded(m) -> tuple[int, float, float, float, float, float, float]:
    q, p, st = m.pose.pose.orientation, m.pose.pose.position, m.header.stamp
    return (int(st.sec) * 1_000_000_000 + int(st.nanosec), float(p.x), float(p.y), float(q.x), float(q.y),
            float(q.z), float(q.w))


def read_odometry(bag: Bag, oconns: list, rows: Iterator | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Every odometry sample: (header stamp ns, receive ns, x, y, yaw); undecodable samples are counted.
    ``rows`` gives the (connection, receive time, raw) messages when another read yields them (default: all of
    ``oconns``).

    The fields are read straight from the serialised message; the first message of each connection is also
    deserialised with rosbags and must agree, otherwise that connection is deserialised message by message."""
    ot, orecv = array("q"), array("q")
    vals = array("d")  # x, y, qx, qy, qz, qw per sample
    fast: dict[int, bool] = {}
    bad = 0
    for conn, t, raw in (bag.all_raw(oconns) if rows is None else rows):
        try:
            if conn.id not in fast:
                ref = odometry_decoded(bag.deserialize(raw, conn))
                try:
                    got = odometry_fields(raw, bag.ros2)
                    fast[conn.id] = all(a == b or (a != a and b != b) for a, b in zip(got, ref))  # NaN-aware
                except struct.error:
                    fast[conn.id] = False
                row = ref
            elif fast[conn.id]:
                row = odometry_fields(raw, bag.ros2)
            else:
                row = odometry_decoded(bag.deserialize(raw, conn))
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
    index = bag.index(iconns)
    recv = index.recv
    if not len(recv):
        raise SourceError(bag.key, f"{topic} has no readable messages")
    # frames kept: the image nearest to each tick of the pipeline's rate, on the index's receive clock
    rate = float(cfg.get("rate_hz") or 0.0)
    keep = resample((recv - recv[0]).astype(np.float64) * 1e-9, rate)
    # one pass reads the odometry and the kept images' stamps (ROS1: each compressed chunk decompressed once)
    stamps = np.empty(len(keep), dtype=np.int64)
    otime, orecv, oxa, oya, oyaw, bad_odom = read_odometry(bag, oconns, bag.stamps_with(index, iconns, keep, oconns,
                                                                                        stamps))
    notes: dict = {"image_topic": topic, "odometry_topic": otopic, "image_messages": int(len(recv)),
                   "odometry_messages": int(len(otime))}
    if bad_odom:
        notes["odometry_undecodable"] = bad_odom
    if len(otime) < 2:
        raise SourceError(bag.key, f"{otopic} has {len(otime)} readable odometry messages; at least 2 are needed")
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
