"""Where each file of a dataset lives, and small atomic-file helpers."""

from __future__ import annotations

import hashlib
import json
import os
import re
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


def fsync_file(path: Path) -> None:
    """Flush a written file's bytes to the disk."""
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def atomic_write_bytes(path: Path, data: bytes, sync_dir: bool = True) -> None:
    """Write to a temporary name in the same folder, fsync, rename: old content or new, never half. ``sync_dir``
    False leaves the folder's fsync (which makes the rename durable) to the caller, for a batch of files."""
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
    if sync_dir:
        fsync_dir(path.parent)


def atomic_write_json(path: Path, obj, sync_dir: bool = True) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode(), sync_dir)


def tmp_path_for(path: Path) -> Path:
    """A temporary sibling name (same folder, so rename is atomic); unique per process."""
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


class FolderLock:
    """An exclusive lock on a folder: a ``flock`` on the lock file, which also names its owner (host and pid).

    The kernel releases a ``flock`` only when every process holding the open file is gone, and forked workers
    inherit it: a main process killed with -9 leaves the lock held for as long as one of its workers still runs,
    so a rerun never writes beside them. A lock file without a live ``flock`` is stale and taken over, except
    when it names a live process on this host (a writer of an older version, which used the pid alone).
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self.held = False
        self._fd: int | None = None

    def _refuse(self) -> DatasetError:
        try:
            owner = self.path.read_text(errors="replace").strip() or "?"
        except OSError:
            owner = "?"
        return DatasetError(
            f"{self.path.parent}: another writer holds the lock {self.path.name} ({owner}); "
            f"wait for it to finish, or delete {self.path} if that process and its workers are gone"
        )

    def acquire(self) -> "FolderLock":
        import fcntl

        if self.path.parent.exists() and not self.path.parent.is_dir():
            raise DatasetError(f"{self.path.parent} is a file, not a folder; choose another --out")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        me = f"{socket.gethostname()} {os.getpid()}"
        for _ in range(20):
            fd = os.open(str(self.path), os.O_CREAT | os.O_RDWR, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                os.close(fd)
                raise self._refuse()
            try:
                same = os.fstat(fd).st_ino == os.stat(self.path).st_ino
            except FileNotFoundError:
                same = False
            if not same:  # the holder released (and unlinked) it between our open and our flock: try again
                os.close(fd)
                continue
            if self._owner_alive(fd):
                os.close(fd)
                raise self._refuse()
            os.ftruncate(fd, 0)
            os.pwrite(fd, me.encode(), 0)
            self._fd = fd
            self.held = True
            return self
        raise DatasetError(f"{self.path}: could not take the lock")

    def _owner_alive(self, fd: int) -> bool:
        """The file names a live process on this host (not us): a writer that locks by pid only."""
        try:
            host, pid = os.pread(fd, 256, 0).decode(errors="replace").split()
            pid = int(pid)
        except (OSError, ValueError):
            return False
        if host != socket.gethostname() or pid == os.getpid():
            return False
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:
            return True
        return True

    def release(self) -> None:
        if self.held:
            try:
                os.unlink(self.path)  # while still holding the flock (see the inode check in acquire)
            except FileNotFoundError:
                pass
            if self._fd is not None:
                os.close(self._fd)
                self._fd = None
            self.held = False

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


# a name that becomes one folder of a dataset path (ingest --name, export gnm); ingest validation checks it too
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")


def check_name(name: str, what: str = "dataset name") -> str:
    """A name that becomes one path component (``export gnm DEST/<name>/``): letters, digits, ``_ . -``."""
    n = str(name)
    if not _NAME.match(n) or n in (".", "..") or ".." in n:
        raise ValueError(f"{what} {n!r} is not allowed: use 1-128 letters, digits, '_', '.' or '-', starting with a "
                         f"letter or digit (no '/', no '..', not absolute), since it becomes a folder name")
    return n


def file_sha256(path: Path) -> str:
    """The sha256 (hex) of a file's bytes, read in 4 MiB chunks."""
    from ..core.untrusted import open_regular

    h = hashlib.sha256()
    with open_regular(path) as f:  # never a FIFO or device: a hash of one would never end
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


MAX_MANIFEST_BYTES = 256 << 20


