"""Reading ROS bags: ROS1 ``.bag`` files (the chunk and connection index parsed directly, ``Ros1Direct``),
ROS2 bag folders and bare ``.mcap`` / ``.db3`` files (through ``rosbags``), one ``Bag`` interface over both, and
``header.stamp`` read from the first bytes of a raw record. ``rosbag.py`` is the reader built on it."""

from __future__ import annotations

import bisect
from collections import OrderedDict
import os
import stat as _st
import struct
from array import array
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ..core.trajectory import SourceError

_STORES: dict = {}

COMPRESSED = "sensor_msgs/msg/CompressedImage"


RAW = "sensor_msgs/msg/Image"


ODOMETRY = "nav_msgs/msg/Odometry"


IMAGE_TYPES = (COMPRESSED, RAW)


RAW_ENCODINGS = {"bgr8": 3, "rgb8": 3, "mono8": 1, "bgra8": 4, "rgba8": 4}


def _typestore(ros2: bool):
    from rosbags.typesys import Stores, get_typestore

    key = "ros2" if ros2 else "ros1"
    if key not in _STORES:
        _STORES[key] = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    return _STORES[key]


class _BoundedZstd:
    """rosbags' zstd module with ``decompress`` bounded: a ROS2 bag in message mode holds one zstd frame per
    message, which rosbags inflates whole inside its reader; here each frame inflates to at most a small multiple
    of its stored bytes (``core.untrusted.decompress``), so a crafted frame is refused instead of filling memory."""

    def __init__(self, module):
        self._module = module

    def decompress(self, data):
        from ..core.untrusted import decompress

        return decompress(bytes(data), "zstd", "a zstd-compressed message")

    def __getattr__(self, name):  # zstd.open and the rest: rosbags' own (file mode is checked before it reads)
        return getattr(self._module, name)


def _bounded_chunk(codec: str):
    def inflate(data):
        from ..core.untrusted import decompress

        return decompress(bytes(data), codec, f"a {codec}-compressed chunk")

    inflate.bounded_codec = codec
    return inflate


def bound_rosbags_decompression() -> None:
    """Every decompression inside rosbags' readers bounded, once per process: ROS1 chunks (bz2, lz4) and ROS2
    messages (zstd). rosbags looks these up in module-level tables at run time, so this is the one place where a
    bag's compressed data can be capped without reimplementing its readers."""
    import rosbags.rosbag1.reader as r1
    import rosbags.rosbag2.reader as r2

    for codec, fn in list(r1.decompressors.items()):
        if codec != "none" and not hasattr(fn, "bounded_codec"):
            r1.decompressors[codec] = _bounded_chunk(codec)
    if not isinstance(r2.zstd, _BoundedZstd):
        r2.zstd = _BoundedZstd(r2.zstd)


def check_ros2_folder(folder: Path, key: str) -> None:
    """A ROS2 bag folder checked before rosbags reads it: ``metadata.yaml`` parsed by the untrusted loader (no
    aliases, bounded), no FIFO, socket, device or link among its files, every storage file it names a regular file
    inside the folder, and file-compressed storage inflating to at most a small multiple of its bytes (rosbags
    would write the inflated copy to a temporary folder). ``SourceError`` naming the bag and the reason."""
    from ..core.untrusted import UntrustedInputError, check_zstd_file, safe_child, yaml_file

    try:
        for dirpath, dirnames, filenames in os.walk(folder, followlinks=False):
            for name in dirnames + filenames:
                f = Path(dirpath) / name
                st = os.lstat(f)
                if _st.S_ISLNK(st.st_mode):
                    raise UntrustedInputError(f, "a symbolic link inside a bag folder; links are not followed")
                if not (_st.S_ISREG(st.st_mode) or _st.S_ISDIR(st.st_mode)):
                    raise UntrustedInputError(f, "not a regular file (a FIFO, socket or device) inside a bag folder")
        meta = folder / "metadata.yaml"
        if not meta.exists():
            return  # rosbags names what is missing
        info = yaml_file(meta, folder, what="ROS2 bag metadata").get("rosbag2_bagfile_information")
        if not isinstance(info, dict):
            raise UntrustedInputError(meta, "no rosbag2_bagfile_information mapping")
        files = info.get("relative_file_paths") or []
        if not isinstance(files, list) or not all(isinstance(x, str) for x in files):
            raise UntrustedInputError(meta, "relative_file_paths must be a list of file names")
        mode = str(info.get("compression_mode") or "").lower()
        for name in files:
            f = safe_child(Path(name).name, folder)
            if f.exists() and mode == "file":
                check_zstd_file(f)
    except UntrustedInputError as e:
        raise SourceError(key, str(e)) from None
    except OSError as e:
        raise SourceError(key, f"cannot read the bag folder ({e.strerror or e})") from None


