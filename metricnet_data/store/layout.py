"""Where each file of a dataset lives, and small atomic-file helpers."""

from __future__ import annotations

import json
import os
import socket
import tempfile
from dataclasses import dataclass
from pathlib import Path


class DatasetError(Exception):
    """A dataset folder that cannot be used as asked (names the path and the fix)."""


@dataclass(frozen=True)
class DatasetLayout:
    root: Path

    def __post_init__(self):
        object.__setattr__(self, "root", Path(self.root))

    @property
    def manifest(self) -> Path:
        return self.root / "manifest.json"

    @property
    def segments(self) -> Path:
        return self.root / "segments.parquet"

    @property
    def trajectories(self) -> Path:
        return self.root / "trajectories.parquet"

    @property
    def shards_dir(self) -> Path:
        return self.root / "shards"

    @property
    def plan(self) -> Path:
        return self.root / "plan.json"

    def shard(self, index: int) -> Path:
        return self.shards_dir / f"part-{index:05d}.h5"

    def shard_record(self, index: int) -> Path:
        return self.shards_dir / f"part-{index:05d}.json"

    def lock(self, name: str = "") -> Path:
        return self.root / (f".lock-{name}" if name else ".lock")


def fsync_dir(path: Path) -> None:
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary name in the same folder, fsync, rename: old content or new, never half."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    fsync_dir(path.parent)


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def tmp_path_for(path: Path) -> Path:
    """A temporary sibling name (same folder, so rename is atomic); unique per process."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def commit_file(tmp: Path, final: Path) -> None:
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, final)
    fsync_dir(final.parent)


class FolderLock:
    """An exclusive lock file; a stale lock of a dead process on this host is taken over."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.held = False

    def acquire(self) -> "FolderLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        me = f"{socket.gethostname()} {os.getpid()}"
        for _ in range(2):
            try:
                fd = os.open(str(self.path), os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                if self._stale():
                    os.unlink(self.path)
                    continue
                owner = self.path.read_text(errors="replace").strip() if self.path.exists() else "?"
                raise DatasetError(
                    f"{self.path.parent}: another writer holds the lock {self.path.name} ({owner}); "
                    f"wait for it to finish, or delete {self.path} if that process is gone"
                )
            with os.fdopen(fd, "w") as f:
                f.write(me)
            self.held = True
            return self
        raise DatasetError(f"{self.path}: could not take the lock")

    def _stale(self) -> bool:
        try:
            host, pid = self.path.read_text().split()
        except (OSError, ValueError):
            return False
        if host != socket.gethostname():
            return False
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            return True
        except PermissionError:
            return False
        return False

    def release(self) -> None:
        if self.held:
            try:
                os.unlink(self.path)
            except FileNotFoundError:
                pass
            self.held = False

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
