"""Write one HDF5 shard of trajectories, deterministically (no object timestamps, fixed layout)."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from ..core.jpeg import frame_size_problem
from ..core.trajectory import SourceError, Trajectory

JPEG_SOI = b"\xff\xd8"
_VLEN_U8 = h5py.vlen_dtype(np.uint8)
_IMAGE_CHUNK = 64  # frames per HDF5 chunk of the image dataset
_FLUSH_FRAMES = 256  # frames buffered before they are written (keeps streamed readers flat in memory)


def _group(parent: h5py.Group, name: str) -> h5py.Group:
    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    gcpl.set_obj_track_times(False)
    return h5py.Group(h5py.h5g.create(parent.id, name.encode(), gcpl=gcpl))


def _dataset(group: h5py.Group, name: str, data: np.ndarray) -> None:
    group.create_dataset(name, data=data, track_times=False)


class ShardWriter:
    """Append trajectories to a new shard file. Use as a context manager; the caller renames the file."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.file = h5py.File(self.path, "w", libver=("v110", "v110"))
        self.root = _group(self.file, "trajectories")
        self.file.attrs["format_version"] = 1
        self.count = 0
        self.frames = 0
        self.image_bytes = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self):
        if self.file:
            self.file.close()
            self.file = None

    def remove(self, traj_id: str) -> None:
        """Drop a trajectory written by a source that later failed (keeps the shard consistent)."""
        if traj_id in self.root:
            g = self.root[traj_id]
            self.frames -= len(g["position"])
            del self.root[traj_id]
            self.count -= 1

    def add(self, traj: Trajectory, check_jpeg: bool = True) -> dict:
        """Write one trajectory; returns its summary row. Raises SourceError (and writes nothing) on bad data."""
        if traj.traj_id in self.root:
            raise SourceError(traj.source, f"duplicate trajectory id {traj.traj_id!r}")
        n = traj.num_frames
        if n == 0:
            raise SourceError(traj.source, f"trajectory {traj.traj_id} has no frames")
        if not (np.isfinite(traj.position).all() and np.isfinite(traj.yaw).all() and np.isfinite(traj.time).all()):
            raise SourceError(traj.source, f"trajectory {traj.traj_id}: non-finite pose or time")
        g = _group(self.root, traj.traj_id)
        try:
            images = g.create_dataset(
                "images", shape=(n,), dtype=_VLEN_U8, chunks=(min(_IMAGE_CHUNK, n),), track_times=False
            )
            written = 0
            nbytes = 0
            buf: list[np.ndarray] = []
            for jpeg in traj.images:
                if written + len(buf) >= n:
                    raise SourceError(traj.source, f"trajectory {traj.traj_id}: more images than poses ({n})")
                b = bytes(jpeg)
                if check_jpeg and not b.startswith(JPEG_SOI):
                    raise SourceError(traj.source, f"trajectory {traj.traj_id}: frame {written + len(buf)} is not a JPEG")
                if check_jpeg and (why := frame_size_problem(b)):
                    raise SourceError(traj.source, f"trajectory {traj.traj_id}: frame {written + len(buf)}: {why}")
                nbytes += len(b)
                buf.append(np.frombuffer(b, dtype=np.uint8))
                if len(buf) >= _FLUSH_FRAMES:
                    self._flush(images, written, buf)
                    written += len(buf)
                    buf = []
            if buf:
                self._flush(images, written, buf)
                written += len(buf)
            if written != n:
                raise SourceError(traj.source, f"trajectory {traj.traj_id}: {written} images for {n} poses")
            _dataset(g, "position", traj.position)
            _dataset(g, "yaw", traj.yaw)
            _dataset(g, "time", traj.time)
            if traj.target_ok is not None:
                if len(traj.target_ok) != n:
                    raise SourceError(traj.source, f"trajectory {traj.traj_id}: target_ok length {len(traj.target_ok)} != {n}")
                _dataset(g, "target_ok", traj.target_ok.astype(np.uint8))
            for key in sorted(traj.extras):
                arr = np.asarray(traj.extras[key])
                if arr.shape[:1] != (n,):
                    raise SourceError(traj.source, f"trajectory {traj.traj_id}: extra {key!r} has {arr.shape[:1]} rows, {n} frames")
                if key in ("images", "position", "yaw", "time", "target_ok"):
                    raise SourceError(traj.source, f"extra array name {key!r} is reserved")
                g.create_dataset(key, data=arr, track_times=False, chunks=True if arr.ndim > 1 else None,
                                 compression="gzip" if arr.ndim > 1 else None, compression_opts=1 if arr.ndim > 1 else None)
            attrs = {
                "dataset": traj.dataset,
                "source": traj.source,
                "camera": traj.camera_json(),
                "robot": traj.robot,
                "environment": traj.environment,
                "rate_hz": float(traj.rate_hz),
                "split": traj.split,
            }
            for k in sorted(traj.attrs):
                v = traj.attrs[k]
                attrs[k] = v if isinstance(v, (int, float, str)) else json.dumps(v, sort_keys=True)
            for k in sorted(attrs):
                g.attrs[k] = attrs[k]
        except BaseException:
            if traj.traj_id in self.root:
                del self.root[traj.traj_id]
            raise
        self.count += 1
        self.frames += n
        self.image_bytes += nbytes
        return {
            "traj_id": traj.traj_id,
            "dataset": traj.dataset,
            "source": traj.source,
            "frames": n,
            "length_m": float(np.linalg.norm(np.diff(traj.position, axis=0), axis=1).sum()) if n > 1 else 0.0,
            "duration_s": float(traj.time[-1] - traj.time[0]),
            "rate_hz": float(traj.rate_hz),
            "camera": traj.camera_json(),
            "robot": traj.robot,
            "environment": traj.environment,
            "split": traj.split,
            "image_bytes": nbytes,
        }

    @staticmethod
    def _flush(ds: h5py.Dataset, start: int, buf: list[np.ndarray]) -> None:
        arr = np.empty(len(buf), dtype=object)
        for i, b in enumerate(buf):
            arr[i] = b
        # low-level write: h5py's slicing turns equal-length arrays into a 2-D block and refuses them
        fspace = ds.id.get_space()
        fspace.select_hyperslab((start,), (len(buf),))
        ds.id.write(h5py.h5s.create_simple((len(buf),)), fspace, arr)
