"""The GNM layout (GoStanford2 and any dataset processed for NoMaD / ViNT / FlowNav):

    <dataset>/<trajectory>/0.jpg ... (T-1).jpg
    <dataset>/<trajectory>/traj_data.pkl          {"position": (T, 2), "yaw": (T,) or (T, 1)}
    <splits>/<dataset>/{train,test}/traj_names.txt

``traj_data.pkl`` is read with a restricted unpickler: only dicts, lists, tuples, strings, numbers and NumPy
arrays are accepted; a pickle that refers to anything else (a function, a class) is refused unexecuted.
"""

from __future__ import annotations

import hashlib
import io
import pickle
from pathlib import Path
from typing import Iterator

import numpy as np

from ..core.trajectory import SourceError, Trajectory
from ..store.builder import Source
from .common import camera_for, card, dataset_name, frame_policy, motion_config, trajectory_attrs
from .discovery import check_refused, discover, safe_id
from .jpeg import is_complete, jpeg_size
from .motion import clean, traj_suffix

TRAJ_DATA = "traj_data.pkl"
MAX_PICKLE_BYTES = 256 << 20

# the only globals a pickle of plain data plus NumPy arrays needs (NumPy 1 and NumPy 2 module names)
_ALLOWED = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "scalar"),
    ("numpy.core.numeric", "_frombuffer"),
    ("numpy._core.numeric", "_frombuffer"),
}


class UnsafePickle(Exception):
    pass


class PlainDataUnpickler(pickle.Unpickler):
    """Resolves only the NumPy array reconstruction globals; every other global is refused."""

    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED:
            return super().find_class(module, name)
        raise UnsafePickle(f"{module}.{name}")

    def persistent_load(self, pid):
        raise UnsafePickle(f"persistent id {pid!r}")


def _check_plain(obj, depth: int = 0) -> None:
    if depth > 20:
        raise UnsafePickle("nesting deeper than 20 levels")
    if isinstance(obj, dict):
        for k, v in obj.items():
            _check_plain(k, depth + 1)
            _check_plain(v, depth + 1)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            _check_plain(v, depth + 1)
    elif isinstance(obj, np.ndarray):
        if obj.dtype.hasobject:
            raise UnsafePickle("a NumPy array of Python objects")
    elif obj is None or isinstance(obj, (bool, int, float, complex, str, bytes, np.generic)):
        return
    else:
        raise UnsafePickle(type(obj).__name__)


def load_plain_pickle(path: str | Path, key: str) -> object:
    """Unpickle a file that must hold plain data; SourceError naming the file otherwise."""
    p = Path(path)
    size = p.stat().st_size
    if size > MAX_PICKLE_BYTES:
        raise SourceError(key, f"{p.name} is {size} bytes; refusing pickles over {MAX_PICKLE_BYTES} bytes")
    data = p.read_bytes()
    try:
        obj = PlainDataUnpickler(io.BytesIO(data)).load()
        _check_plain(obj)
    except UnsafePickle as e:
        raise SourceError(key, f"{p.name} refers to {e}, which is not plain data (only dicts, lists, numbers and "
                               f"NumPy arrays are accepted). It was refused without running it: the file may be "
                               f"malicious. Rewrite it with plain arrays")
    except Exception as e:
        raise SourceError(key, f"{p.name} is not a readable pickle ({type(e).__name__}: {e}); the file may be truncated")
    return obj


def is_gnm_folder(path: Path) -> bool:
    """A trajectory folder: it holds traj_data.pkl, or frames (0.jpg) without one (then rejected, not skipped)."""
    return (path / TRAJ_DATA).is_file() or (path / "0.jpg").is_file()


def discover_gnm(src: str | Path, cfg: dict | None = None) -> tuple[Path, list[Source]]:
    """Every trajectory folder (holding ``traj_data.pkl``) under SRC; splits from ``cfg['splits']`` as params."""
    root, sources = discover(src, lambda p: False, is_gnm_folder)
    return root, sources


