"""A dataset's raw inputs: the ``Source`` record, safe file access under the input root, and the hashes that
let a rerun tell an unchanged source (or configuration) from a changed one."""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from ..core.trajectory import Trajectory


@dataclass(frozen=True)
class Source:
    """One raw input: a file (hashed by content) or a virtual source such as a procedural scene (hashed by params)."""

    key: str  # stable id, the path relative to the input root for files
    path: str | None = None  # absolute path of a file, if any
    params: dict = field(default_factory=dict, hash=False, compare=False)


ReadFn = Callable[[Source, dict], Iterable[Trajectory]]


def tree_files(path: str | Path) -> list[Path]:
    """Regular files under a folder source (a ROS2 bag folder, a GNM trajectory folder), sorted; links not followed."""
    root = Path(path)
    out = []
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        dirnames.sort()
        for name in sorted(filenames):
            f = Path(dirpath) / name
            if is_regular(f):  # no links, FIFOs, sockets or devices (reading a FIFO blocks forever)
                out.append(f)
    return sorted(out, key=lambda f: f.relative_to(root).as_posix())


def is_regular(path: str | Path) -> bool:
    """A regular file itself (not followed through a link; not a FIFO, socket or device)."""
    import stat

    try:
        return stat.S_ISREG(os.lstat(path).st_mode)
    except OSError:
        return False


def open_regular(path: str | Path):
    """Open a file for reading only if it is a regular file (a FIFO would block the reader forever)."""
    import stat

    fd = os.open(str(path), os.O_RDONLY | os.O_NONBLOCK)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OSError(f"{path}: not a regular file (a FIFO, socket or device); refusing to read it")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def _hasher(algo: str):
    if algo == "blake3":
        from blake3 import blake3

        return blake3(max_threads=1)  # the same digest for any thread count; workers already use the cores
    return hashlib.new(algo)


def file_digest(path: str | Path, chunk: int = 1 << 22, algo: str = "sha256") -> tuple[int, str]:
    """(size, hex digest) of a file, or of a folder: the hash of (relative name, size, digest) of every file.

    Shards use sha256 (what the manifest promises and ``verify`` re-checks); sources use BLAKE3
    (:data:`SOURCE_HASH`), about 4x faster on one core, because a source is hashed in full even where the
    reader only needs part of it (a bag whose kept images are a fifth of its messages)."""
    if os.path.isdir(path):
        h = _hasher(algo)
        size = 0
        for f in tree_files(path):
            n, d = file_digest(f, chunk, algo)
            size += n
            h.update(f"{f.relative_to(path).as_posix()}\0{n}\0{d}\n".encode())
        return size, h.hexdigest()
    h = _hasher(algo)
    size = 0
    with open_regular(path) as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            size += len(b)
            h.update(b)
    return size, h.hexdigest()


SOURCE_HASH = "blake3"  # the content hash recorded for every source file (key "blake3" in its record)


def config_hash(cfg: dict) -> str:
    reading = {k: v for k, v in cfg.items() if k not in ("labels", "execution")}
    return hashlib.sha256(json.dumps(reading, sort_keys=True, default=str).encode()).hexdigest()[:16]


def source_stamp(src: Source) -> dict:
    if src.path and os.path.isdir(src.path):
        files = tree_files(src.path)
        stats = [f.stat() for f in files]
        return {"size": sum(st.st_size for st in stats), "mtime_ns": max((st.st_mtime_ns for st in stats), default=0),
                "files": len(files)}
    if src.path:
        st = os.stat(src.path)
        return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}
    return {"params_sha256": hashlib.sha256(json.dumps(src.params, sort_keys=True).encode()).hexdigest()}
