"""Read shards: poses without images (cheap), single frames by index (random access)."""

from __future__ import annotations

import json
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np


@dataclass
class TrajectoryPoses:
    traj_id: str
    shard: str
    position: np.ndarray
    yaw: np.ndarray
    time: np.ndarray
    target_ok: np.ndarray | None
    attrs: dict

    @property
    def num_frames(self) -> int:
        return len(self.position)

    @property
    def camera(self) -> dict:
        return json.loads(self.attrs.get("camera", "{}") or "{}")


def _attrs(g: h5py.Group) -> dict:
    out = {}
    for k, v in g.attrs.items():
        if isinstance(v, bytes):
            v = v.decode()
        elif isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    return out


MAX_FRAMES = 10_000_000  # per trajectory: far beyond any recording, far below a declared-shape memory bomb
_CHECKED: dict = {}  # shard files found self-contained in this process: (path, size, mtime) -> True


def open_shard(path: Path | str) -> h5py.File:
    """A dataset shard, opened for reading once it is known to hold all its data inside itself.

    Refused (``DatasetError`` naming the file): a link whose target lies outside the dataset folder, a non-regular
    file, an unreadable HDF5 file, and one with external or soft links, external raw storage or virtual datasets
    (``core.untrusted.foreign_objects``), which would make a reader copy bytes from other local files."""
    import stat

    from ..core.untrusted import describe_foreign, foreign_objects
    from .layout import DatasetError

    p = Path(path)
    if p.parent.is_symlink():  # <dataset>/shards itself a link: every shard would be read from elsewhere
        raise DatasetError(f"{p.parent}: a symbolic link to {p.parent.resolve()}; a dataset's shards/ folder is "
                           f"never followed through a link; refused")
    if p.is_symlink():
        base = p.parent.parent.resolve()  # <dataset>/shards/part-*.h5
        target = p.resolve()
        if not target.is_relative_to(base):
            raise DatasetError(f"{p}: a link to {target}, outside the dataset folder {base}; refused")
    try:
        st = os.stat(p)
    except OSError as e:
        raise DatasetError(f"{p}: cannot read the shard ({e.strerror or e}); run `metricnet-data verify`") from None
    if not stat.S_ISREG(st.st_mode):
        raise DatasetError(f"{p}: not a regular file; refused")
    from ..core.untrusted import UntrustedInputError, h5_open

    try:
        f = h5_open(p, self_contained=False)
    except UntrustedInputError as e:
        raise DatasetError(f"{p}: not a readable HDF5 shard ({e.reason}); run `metricnet-data verify`") from None
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _CHECKED:
        try:
            bad = foreign_objects(f)
        except Exception as e:  # noqa: BLE001 - a damaged object table
            f.close()
            raise DatasetError(f"{p}: damaged HDF5 structure ({type(e).__name__}: {e}); run `metricnet-data verify`") from None
        if bad:
            f.close()
            raise DatasetError(f"{p}: {describe_foreign(bad)}; a shard holds all its data inside itself, so this one is "
                               "crafted or damaged and nothing was read from it")
        if len(_CHECKED) > 4096:
            _CHECKED.clear()
        _CHECKED[key] = True
    return f


def _rows(g: h5py.Group, name: str, where: str, dims: tuple[int, ...] | None = None) -> np.ndarray:
    from .layout import DatasetError

    if name not in g or not isinstance(g[name], h5py.Dataset):
        raise DatasetError(f"{where}: no '{name}' array")
    ds = g[name]
    if ds.ndim < 1 or ds.shape[0] > MAX_FRAMES or (dims is not None and tuple(ds.shape[1:]) not in dims):
        raise DatasetError(f"{where}: '{name}' has shape {ds.shape}, not ({'N' if dims is None else 'N, ...'}) with N "
                           f"at most {MAX_FRAMES:,}")
    if ds.dtype.kind not in "fiub":
        raise DatasetError(f"{where}: '{name}' holds {ds.dtype}, not numbers")
    from ..core.untrusted import UntrustedInputError, h5_read

    try:
        return h5_read(ds, where)  # the inflation cap of every HDF5 reader: a shard is untrusted input too
    except UntrustedInputError as e:
        raise DatasetError(f"{e}; run `metricnet-data verify`") from None


