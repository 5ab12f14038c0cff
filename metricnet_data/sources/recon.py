"""RECON: one HDF5 file per trajectory (``images/rgb_left`` JPEGs in a zero-padded ``|S<n>`` array,
``jackal/position``, ``jackal/yaw``, ``collision/*``). Frames are copied byte for byte."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import h5py
import numpy as np

from ..core.trajectory import SourceError, Trajectory
from ..store.source_files import Source
from .common import camera_for, card, dataset_name, frame_policy, motion_config, trajectory_attrs
from .discovery import check_refused, discover, safe_id
from .jpeg import FrameError, strip_padding
from ..core.jpeg import jpeg_size
from .motion import clean, traj_suffix

DEFAULT_KEYS = {"image": "images/rgb_left", "position": "jackal/position", "yaw": "jackal/yaw"}
DEFAULT_COLLISION = ["collision/any"]
_CHUNK = 64  # frames read from the HDF5 image array at a time


def is_recon_file(path: Path) -> bool:
    return path.suffix.lower() in (".hdf5", ".h5")


RELEASE_FOLDER = "recon_release"


def discover_recon(src: str | Path, cfg: dict | None = None, exclude=None) -> tuple[Path, list[Source]]:
    """Every ``*.hdf5`` under SRC (with or without a ``recon_release/`` folder).

    Passing the parent of ``recon_release/`` or the folder itself gives the same source keys (and so the same
    trajectory names and splits): a leading ``recon_release/`` is dropped from the keys."""
    import dataclasses

    root, sources = discover(src, is_recon_file, exclude=exclude)
    prefix = RELEASE_FOLDER + "/"
    if sources and all(s.key.startswith(prefix) for s in sources):
        root = root / RELEASE_FOLDER
        sources = [dataclasses.replace(s, key=s.key[len(prefix):]) for s in sources]
    return root, sources


def _frame_bytes(row, index: int, key: str, source: str) -> bytes:
    if isinstance(row, np.ndarray) and row.dtype == np.uint8:  # variable-length uint8 storage
        raw = row.tobytes()
    else:
        raw = bytes(row)
    b = strip_padding(raw)
    if b is None or not b.startswith(b"\xff\xd8"):
        raise SourceError(source, f"frame {index} of {key} is not a complete JPEG (no start or end marker): "
                                  f"the file is corrupt or truncated")
    return b


def _read_rows(ds: h5py.Dataset, a: int, b: int):
    """Rows a..b-1 of the image array as raw bytes, padding included (fixed-length strings are not stripped)."""
    from ..core.untrusted import h5_read

    block = h5_read(ds, ds.file.filename, slice(a, b))
    if block.dtype.kind == "S":
        raw = block.view(np.uint8).reshape(len(block), block.dtype.itemsize)
        return [raw[i].tobytes() for i in range(len(block))]
    return list(block)


def _frames(path: str, source: str, key: str, a: int, b: int, policy) -> Iterator[bytes]:
    """Stream frames a..b-1 from the file (reopened here so nothing stays in memory between trajectories)."""
    from ..core.untrusted import h5_open

    with h5_open(path) as f:
        ds = f[key]
        for c in range(a, b, _CHUNK):
            for j, row in enumerate(_read_rows(ds, c, min(b, c + _CHUNK))):
                try:
                    out = policy.from_jpeg(_frame_bytes(row, c + j, key, source))
                except FrameError as e:
                    raise SourceError(source, f"frame {c + j} of {key} does not decode as an image: {e}") from None
                yield out


def _open(source: Source) -> h5py.File:
    from ..core.untrusted import UntrustedInputError, h5_open

    try:
        return h5_open(source.path, self_contained=False)
    except UntrustedInputError as e:
        raise SourceError(source.key, f"{e.reason}; the file may be truncated: download it again") from None


def _check_links(f: h5py.File, source: str) -> None:
    """Only hard links inside the file, and no dataset stored outside it (external raw storage, virtual sources):
    either would let a crafted file copy any local file into the shard."""
    from ..core.untrusted import describe_foreign, foreign_objects

    bad = foreign_objects(f)
    if bad:
        raise SourceError(source, describe_foreign(bad) + "; RECON files hold all their data inside the file, so this one "
                                                  "is crafted or damaged and nothing from it was read")


def _check_declared(ds: h5py.Dataset, name: str, n: int | None, file_size: int, source: str) -> None:
    """The shape a dataset declares must fit the image count and the file before anything is read from it."""
    if n is not None and ds.shape[:1] != (n,):
        raise SourceError(source, f"{name} declares {ds.shape[0] if ds.shape else 0} rows for {n} images; "
                                  f"the arrays of one trajectory must have one row per frame")
    from ..core.untrusted import UntrustedInputError, h5_check_inflation

    try:
        h5_check_inflation(ds, name)  # the cap every HDF5 reader applies, our own shards included
    except UntrustedInputError as e:
        raise SourceError(source, e.reason) from None


def _need(f: h5py.File, key: str, source: str) -> h5py.Dataset:
    if key not in f or not isinstance(f[key], h5py.Dataset):
        have = sorted(f.keys())
        raise SourceError(source, f"missing dataset {key!r} (top-level groups: {', '.join(have) or 'none'}); "
                                  f"is this a RECON file? (set keys.* in the pipeline for another layout)")
    return f[key]


def read_recon(source: Source, cfg: dict) -> Iterator[Trajectory]:
    check_refused(source)
    keys = {**DEFAULT_KEYS, **(cfg.get("keys") or {})}
    policy = frame_policy(cfg)
    motion = motion_config(cfg)
    rate = float(cfg.get("rate_hz") or 0.0)
    import os

    from ..core.untrusted import UntrustedInputError, h5_errors, h5_read

    file_size = os.path.getsize(source.path)
    with _open(source) as f, h5_errors(source.key, "the file may be truncated: download it again", SourceError):
        try:
            _check_links(f, source.key)
            img = _need(f, keys["image"], source.key)
            if img.ndim != 1:
                raise SourceError(source.key, f"{keys['image']} has shape {img.shape}; expected one JPEG per row")
            n = len(img)
            _check_declared(img, keys["image"], None, file_size, source.key)
            for k in (keys["position"], keys["yaw"]):
                _check_declared(_need(f, k, source.key), k, n, file_size, source.key)
            pos = np.asarray(h5_read(_need(f, keys["position"], source.key), keys["position"]), dtype=np.float64)
            yaw = np.asarray(h5_read(_need(f, keys["yaw"], source.key), keys["yaw"]), dtype=np.float64).reshape(-1)
        except UntrustedInputError as e:
            raise SourceError(source.key, e.reason) from None
        except (OSError, KeyError, RuntimeError, TypeError, ValueError) as e:
            raise SourceError(source.key, f"cannot read the arrays ({e}); the file may be truncated")
        if pos.ndim != 2 or pos.shape[1] < 2:
            raise SourceError(source.key, f"{keys['position']} has shape {pos.shape}; expected (T, 2) or (T, 3)")
        if len(pos) != n or len(yaw) != n:
            raise SourceError(source.key, f"{n} images but {len(pos)} positions and {len(yaw)} yaws")
        if n == 0:
            raise SourceError(source.key, "no frames")
        position = np.ascontiguousarray(pos[:, :2])
        collision = np.zeros(n, dtype=bool)
        coll_keys = [k for k in (cfg.get("collision_keys") or DEFAULT_COLLISION) if k in f]
        for k in coll_keys:
            if not isinstance(f[k], h5py.Dataset):
                raise SourceError(source.key, f"{k} is not an array")
            _check_declared(f[k], k, n, file_size, source.key)
            c = np.asarray(h5_read(f[k], k)).reshape(n, -1).any(axis=1)
            collision |= c
        target_ok = None
        if coll_keys:
            first = np.flatnonzero(collision)
            target_ok = np.ones(n, dtype=bool)
            if len(first):
                target_ok[first[0]:] = False  # from the first collision on, no frame is a target
        extras = {}
        for k in cfg.get("extras") or []:
            if k in f and isinstance(f[k], h5py.Dataset) and f[k].shape[:1] == (n,) and f[k].dtype.kind in "biuf":
                _check_declared(f[k], k, n, file_size, source.key)
                extras[k.replace("/", "_")] = np.asarray(h5_read(f[k], k))
        first_jpeg = _frame_bytes(_read_rows(img, 0, 1)[0], 0, keys["image"], source.key)
    size = jpeg_size(first_jpeg)
    if size is None:
        raise SourceError(source.key, f"frame 0 of {keys['image']} has no readable JPEG header")
    cleaned = clean(position, yaw, motion, source=source.key)
    if not cleaned.pieces:
        raise SourceError(source.key, "no usable frames after cleaning " + str(cleaned.notes())
                          + (f"; {cleaned.warning}" if cleaned.warning else ""))
    c = card(cfg)
    base = safe_id(source.key)
    for i, (a, b) in enumerate(cleaned.pieces):
        yield Trajectory(
            traj_id=base + traj_suffix(i, len(cleaned.pieces)),
            dataset=dataset_name(cfg),
            source=source.key,
            images=_frames(source.path, source.key, keys["image"], a, b, policy),
            position=position[a:b],
            yaw=yaw[a:b],
            time=(a + np.arange(b - a)) / rate if rate > 0 else None,
            camera=camera_for(cfg, policy, size),
            robot=str(c.get("robot", "")),
            environment=str(c.get("environment", "")),
            rate_hz=rate,
            extras={k: v[a:b] for k, v in extras.items()},
            target_ok=None if target_ok is None else target_ok[a:b],
            attrs=trajectory_attrs(cfg, position[a:b], cleaned, {"frames_in_source": n, "first_frame": a,
                                                                   "collision_frames": int(collision.sum())}),
        )
