"""The frozen-encoder feature cache: every frame of a dataset encoded once, beside its shards.

When a recipe's image encoder is frozen (``model.features`` in the CPU recipes), decoding a JPEG and running the
encoder is the same work at every epoch and for every sample that shows the frame. The cache does it once::

    DATASET/features/<key>/spec.json           the FeatureSpec (encoder, weights sha256, preprocessing) + key
    DATASET/features/<key>/part-00000.npy      float16 (frames of the shard, C, h, w), trajectories in shard order
    DATASET/features/<key>/part-00000.json     {"file", "bytes", "sha256", "trajectories": {traj_id: [row, count]}}

``key`` is the first 16 hex digits of the sha256 of the spec's canonical JSON, so another encoder, weight file,
input size or preprocessing version is another cache, never a stale one. Each shard's array is written to a
temporary name, fsynced and renamed, and its record is written after it: a killed build leaves whole shards or
nothing, and a rerun encodes only the shards without a record. ``metricnet-data verify`` re-hashes every cache.

Frames are encoded one at a time on one intra-op thread: on CPU, oneDNN picks other kernels for a batch of one
than for larger batches and for another thread count, and one frame at a time is what the closed loop does, so
the cached features are bit-identical to features computed on the fly by :meth:`FrameEncoder.encode_rgb`
(tested). It is also no slower (a single frame gains nothing from a second thread).
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
import torch

from ..store.layout import DatasetError, DatasetLayout, FolderLock, atomic_write_json, fsync_dir
from .preprocess import crop_box

FEATURE_VERSION = 1


@dataclass(frozen=True)
class FeatureSpec:
    """What a cached feature is a function of (besides the JPEG bytes)."""

    encoder: str = "lite0"
    weights_sha256: str = ""
    input_size: tuple[int, int] = (128, 96)  # (width, height) the 4:3 centre crop is resized to
    layer: str = "trunk"  # Lite0 stem + MBConv blocks: 320 channels at 1/32
    dtype: str = "float16"
    preprocessing: dict = field(default_factory=lambda: {
        "decode": "cv2.imdecode full size, BGR -> RGB, EXIF orientation ignored",
        "crop": "4:3 centre crop (preprocess.crop_box)",
        "resize": "cv2 INTER_AREA when shrinking more than 2x, else INTER_LINEAR; none at equal size",
        "normalise": "(x - 127) / 128 (TensorFlow Lite preprocessing)",
        "batch": "one frame at a time",
    })
    version: int = FEATURE_VERSION

    def to_dict(self) -> dict:
        d = asdict(self)
        d["input_size"] = [int(v) for v in self.input_size]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "FeatureSpec":
        d = dict(d)
        d.pop("key", None)
        d["input_size"] = tuple(int(v) for v in d.get("input_size", (128, 96)))
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})

    @property
    def key(self) -> str:
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def grid(self) -> tuple[int, int]:
        """(h, w) of the feature map."""
        w, h = self.input_size
        return (h + 31) // 32, (w + 31) // 32


def feature_config(model_cfg: dict) -> dict | None:
    """The ``features`` block of a recipe's model settings (None: the recipe encodes images itself)."""
    f = (model_cfg or {}).get("features")
    return dict(f) if f else None