def read_poses(shard_path: Path, shard_name: str | None = None) -> list[TrajectoryPoses]:
    """Every trajectory's poses and attributes in a shard, in stored (sorted) order."""
    from .layout import DatasetError

    shard_name = shard_name or Path(shard_path).name
    out = []
    from ..core.untrusted import h5_errors

    with open_shard(shard_path) as f, h5_errors(shard_path, "run `metricnet-data verify`",
                                                lambda w, r: DatasetError(f"{w}: {r}")):
        root = f.get("trajectories")
        if not isinstance(root, h5py.Group):
            raise DatasetError(f"{shard_path}: no 'trajectories' group; not a dataset shard (run `metricnet-data verify`)")
        for tid in sorted(root.keys()):
            g = root[tid]
            where = f"{shard_path}: trajectory {tid!r}"
            if not isinstance(g, h5py.Group):
                raise DatasetError(f"{where}: not a group")
            pos = _rows(g, "position", where, dims=((2,), (3,)))
            yaw, t = _rows(g, "yaw", where, dims=((),)), _rows(g, "time", where, dims=((),))
            if not (len(pos) == len(yaw) == len(t)):
                raise DatasetError(f"{where}: {len(pos)} positions, {len(yaw)} yaws and {len(t)} times")
            im = g.get("images")
            if not isinstance(im, h5py.Dataset) or im.ndim != 1 or len(im) != len(pos):
                what = "no 'images' array" if not isinstance(im, h5py.Dataset) else f"'images' of shape {im.shape}"
                raise DatasetError(f"{where}: {what} for its {len(pos)} poses")
            out.append(
                TrajectoryPoses(
                    traj_id=tid,
                    shard=shard_name,
                    position=pos,
                    yaw=yaw,
                    time=t,
                    target_ok=_rows(g, "target_ok", where, dims=((),)).astype(bool) if "target_ok" in g else None,
                    attrs=_attrs(g),
                )
            )
    return out


