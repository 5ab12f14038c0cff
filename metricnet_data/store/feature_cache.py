"""The frozen-encoder feature cache on disk: its ``FeatureSpec`` (what a cached feature is a function of, and the
key naming its folder ``DATASET/features/<key>/``), read-only access (``FeatureStore``) and ``verify_caches``
(what ``metricnet-data verify`` checks). ``training.features`` builds the caches; see its docstring for the
layout and the guarantees."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from .layout import DatasetError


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


def cache_dir(root: str | Path, spec: FeatureSpec) -> Path:
    return Path(root) / "features" / spec.key


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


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
        for rec_path in sorted(self.dir.glob("part-*.json")):
            rec = json.loads(rec_path.read_text())
            for tid, (row, _count) in rec["trajectories"].items():
                self._where[tid] = (rec["file"], int(row))

    def _array(self, file: str) -> np.ndarray:
        a = self._arrays.get(file)
        if a is None:
            a = np.load(self.dir / file, mmap_mode="r", allow_pickle=False)
            self._arrays[file] = a
        return a

    def has(self, traj_id: str) -> bool:
        return traj_id in self._where

    def frames(self, traj_id: str, frames: Iterable[int]) -> np.ndarray:
        if traj_id not in self._where:
            raise DatasetError(f"{self.dir}: trajectory {traj_id} is not cached; rebuild with `metricnet-data "
                               f"features {self.root}`")
        file, row = self._where[traj_id]
        idx = np.asarray(list(frames), dtype=np.int64) + row
        return np.asarray(self._array(file)[idx])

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
        for rec_path in sorted(d.glob("part-*.json")):
            try:
                rec = json.loads(rec_path.read_text())
                f = d / rec["file"]
            except (OSError, ValueError, KeyError, TypeError) as e:
                problems.append(f"{rec_path}: unreadable record ({type(e).__name__})")
                continue
            if not f.is_file():
                problems.append(f"{f}: missing (listed in {rec_path.name})")
            elif f.stat().st_size != rec.get("bytes"):
                problems.append(f"{f}: {f.stat().st_size} bytes, its record says {rec.get('bytes')}")
            elif file_sha256(f) != rec.get("sha256"):
                problems.append(f"{f}: sha256 differs from its record (corrupted or modified)")
    return problems