class FrameEncoder:
    """The frozen encoder of a FeatureSpec: JPEG bytes or RGB frames -> float16 (C, h, w) features."""

    def __init__(self, encoder: str = "lite0", input_size: tuple[int, int] = (128, 96), weights: str | None = None):
        if encoder != "lite0":
            raise ValueError(f"feature encoder {encoder!r}: only 'lite0' (EfficientNet-Lite0, installed with the "
                             "package) can be cached")
        w, h = (int(v) for v in input_size)
        if w % 32 or h % 32 or w < 32 or h < 32 or w * 3 != h * 4 or w > 1024:
            raise ValueError(f"feature input size {w}x{h}: must be 4:3 (the frames' crop), at most 1024 wide, with "
                             "both sides multiples of 32 (Lite0's padding is fixed for them): 128x96, 256x192, ...")
        from ..models.lite0 import load_lite0

        self.net, digest = load_lite0(weights)
        self.weights_file = weights
        self.spec = FeatureSpec(encoder=encoder, weights_sha256=digest, input_size=tuple(int(v) for v in input_size))

    def _prepare(self, rgb: np.ndarray) -> torch.Tensor:
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 image HxWx3, got {rgb.dtype} {rgb.shape}")
        x0, y0, w, h = crop_box(rgb.shape[1], rgb.shape[0])
        crop = rgb[y0:y0 + h, x0:x0 + w]
        tw, th = self.spec.input_size
        if (w, h) != (tw, th):
            interp = cv2.INTER_AREA if (w > 2 * tw or h > 2 * th) else cv2.INTER_LINEAR
            crop = cv2.resize(crop, (tw, th), interpolation=interp)
        from ..models.lite0 import normalise_lite0

        return normalise_lite0(torch.from_numpy(np.ascontiguousarray(crop.transpose(2, 0, 1)))[None])

    @torch.no_grad()
    def encode_rgb(self, rgb: np.ndarray) -> torch.Tensor:
        """One RGB uint8 frame -> float16 (C, h, w) (what the closed loop calls)."""
        from ..models.lite0 import lite0_trunk

        x = self._prepare(rgb)
        threads = torch.get_num_threads()
        if threads == 1:
            return lite0_trunk(self.net, x)[0].to(torch.float16)
        # always on one intra-op thread: the kernels (and so the bits) depend on the thread count
        torch.set_num_threads(1)
        try:
            return lite0_trunk(self.net, x)[0].to(torch.float16)
        finally:
            torch.set_num_threads(threads)

    def encode_jpeg(self, data: bytes) -> torch.Tensor:
        img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        if img is None:
            raise ValueError(f"not a decodable JPEG ({len(data)} bytes)")
        return self.encode_rgb(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


def cache_dir(root: str | Path, spec: FeatureSpec) -> Path:
    return Path(root) / "features" / spec.key


def _manifest(root: Path) -> dict:
    layout = DatasetLayout(root)
    if not layout.manifest.is_file():
        raise DatasetError(f"{root}: no manifest.json (an incomplete dataset cannot be cached; rerun the command "
                           "that writes it)")
    try:
        return json.loads(layout.manifest.read_text())
    except (OSError, ValueError) as e:
        raise DatasetError(f"{layout.manifest}: unreadable ({e})") from e


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _record_current(out: Path, sh: dict) -> bool:
    """Whether the shard ``sh`` (a manifest entry) has a cache record made from these very shard bytes."""
    rec = out / (Path(sh["file"]).stem + ".json")
    if not rec.is_file():
        return False
    try:
        r = json.loads(rec.read_text())
    except (OSError, ValueError):
        return False
    if not (isinstance(r, dict) and r.get("shard_sha256") == sh.get("sha256") and (out / "spec.json").is_file()):
        return False
    f = out / Path(str(r.get("file"))).name
    try:
        return f.name == r.get("file") and f.is_file() and f.stat().st_size == r.get("bytes") and isinstance(
            r.get("trajectories"), dict)
    except OSError:
        return False


def build_cache(root: str | Path, encoder: FrameEncoder, say=None, progress: bool = True, force: bool = False) -> Path:
    """Encode every frame of the dataset ``root`` not yet cached; returns the cache folder. Resumable.

    ``force`` re-encodes every shard (a damaged cache that ``verify`` reports)."""
    root = Path(root)
    manifest = _manifest(root)
    spec = encoder.spec
    out = cache_dir(root, spec)
    out.mkdir(parents=True, exist_ok=True)
    layout = DatasetLayout(root)
    if force:
        for sh in manifest.get("shards", []):
            (out / (Path(sh["file"]).stem + ".json")).unlink(missing_ok=True)
    todo = [sh for sh in manifest.get("shards", []) if not _record_current(out, sh)]
    if not todo:
        return out
    threads = torch.get_num_threads()
    # one frame at a time is latency-bound: intra-op threads only add synchronisation (and collapse to a crawl
    # when the cores are shared: 24 frames/s on 1 thread vs 0.3 on 2 under load, measured)
    torch.set_num_threads(1)
    try:
        return _build(root, encoder, out, layout, spec, todo, say)
    finally:
        torch.set_num_threads(threads)


def _build(root, encoder, out, layout, spec, todo, say):
    from ..progress import bar
    from ..store.shard_reader import ShardReader, read_poses

    import time

    lock = FolderLock(out / ".lock")
    for waited in range(7200):  # another process building the same cache (a second rank, a second user): wait
        try:
            lock.acquire()
            break
        except DatasetError:
            if waited == 0 and say:
                say(f"{out}: another process is building this cache; waiting for it")
            time.sleep(0.5)
    else:
        raise DatasetError(f"{out}: the cache lock was held for an hour; delete {out / '.lock'} if its process is gone")
    try:
        todo = [sh for sh in todo if not _record_current(out, sh)]  # what the other process did not do
        atomic_write_json(out / "spec.json", dict(spec.to_dict(), key=spec.key))
        reader = ShardReader(root, max_open=2)
        total = sum(int(sh.get("frames", 0)) for sh in todo)
        if say:
            say(f"caching {spec.encoder} features of {root} ({total} frames) in {out}")
        with bar(f"features {root.name}", total=total) as b:
            for sh in todo:
                name = sh["file"]
                record = out / (Path(name).stem + ".json")
                if _record_current(out, sh):
                    continue
                poses = read_poses(layout.shards_dir / name, name)
                feats, index, row = [], {}, 0
                for tp in poses:
                    for data in reader.jpegs(name, tp.traj_id, range(tp.num_frames)):
                        try:
                            feats.append(encoder.encode_jpeg(data).numpy())
                        except ValueError as e:
                            raise DatasetError(f"{layout.shards_dir / name}: trajectory {tp.traj_id}: {e}; run "
                                               f"`metricnet-data verify {root}`") from e
                        if b is not None:
                            b.advance()
                    index[tp.traj_id] = [row, tp.num_frames]
                    row += tp.num_frames
                arr = np.stack(feats) if feats else np.zeros((0, 0), dtype=np.float16)
                final = out / (Path(name).stem + ".npy")
                tmp = final.with_name(final.name + f".tmp{os.getpid()}")
                with open(tmp, "wb") as f:
                    np.save(f, arr, allow_pickle=False)
                    f.flush()
                    os.fsync(f.fileno())
                os.replace(tmp, final)
                fsync_dir(out)
                atomic_write_json(record, {"file": final.name, "bytes": final.stat().st_size,
                                           "sha256": _sha256(final), "shape": list(arr.shape),
                                           "shard_sha256": sh.get("sha256"), "trajectories": index})
        reader.close() if hasattr(reader, "close") else None
    finally:
        lock.release()
    return out


class FeatureStore:
    """Read-only access to one dataset's cache: ``frames(traj_id, frame_indices) -> float16 (n, C, h, w)``."""

    def __init__(self, root: str | Path, spec: FeatureSpec):
        self.root = Path(root)
        self.dir = cache_dir(root, spec)
        self.spec = spec
        self._arrays: dict[str, np.ndarray] = {}
        self._where: dict[str, tuple[str, int]] = {}
        if not (self.dir / "spec.json").is_file():
            raise DatasetError(f"{self.root}: no {spec.encoder} feature cache {spec.key} (build it with "
                               f"`metricnet-data features {self.root}`, or let `train` build it)")
        manifest = _manifest(self.root)
        for sh in manifest.get("shards", []):
            rec_path = self.dir / (Path(sh["file"]).stem + ".json")
            if not _record_current(self.dir, sh):
                raise DatasetError(f"{rec_path}: missing or made from other shard bytes than {sh['file']} has now "
                                   f"(the dataset changed after caching); rebuild with `metricnet-data features "
                                   f"{self.root}`")
            try:
                rec = json.loads(rec_path.read_text())
                file = Path(str(rec["file"])).name  # a bare file name inside the cache folder, never a path
                if file != rec["file"] or not file.endswith(".npy"):
                    raise ValueError(f"bad file name {rec['file']!r}")
                for tid, (row, count) in rec["trajectories"].items():
                    self._where[str(tid)] = (file, int(row), int(count))
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise DatasetError(f"{rec_path}: not a valid feature-cache record ({e}); rebuild with "
                                   f"`metricnet-data features {self.root}`") from None

    def _array(self, file: str) -> np.ndarray:
        a = self._arrays.get(file)
        if a is None:
            try:
                a = np.load(self.dir / file, mmap_mode="r", allow_pickle=False)
            except (OSError, ValueError) as e:
                raise DatasetError(f"{self.dir / file}: unreadable feature array ({e}); rebuild with "
                                   f"`metricnet-data features {self.root}`") from None
            want = (320, *self.spec.grid())
            if a.dtype != np.float16 or a.ndim != 4 or tuple(a.shape[1:]) != want:
                raise DatasetError(f"{self.dir / file}: a {a.dtype} array of shape {a.shape}, this cache holds "
                                   f"float16 (frames, {want[0]}, {want[1]}, {want[2]}); rebuild it with `metricnet-data "
                                   f"features {self.root} --force`")
            self._arrays[file] = a
        return a

    def has(self, traj_id: str) -> bool:
        return traj_id in self._where

    def frames(self, traj_id: str, frames: Iterable[int]) -> np.ndarray:
        if traj_id not in self._where:
            raise DatasetError(f"{self.dir}: trajectory {traj_id} is not cached; rebuild with `metricnet-data "
                               f"features {self.root}`")
        file, row, count = self._where[traj_id]
        rel = np.asarray(list(frames), dtype=np.int64)
        arr = self._array(file)
        if rel.size and (rel.min() < 0 or rel.max() >= count or row + count > len(arr)):
            raise DatasetError(f"{self.dir / file}: frames {rel.min()}..{rel.max()} of trajectory {traj_id} are not "
                               f"in its {count} cached rows (array of {len(arr)}); rebuild with `metricnet-data "
                               f"features {self.root} --force`")
        return np.asarray(arr[rel + row])

    def __getstate__(self):
        st = self.__dict__.copy()
        st["_arrays"] = {}  # every worker maps the files itself
        return st


def verify_caches(root: str | Path) -> list[str]:
    """Problems of every feature cache of the dataset ``root`` (missing, truncated or modified files)."""
    problems = []
    base = Path(root) / "features"
    if not base.is_dir():
        return problems
    for d in sorted(p for p in base.iterdir() if p.is_dir()):
        spec_path = d / "spec.json"
        try:
            spec = FeatureSpec.from_dict(json.loads(spec_path.read_text()))
        except (OSError, ValueError, TypeError) as e:
            problems.append(f"{spec_path}: unreadable feature-cache spec ({type(e).__name__})")
            continue
        if spec.key != d.name:
            problems.append(f"{d}: the folder name does not match its spec's key {spec.key} (spec edited?)")
        try:
            shard_sha = {Path(sh["file"]).stem: sh.get("sha256") for sh in _manifest(Path(root)).get("shards", [])}
        except DatasetError:
            shard_sha = {}
        for rec_path in sorted(d.glob("part-*.json")):
            try:
                rec = json.loads(rec_path.read_text())
                f = d / Path(str(rec["file"])).name
                if f.name != rec["file"]:
                    raise ValueError("a path, not a file name")
            except (OSError, ValueError, KeyError, TypeError) as e:
                problems.append(f"{rec_path}: unreadable record ({type(e).__name__}: {e}); rerun `metricnet-data "
                                f"features {root} --force`")
                continue
            if rec.get("shard_sha256") != shard_sha.get(rec_path.stem):
                problems.append(f"{rec_path}: made from other bytes than shard {rec_path.stem}.h5 holds now (stale); "
                                f"rerun `metricnet-data features {root} --force`")
                continue
            if not f.is_file():
                problems.append(f"{f}: missing (listed in {rec_path.name})")
            elif f.stat().st_size != rec.get("bytes"):
                problems.append(f"{f}: {f.stat().st_size} bytes, its record says {rec.get('bytes')}")
            elif _sha256(f) != rec.get("sha256"):
                problems.append(f"{f}: sha256 differs from its record (corrupted or modified)")
    return problems