class ShardReader:
    """Random access to frames. Opens HDF5 files lazily and per process (safe with DataLoader workers).

    At most ``max_open`` shard files stay open (least recently used closed first), so a worker sampling a
    dataset of thousands of shards stays within the file-descriptor limit and flat in memory; the image
    dataset handles of recently used trajectories are kept too (a group lookup costs more than a frame read).
    Each open file's HDF5 metadata cache (which also holds the heap collections of recently read JPEGs) is
    capped at ``cache_bytes``: left at HDF5's default it costs ~8 MB per file in practice, for no speed gain.
    """

    def __init__(self, root: Path, max_open: int = 64, max_trajectories: int = 256, cache_bytes: int = 1 << 20):
        self.root = Path(root)
        self.max_open = max(1, int(max_open))
        self.max_trajectories = max(1, int(max_trajectories))
        self.cache_bytes = int(cache_bytes)
        self._files: OrderedDict[str, h5py.File] = OrderedDict()
        self._images: OrderedDict[tuple[str, str], h5py.Dataset] = OrderedDict()
        self._pid = None

    def _file(self, shard: str) -> h5py.File:
        if self._pid != os.getpid():  # forked into a worker: never reuse the parent's handles
            self._files = OrderedDict()
            self._images = OrderedDict()
            self._pid = os.getpid()
        f = self._files.get(shard)
        if f is None:
            while len(self._files) >= self.max_open:
                old, fh = self._files.popitem(last=False)
                for key in [k for k in self._images if k[0] == old]:
                    del self._images[key]
                try:
                    fh.close()
                except Exception:
                    pass
            f = open_shard(self.root / "shards" / shard)
            if self.cache_bytes > 0:
                self._cap_metadata_cache(f)
            self._files[shard] = f
        else:
            self._files.move_to_end(shard)
        return f

    def _cap_metadata_cache(self, f: h5py.File) -> None:
        try:
            c = f.id.get_mdc_config()
            c.set_initial_size = True
            c.initial_size = self.cache_bytes // 2
            c.min_size = min(self.cache_bytes // 2, 1 << 18)
            c.max_size = self.cache_bytes
            f.id.set_mdc_config(c)
        except Exception:  # an HDF5 build without the call: keep its defaults
            pass

    def group(self, shard: str, traj_id: str) -> h5py.Group:
        return self._file(shard)["trajectories"][traj_id]

    def images(self, shard: str, traj_id: str) -> h5py.Dataset:
        """The (cached) vlen image dataset of one trajectory."""
        self._file(shard)  # resets caches after a fork, marks the file recently used
        key = (shard, traj_id)
        ds = self._images.get(key)
        if ds is None:
            ds = self.group(shard, traj_id)["images"]
            self._images[key] = ds
            while len(self._images) > self.max_trajectories:
                self._images.popitem(last=False)
        else:
            self._images.move_to_end(key)
        return ds

    def _damaged(self, shard: str, traj_id: str, frames, e: BaseException):
        from .layout import DatasetError

        fr = [frames] if isinstance(frames, int) else list(frames)
        what = (f"frame {fr[0]}" if len(fr) == 1 else f"frames {fr}" if len(fr) <= 8
                else f"{len(fr)} frames ({fr[0]}..{fr[-1]})")
        return DatasetError(
            f"dataset {self.root}, shard {shard}, trajectory {traj_id}, {what}: cannot be read "
            f"({type(e).__name__}: {' '.join(str(e).split())[:160]}); the shard is truncated or corrupt: run "
            f"`metricnet-data verify {self.root}`, then convert the dataset again")

    def _checked(self, shard: str, traj_id: str, indices, frames: list[bytes]) -> list[bytes]:
        from .layout import DatasetError

        for i, b in zip(indices, frames):
            if not (len(b) > 4 and b[:2] == b"\xff\xd8" and b[-2:] == b"\xff\xd9"):
                raise DatasetError(f"dataset {self.root}, shard {shard}, trajectory {traj_id}, frame {int(i)}: not a "
                                   f"complete JPEG ({len(b)} bytes); the shard is corrupt: run `metricnet-data "
                                   f"verify {self.root}`")
        return frames

    def jpeg(self, shard: str, traj_id: str, index: int) -> bytes:
        return self.jpegs(shard, traj_id, [index])[0]

    def jpegs(self, shard: str, traj_id: str, indices) -> list[bytes]:
        """Several frames in one HDF5 read (an element selection keeps the order given). A damaged shard raises
        DatasetError naming the dataset, the shard, the trajectory and the frames."""
        from .layout import DatasetError

        try:
            return self._checked(shard, traj_id, np.asarray(indices).reshape(-1),
                                 self._jpegs(shard, traj_id, indices))
        except (DatasetError, IndexError):
            raise
        except Exception as e:  # noqa: BLE001 - h5py raises OSError, KeyError, RuntimeError, ... on damage
            raise self._damaged(shard, traj_id, np.asarray(indices).reshape(-1).tolist(), e) from None

    def _jpegs(self, shard: str, traj_id: str, indices) -> list[bytes]:
        ds = self.images(shard, traj_id)
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        if idx.size == 0:
            return []
        if idx.min() < 0 or idx.max() >= ds.shape[0]:
            raise IndexError(f"{shard}:{traj_id}: frame index out of range 0..{ds.shape[0] - 1}: {idx.tolist()}")
        out = np.empty(idx.size, dtype=object)
        fspace = ds.id.get_space()
        fspace.select_elements(idx.astype(np.uint64).reshape(-1, 1))
        ds.id.read(h5py.h5s.create_simple((idx.size,)), fspace, out)
        return [a.tobytes() for a in out]

    def array(self, shard: str, traj_id: str, name: str, index=None) -> np.ndarray:
        from ..core.untrusted import UntrustedInputError, h5_read
        from .layout import DatasetError

        ds = self.group(shard, traj_id)[name]
        try:
            return h5_read(ds, f"{shard}:{traj_id}", () if index is None else index)
        except UntrustedInputError as e:
            raise DatasetError(f"{e}; run `metricnet-data verify`") from None

    def close(self):
        self._images = OrderedDict()
        for f in self._files.values():
            try:
                f.close()
            except Exception:
                pass
        self._files = OrderedDict()

    def __getstate__(self):
        return {"root": self.root, "max_open": self.max_open, "max_trajectories": self.max_trajectories,
                "cache_bytes": self.cache_bytes, "_files": OrderedDict(), "_images": OrderedDict(), "_pid": None}

    def __del__(self):
        self.close()
