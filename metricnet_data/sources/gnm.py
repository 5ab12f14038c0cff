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
import os
import pickle
import re
from pathlib import Path
from typing import Iterator

import numpy as np

from ..core.trajectory import SourceError, Trajectory
from ..store.source_files import Source
from .common import camera_for, card, dataset_name, frame_policy, motion_config, trajectory_attrs
from .discovery import check_refused, discover, safe_id
from .jpeg import FrameError, is_complete
from ..core.jpeg import jpeg_size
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


class TooLarge(Exception):
    """The pickle declares more data than its size can hold (a memory or work bomb)."""


def _array_budget(file_size: int) -> int:
    """Elements any one array may declare: its data must be in the file (8x slack for small dtypes), plus 4096."""
    return 8 * int(file_size) + 4096


def _guarded(fn, budget: int):
    """An allowed NumPy constructor that first checks the shape it is asked for against ``budget`` elements."""

    def call(*args, **kw):
        args = tuple(np.ndarray if isinstance(a, type) and issubclass(a, _GuardedNdarray) else a for a in args)
        for a in list(args) + list(kw.values()):
            shape = a if isinstance(a, tuple) else (a,) if isinstance(a, int) and not isinstance(a, bool) else None
            if shape and all(isinstance(x, int) and not isinstance(x, bool) for x in shape):
                n = 1
                for x in shape:
                    if x < 0:
                        raise TooLarge(f"an array with a negative dimension {shape}")
                    n *= x
                    if n > budget:
                        raise TooLarge(f"an array of shape {shape}, more elements than a file of this size holds")
        return fn(*args, **kw)

    return call


class PlainDataUnpickler(pickle.Unpickler):
    """Resolves only the NumPy array reconstruction globals; every other global is refused. The array
    constructors are guarded: an array may not declare more elements than the file could hold."""

    def __init__(self, file, budget: int = 1 << 40):
        super().__init__(file)
        self.budget = int(budget)

    def find_class(self, module: str, name: str):
        if (module, name) in _ALLOWED:
            obj = super().find_class(module, name)
            if name in ("_reconstruct", "_frombuffer"):
                return _guarded(obj, self.budget)
            if name == "ndarray":
                return _GuardedNdarray.make(self.budget)
            return obj
        raise UnsafePickle(f"{module}.{name}")

    def persistent_load(self, pid):
        raise UnsafePickle(f"persistent id {pid!r}")


class _GuardedNdarray(np.ndarray):
    """``numpy.ndarray`` as a pickle sees it: calling it (an uninitialised array of any declared shape) is checked
    against the budget; used as the class argument of ``_reconstruct`` it builds plain arrays."""

    _budget = 1 << 40

    @classmethod
    def make(cls, budget: int):
        return type("ndarray", (cls,), {"_budget": int(budget)})

    def __new__(cls, shape=(), *a, **kw):
        _guarded(lambda *x, **y: None, cls._budget)(shape if isinstance(shape, tuple) else (shape,))
        return np.ndarray.__new__(np.ndarray, shape, *a, **kw)


def _check_plain(obj, budget: int = 1 << 30) -> None:
    """Plain data only, at most ``budget`` nodes *as expanded* (a list shared 40 times counts 40 times: that is
    what ``np.asarray`` would walk). Each distinct object is visited once, so a small pickle of nested shared
    lists is refused in linear time instead of being walked for ever."""
    size: dict[int, int] = {}

    def walk(o, depth: int) -> int:
        if depth > 20:
            raise UnsafePickle("nesting deeper than 20 levels")
        if isinstance(o, (dict, list, tuple)):
            k = id(o)
            if k in size:
                return size[k]
            size[k] = budget + 1  # a cycle: counted as too large
            items = [x for kv in o.items() for x in kv] if isinstance(o, dict) else o
            n = 1
            for v in items:
                n += walk(v, depth + 1)
                if n > budget:
                    raise TooLarge(f"more than {budget} nested values for a file of this size")
            size[k] = n
            return n
        if isinstance(o, np.ndarray):
            if o.dtype.hasobject:
                raise UnsafePickle("a NumPy array of Python objects")
            if type(o) is not np.ndarray:
                raise UnsafePickle(f"a NumPy array subclass {type(o).__name__}")
            return 1
        if o is None or isinstance(o, (bool, int, float, complex, str, bytes, np.generic)):
            return 1
        raise UnsafePickle(type(o).__name__)

    if walk(obj, 0) > budget:
        raise TooLarge(f"more than {budget} nested values for a file of this size")