class Bag:
    """One bag opened with rosbags' own reader; deserialisers chosen per connection."""

    def __init__(self, path: str, key: str):
        self.path = Path(path)
        self.key = key
        self.ros2 = self.path.is_dir() or self.path.suffix.lower() in (".mcap", ".db3")
        self.reader = None
        self._stores: dict[int, object] = {}

    def __enter__(self) -> "Bag":
        if self.ros2 and self.path.is_dir():
            check_ros2_folder(self.path, self.key)
        bound_rosbags_decompression()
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

    def stamps_with(self, index: "MessageIndex", conns: list, ks, others: list,
                    out: np.ndarray) -> Iterator[tuple[object, int, bytes]]:
        """Every message on ``others`` (as ``all_raw``), filling ``out`` with the header stamps of the messages at
        positions ``ks`` of ``index`` (as ``stamps``) by the time the last is yielded: ROS1 reads both in one pass in
        time order, so each compressed chunk is decompressed once for the two."""
        import heapq

        d = self._direct()
        if d is None:
            out[:] = self.stamps(index, conns, ks)
            yield from self.messages(others)
            return
        kept = ((index.entries[int(k)], j) for j, k in enumerate(ks))
        mine = ((e, -1 - i) for i, e in enumerate(d.entries(others)))
        for entry, j in heapq.merge(kept, mine, key=lambda x: x[0].time):
            try:
                if j < 0:
                    conn, raw = d.read(entry)
                    yield conn, entry.time, raw
                    continue
                raw = d.read(entry, limit=12)[1]
                out[j] = header_stamp_ns(raw, False)
            except SourceError:
                raise
            except ValueError as e:
                if j >= 0:
                    raise SourceError(self.key, f"message {int(ks[j])} on {conns[0].topic} is truncated")
                raise SourceError(self.key, f"bag data is corrupt at message {-1 - j} of {others[0].topic} "
                                            f"({type(e).__name__}: {e}); the file may be truncated")
            except Exception as e:
                where = f"message {int(ks[j])} of {conns[0].topic}" if j >= 0 else f"message {-1 - j} of {others[0].topic}"
                raise SourceError(self.key, f"bag data is corrupt at {where} ({type(e).__name__}: {e}); "
                                            f"the file may be truncated")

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
    with one ``pread`` per record, only the bytes asked for; compressed chunks are decompressed once each while
    they are among the last few used (at most ``CACHE_CHUNKS`` chunks and ``CACHE_BYTES`` bytes besides the one in
    use), so reads in time order that step back across a chunk boundary do not inflate a chunk again."""

    _MSGDATA, _CONNECTION = 0x02, 0x07
    CACHE_CHUNKS = 4
    CACHE_BYTES = 64 << 20

    def __init__(self, reader):
        from rosbags.rosbag1 import reader as r1

        self.reader = reader
        self.r1 = r1
        self.identity = r1.decompressors["none"]
        self.conns = {c.id: c for c in reader.connections}
        self._chunks: "OrderedDict[int, bytes]" = OrderedDict()
        self.inflated = 0  # chunks decompressed so far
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

    def _inflated(self, pos: int, chunk) -> bytes:
        data = self._chunks.get(pos)
        if data is not None:
            self._chunks.move_to_end(pos)
            return data
        from ..core.untrusted import decompress

        self.reader.bio.seek(chunk.datapos)
        codec = next((k for k, fn in self.r1.decompressors.items() if fn is chunk.decompressor), "?")
        stored = self.r1.read_bytes(self.reader.bio, chunk.datasize)
        # bounded: a chunk inflates to at most a small multiple of its stored bytes (no bz2 bombs)
        data = decompress(stored, codec, f"chunk at byte {pos}")
        self.inflated += 1
        self._chunks[pos] = data
        while len(self._chunks) > 1 and (len(self._chunks) > self.CACHE_CHUNKS
                                         or sum(map(len, self._chunks.values())) - len(data) > self.CACHE_BYTES):
            self._chunks.popitem(last=False)
        return data

    def read(self, entry, limit: int | None = None) -> tuple[object, bytes]:
        chunk = self.reader.chunks[entry.chunk_pos]
        if chunk.decompressor is self.identity:
            fd, base = self.fd, chunk.datapos

            def get(pos: int, n: int) -> bytes:
                return os.pread(fd, n, base + pos)
        else:
            data = self._inflated(entry.chunk_pos, chunk)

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