def read_splits(splits_dir: str | Path, name: str) -> dict[str, str]:
    """Trajectory folder name -> train/test from ``<dir>/<name>/{train,test}/traj_names.txt`` (or ``<dir>/{...}``)."""
    d = Path(splits_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: no such splits folder (expected <dir>/{name}/train/traj_names.txt)")
    base = d / name if (d / name).is_dir() else d
    out: dict[str, str] = {}
    found = False
    for split in ("train", "test"):
        f = base / split / "traj_names.txt"
        if not f.is_file():
            continue
        found = True
        for line in f.read_text().splitlines():
            t = line.strip()
            if not t:
                continue
            if out.get(t, split) != split:
                raise ValueError(f"{f}: trajectory {t!r} is listed in both train and test")
            out[t] = split
    if not found:
        raise FileNotFoundError(f"{base}: no train/traj_names.txt or test/traj_names.txt")
    return out


def splits_digest(splits: dict[str, str]) -> str:
    return hashlib.sha256("\n".join(f"{k}\t{v}" for k, v in sorted(splits.items())).encode()).hexdigest()


def _array(obj: dict, key: str, source: str) -> np.ndarray:
    if key not in obj:
        raise SourceError(source, f"{TRAJ_DATA} has no {key!r} entry (keys: {', '.join(map(str, obj))})")
    try:
        return np.asarray(obj[key], dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise SourceError(source, f"{TRAJ_DATA}[{key!r}] is not numeric ({e})")


def _frame(folder: Path, root: Path, i: int, key: str) -> bytes:
    f = folder / f"{i}.jpg"
    if f.is_symlink():
        try:
            f.resolve().relative_to(root)
        except ValueError:
            raise SourceError(key, f"{f.name} is a symbolic link outside the input root; not followed")
    try:
        b = f.read_bytes()
    except OSError as e:
        raise SourceError(key, f"frame {f.name} cannot be read ({e.strerror or e})")
    if not is_complete(b):
        raise SourceError(key, f"frame {f.name} is not a complete JPEG (corrupt or truncated)")
    return b


def _frames(folder: str, root: str, key: str, a: int, b: int, cfg: dict) -> Iterator[bytes]:
    policy = frame_policy(cfg)
    for i in range(a, b):
        out = policy.from_jpeg(_frame(Path(folder), Path(root), i, key))
        if out is None:
            raise SourceError(key, f"frame {i}.jpg does not decode")
        yield out


def read_gnm(source: Source, cfg: dict) -> Iterator[Trajectory]:
    check_refused(source)
    folder = Path(source.path)
    root = Path(source.params.get("root") or folder.parent).resolve()
    if not (folder / TRAJ_DATA).is_file():
        raise SourceError(source.key, f"frames but no {TRAJ_DATA} (positions and yaw); the folder is incomplete")
    obj = load_plain_pickle(folder / TRAJ_DATA, source.key)
    if not isinstance(obj, dict):
        raise SourceError(source.key, f"{TRAJ_DATA} holds a {type(obj).__name__}; expected a dict with position, yaw")
    pos = _array(obj, "position", source.key)
    yaw = _array(obj, "yaw", source.key)
    if pos.ndim != 2 or pos.shape[1] < 2:
        raise SourceError(source.key, f"{TRAJ_DATA}['position'] has shape {pos.shape}; expected (T, 2)")
    if yaw.ndim == 2 and yaw.shape[1] == 1:
        yaw = yaw[:, 0]
    if yaw.ndim != 1 or len(yaw) != len(pos):
        raise SourceError(source.key, f"{TRAJ_DATA}: yaw has shape {yaw.shape} for {len(pos)} positions")
    n = len(pos)
    if n == 0:
        raise SourceError(source.key, f"{TRAJ_DATA} has no poses")
    position = np.ascontiguousarray(pos[:, :2])
    missing = [i for i in range(n) if not (folder / f"{i}.jpg").exists()]
    if missing:
        raise SourceError(source.key, f"{len(missing)} of {n} frames missing (first: {missing[0]}.jpg); "
                                      f"the layout needs 0.jpg .. {n - 1}.jpg")
    size = jpeg_size(_frame(folder, root, 0, source.key))
    if size is None:
        raise SourceError(source.key, "frame 0.jpg has no readable JPEG header")
    policy = frame_policy(cfg)
    cleaned = clean(position, yaw, motion_config(cfg), source=source.key)
    if not cleaned.pieces:
        raise SourceError(source.key, "no usable frames after cleaning " + str(cleaned.notes())
                          + (f"; {cleaned.warning}" if cleaned.warning else ""))
    c = card(cfg)
    split = str(source.params.get("split", ""))
    rate = float(cfg.get("rate_hz") or 0.0)
    base = safe_id(source.key)
    for i, (a, b) in enumerate(cleaned.pieces):
        yield Trajectory(
            traj_id=base + traj_suffix(i, len(cleaned.pieces)),
            dataset=dataset_name(cfg),
            source=source.key,
            images=_frames(str(folder), str(root), source.key, a, b, cfg),
            position=position[a:b],
            yaw=yaw[a:b],
            time=(a + np.arange(b - a)) / rate if rate > 0 else None,
            camera=camera_for(cfg, policy, size),
            robot=str(c.get("robot", "")),
            environment=str(c.get("environment", "")),
            rate_hz=rate,
            split=split,
            attrs=trajectory_attrs(cfg, position[a:b], cleaned, {"frames_in_source": n, "first_frame": a}),
        )