def load_plain_pickle(path: str | Path, key: str) -> object:
    """Unpickle a file that must hold plain data; SourceError naming the file otherwise."""
    from ..store.source_files import open_regular

    p = Path(path)
    try:
        with open_regular(p) as fh:
            size = os.fstat(fh.fileno()).st_size
            if size > MAX_PICKLE_BYTES:
                raise SourceError(key, f"{p.name} is {size} bytes; refusing pickles over {MAX_PICKLE_BYTES} bytes")
            data = fh.read()
    except OSError as e:
        raise SourceError(key, f"{p.name} cannot be read ({e.strerror or e})")
    try:
        obj = PlainDataUnpickler(io.BytesIO(data), budget=_array_budget(len(data))).load()
        _check_plain(obj, budget=4 * len(data) + 64)
    except TooLarge as e:
        raise SourceError(key, f"{p.name} declares {e}: the file is corrupt or crafted (a memory bomb); refused "
                               f"without allocating it")
    except MemoryError:
        raise SourceError(key, f"{p.name} declares more memory than is available: corrupt or crafted; refused")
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


def discover_gnm(src: str | Path, cfg: dict | None = None, exclude=None) -> tuple[Path, list[Source]]:
    """Every trajectory folder (holding ``traj_data.pkl``) under SRC; splits from ``cfg['splits']`` as params."""
    root, sources = discover(src, lambda p: False, is_gnm_folder, exclude=exclude)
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
    from ..store.source_files import open_regular

    f = folder / f"{i}.jpg"
    if f.is_symlink():
        try:
            f.resolve().relative_to(root)
        except (ValueError, RuntimeError, OSError):
            raise SourceError(key, f"{f.name} is a symbolic link outside the input root (or a loop); not followed")
    try:
        with open_regular(f) as fh:
            b = fh.read()
    except OSError as e:
        raise SourceError(key, f"frame {f.name} cannot be read ({e.strerror or e})")
    if not is_complete(b):
        raise SourceError(key, f"frame {f.name} is not a complete JPEG (corrupt or truncated)")
    return b


def _frames(folder: str, root: str, key: str, a: int, b: int, cfg: dict, size=None,
            attrs: dict | None = None) -> Iterator[bytes]:
    """Frames a..b-1. A frame whose size differs from frame 0's is kept, counted and recorded in ``attrs``
    (written after the frames): a warning on the trajectory, printed at the end of the ingest."""
    policy = frame_policy(cfg)
    odd = []
    for i in range(a, b):
        raw = _frame(Path(folder), Path(root), i, key)
        if size is not None and jpeg_size(raw) != size:
            odd.append(i)
        try:
            out = policy.from_jpeg(raw)
        except FrameError as e:
            raise SourceError(key, f"frame {i}.jpg does not decode as an image (corrupt): {e}") from None
        yield out
    if odd and attrs is not None:
        attrs["mixed_frame_sizes"] = len(odd)
        _warn(attrs, f"{len(odd)} frames differ in size from frame 0 ({size[0]}x{size[1]}; first: {odd[0]}.jpg)")


def _warn(attrs: dict, text: str) -> None:
    attrs["warning"] = f"{attrs['warning']}; {text}" if attrs.get("warning") else text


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
    try:
        names = set(os.listdir(folder))
    except OSError as e:
        raise SourceError(source.key, f"the folder cannot be listed ({e.strerror or e})")
    numbered = {int(m.group(1)) for m in map(re.compile(r"^(\d+)\.jpg$").match, names) if m}
    extra_images = sum(1 for k in numbered if k >= n)
    present = len(numbered) - extra_images
    if present < n:  # found without looping over n: the pickle may declare far more poses than there are frames
        first = 0
        while first in numbered:
            first += 1
        raise SourceError(source.key, f"{n - present} of {n} frames missing (first: {first}.jpg); "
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
        attrs = trajectory_attrs(cfg, position[a:b], cleaned, {"frames_in_source": n, "first_frame": a})
        if extra_images:
            attrs["images_without_pose"] = extra_images
            _warn(attrs, f"{extra_images} more images than poses in {TRAJ_DATA}: frames {n}.jpg and later have "
                         f"no pose and were not used")
        yield Trajectory(
            traj_id=base + traj_suffix(i, len(cleaned.pieces)),
            dataset=dataset_name(cfg),
            source=source.key,
            images=_frames(str(folder), str(root), source.key, a, b, cfg, size, attrs),
            position=position[a:b],
            yaw=yaw[a:b],
            time=(a + np.arange(b - a)) / rate if rate > 0 else None,
            camera=camera_for(cfg, policy, size),
            robot=str(c.get("robot", "")),
            environment=str(c.get("environment", "")),
            rate_hz=rate,
            split=split,
            attrs=attrs,
        )