def manifest_problems(manifest, where) -> list[str]:
    """What makes a parsed manifest unusable (empty when nothing): its shape, and shard entries that name a file
    other than one in ``shards/`` (a crafted manifest must not make a reader open a file outside the dataset)."""
    from pathlib import PurePosixPath

    if not isinstance(manifest, dict):
        return [f"{where}: holds a JSON {type(manifest).__name__}, expected an object"]
    problems = []
    shards = manifest.get("shards", [])
    if not isinstance(shards, list):
        problems.append(f"{where}: 'shards' is not a list")
    else:
        for i, sh in enumerate(shards):
            if not isinstance(sh, dict) or not isinstance(sh.get("file"), str):
                problems.append(f"{where}: shard entry {i} has no 'file' name")
            elif (PurePosixPath(sh["file"]).name != sh["file"] or Path(sh["file"]).name != sh["file"]
                  or sh["file"] in (".", "..") or "\\" in sh["file"] or "\0" in sh["file"]):
                problems.append(f"{where}: shard entry {i} names {sh['file'][:80]!r}, not a file in shards/")
            else:
                for k, t in (("sha256", str), ("bytes", int), ("trajectories", int)):
                    if not isinstance(sh.get(k), t) or isinstance(sh.get(k), bool):
                        problems.append(f"{where}: shard {sh['file']} has no valid {k!r}")
    for k in ("index", "totals", "labels", "label_stats"):
        if k in manifest and not isinstance(manifest[k], dict):
            problems.append(f"{where}: {k!r} is not an object")
    if "sources" in manifest and not (isinstance(manifest["sources"], list)
                                      and all(isinstance(x, dict) for x in manifest["sources"])):
        problems.append(f"{where}: 'sources' is not a list of objects")
    return problems


def read_manifest_checked(layout: "DatasetLayout") -> dict:
    """A dataset's manifest.json read as untrusted input (a regular file in the dataset, bounded, strict JSON) and
    checked (:func:`manifest_problems`); ``DatasetError`` naming the file and the first problem (all of them in
    its ``problems``). Read through ``store.dataset.open_dataset``."""
    from ..core.untrusted import UntrustedInputError, json_file

    if not layout.manifest.exists() and not layout.manifest.is_symlink():
        raise DatasetError(f"{layout.manifest}: missing; the dataset is incomplete (rerun the command that writes it)")
    try:
        m = json_file(layout.manifest, layout.root, cap=MAX_MANIFEST_BYTES, what="dataset manifest", mapping=False)
    except UntrustedInputError as e:
        err = DatasetError(f"{e}; run `metricnet-data verify {layout.root}`")
        err.problems = [str(e)]
        raise err from None
    bad = manifest_problems(m, layout.manifest)
    if bad:
        err = DatasetError(f"{bad[0]} (hand-edited or damaged; run `metricnet-data verify {layout.root}`)")
        err.problems = bad  # every problem, for `verify`
        raise err
    return m


_HASHED: dict = {}  # (real path, size, mtime_ns) -> sha256 of files hashed in this process


def check_file_hash(path: Path, sha256: str, size: int | None, what: str, fix: str) -> None:
    """``path`` must hold the bytes its record promises (size, then sha256): checked where data is consumed
    (``export``, ``train``), once per file and process (a file unchanged since, by size and mtime, is not hashed
    again). ``DatasetError`` naming the file, what differs and ``fix``."""
    import os

    try:
        st = os.stat(path)
    except OSError as e:
        raise DatasetError(f"{path}: {what} unreadable ({e.strerror or e}); {fix}") from None
    if size is not None and st.st_size != size:
        raise DatasetError(f"{path}: {st.st_size} bytes, its record says {size} ({what} truncated or modified); {fix}")
    key = (os.path.realpath(path), st.st_size, st.st_mtime_ns)
    digest = _HASHED.get(key)
    if digest is None:
        digest = file_sha256(Path(path))
        if len(_HASHED) > 65536:
            _HASHED.clear()
        _HASHED[key] = digest
    if digest != sha256:
        raise DatasetError(f"{path}: sha256 differs from its record ({what} corrupted or modified); {fix}")


def check_shard(layout: "DatasetLayout", sh: dict) -> Path:
    """The path of the manifest's shard ``sh``, after :func:`check_file_hash` found the bytes the manifest lists."""
    p = layout.shards_dir / sh["file"]
    check_file_hash(p, sh.get("sha256"), sh.get("bytes"), "shard",
                    f"run `metricnet-data verify {layout.root}`, then convert the dataset again")
    return p
