"""The frozen-encoder feature cache on disk: its ``FeatureSpec`` (what a cached feature is a function of, and the
key naming its folder ``DATASET/features/<key>/``), read-only access (``FeatureStore``) and ``verify_caches``
(what ``metricnet-data verify`` checks). ``training.features`` builds the caches; see its docstring for the
layout and the guarantees."""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Iterable

import numpy as np

from .layout import DatasetError, DatasetLayout, check_file_hash, file_sha256, read_manifest_checked


FEATURE_VERSION = 1


# the cacheable Lite0 layers: name -> (MBConv blocks run, channels, stride). "trunk" is every block (the input
# of Lite0's head); "stride16" stops after stage 5 (block 10): 112 channels at 1/16, a 4x finer grid (8x6 cells
# at 128x96 instead of 4x3), which the policies need to see where things are (docs/experiments.md); "stage6" stops
# after stage 6 (block 14): 192 channels at 1/32, the input of Lite0's last block (a MetricNet that fine-tunes it)
LAYERS = {"trunk": (16, 320, 32), "stride16": (11, 112, 16), "stage6": (15, 192, 32)}


def layer_info(layer: str) -> tuple[int, int, int]:
    """(blocks, channels, stride) of a feature layer name; ValueError names the choices."""
    if not isinstance(layer, str) or layer not in LAYERS:
        raise ValueError(f"feature layer {layer!r}: use one of {', '.join(LAYERS)}")
    return LAYERS[layer]


def layer_grid(input_size, layer: str = "trunk") -> tuple[int, int]:
    """(h, w) cells of a layer's map for a (width, height) input (the stride's ceiling division)."""
    w, h = (int(v) for v in input_size)
    s = layer_info(layer)[2]
    return (h + s - 1) // s, (w + s - 1) // s


MAX_INPUT_WIDTH = 1024  # pixels; a feature input is 4:3 with both sides multiples of 32 (FeatureSpec.check)


def check_input_size(size) -> tuple[int, int]:
    """(width, height) of a feature input, or ValueError: two whole numbers, 4:3 (the frames' crop), both multiples
    of 32 (Lite0's padding is fixed for them), at most MAX_INPUT_WIDTH wide. Every frame is resized to it, so a
    crafted size in a checkpoint or a recipe must not reach an allocation."""
    if isinstance(size, (str, bytes)) or not isinstance(size, (list, tuple)) or len(size) != 2 or not all(
            isinstance(v, int) and not isinstance(v, bool) for v in size):
        raise ValueError(f"feature input size {size!r}: two whole numbers (width, height), e.g. [128, 96]")
    w, h = int(size[0]), int(size[1])
    if w % 32 or h % 32 or w < 32 or h < 32 or w * 3 != h * 4 or w > MAX_INPUT_WIDTH:
        raise ValueError(f"feature input size {w}x{h}: must be 4:3 (the frames' crop), at most {MAX_INPUT_WIDTH} "
                         "wide, with both sides multiples of 32 (Lite0's padding is fixed for them): 128x96, 256x192, ...")
    return w, h


def check_feature_config(f) -> None:
    """A recipe's (or a checkpoint model section's) ``features`` block: ValueError unless its encoder, layer and
    input size are ones the cache can make."""
    if not isinstance(f, dict):
        raise ValueError(f"model.features must be a mapping, got {type(f).__name__}")
    if f.get("encoder", "lite0") != "lite0":
        raise ValueError(f"feature encoder {f.get('encoder')!r}: only lite0 is cached (models.encoders.frame_encoder)")
    layer_info(f.get("layer", "trunk"))
    check_input_size(f.get("input_size", [128, 96]))


MIRROR = "horizontal: the 4:3 crop flipped left-right before the resize"


@dataclass(frozen=True)
class FeatureSpec:
    """What a cached feature is a function of (besides the JPEG bytes)."""

    encoder: str = "lite0"
    weights_sha256: str = ""
    input_size: tuple[int, int] = (128, 96)  # (width, height) the 4:3 centre crop is resized to
    layer: str = "trunk"  # Lite0 stem + MBConv blocks: 320 channels at 1/32; "stride16": 112 at 1/16 (models.encoders.lite0)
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
        size = d.get("input_size", (128, 96))
        d["input_size"] = tuple(size) if isinstance(size, (list, tuple)) else size  # values checked by check()
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})

    @property
    def key(self) -> str:
        blob = json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]

    def mirrored(self) -> "FeatureSpec":
        """The spec of the same frames flipped left-right before encoding (the policies' mirror augmentation):
        another cache key, recorded in the preprocessing (absent from plain specs, so their keys do not change)."""
        return replace(self, preprocessing=dict(self.preprocessing, mirror=MIRROR))

    @property
    def is_mirrored(self) -> bool:
        return self.preprocessing.get("mirror") == MIRROR

    @property
    def channels(self) -> int:
        return layer_info(self.layer)[1]

    def grid(self) -> tuple[int, int]:
        """(h, w) of the feature map."""
        return layer_grid(self.input_size, self.layer)

    def check(self) -> "FeatureSpec":
        """Itself, or ValueError saying what is wrong: a known layer and encoder, an input size ``check_input_size``
        accepts (a spec read from a checkpoint sizes the frames every step encodes: a crafted 10^5-pixel side
        would exhaust memory), a sha256 digest, a preprocessing mapping of strings, a float dtype."""
        check_feature_config({"encoder": self.encoder, "layer": self.layer, "input_size": self.input_size})
        if not (isinstance(self.weights_sha256, str) and (self.weights_sha256 == "" or re.fullmatch(
                "[0-9a-f]{64}", self.weights_sha256))):
            raise ValueError(f"feature weights_sha256 {self.weights_sha256!r}: a sha256 hex digest")
        if not isinstance(self.preprocessing, dict) or not all(
                isinstance(k, str) and isinstance(v, str) for k, v in self.preprocessing.items()):
            raise ValueError("feature preprocessing: a mapping of names to descriptions")
        if self.dtype not in ("float16", "float32"):
            raise ValueError(f"feature dtype {self.dtype!r}: use float16 or float32")
        return self


def cache_dir(root: str | Path, spec: FeatureSpec) -> Path:
    """``<dataset>/features/<key>``: refused (``DatasetError``) when ``features/`` or the key folder is a link, so a
    cache is never read or written outside its dataset."""
    from ..core.untrusted import UntrustedInputError, safe_child

    try:
        return safe_child(Path("features") / spec.key, Path(root))
    except UntrustedInputError as e:
        raise DatasetError(f"{e}; remove the link and rebuild the cache with `metricnet-data features`") from None




def dataset_manifest(root: Path) -> dict:
    layout = DatasetLayout(root)
    if not layout.manifest.is_file():
        raise DatasetError(f"{root}: no manifest.json (an incomplete dataset cannot be cached; rerun the command "
                           "that writes it)")
    try:
        return read_manifest_checked(layout)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{layout.manifest}: unreadable ({e})") from e


def record_current(out: Path, sh: dict) -> bool:
    """Whether the shard ``sh`` (a manifest entry) has a cache record made from these very shard bytes."""
    rec = out / (Path(sh["file"]).stem + ".json")
    if not rec.is_file():
        return False
    try:
        from ..core.untrusted import json_file

        r = json_file(rec, out, what="feature cache record")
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



class FeatureStore:
    """Read-only access to one dataset's cache: ``frames(traj_id, frame_indices) -> float16 (n, C, h, w)``."""

    def __init__(self, root: str | Path, spec: FeatureSpec):
        self.root = Path(root)
        self.dir = cache_dir(root, spec)
        self.spec = spec
        self._arrays: dict[str, np.ndarray] = {}
        self._where: dict[str, tuple[str, int]] = {}
        if not (self.dir / "spec.json").is_file():
            w, h = spec.input_size
            opts = "".join([f" --layer {spec.layer}" if spec.layer != "trunk" else "",
                            f" --input-size {w}x{h}" if (w, h) != (128, 96) else "",
                            " --mirror" if spec.is_mirrored else ""])
            raise DatasetError(f"{self.root}: no {spec.encoder} feature cache {spec.key} (build it with "
                               f"`metricnet-data features {self.root}{opts}`, or let `train` build it)")
        manifest = dataset_manifest(self.root)
        for sh in manifest.get("shards", []):
            rec_path = self.dir / (Path(sh["file"]).stem + ".json")
            if not record_current(self.dir, sh):
                raise DatasetError(f"{rec_path}: missing or made from other shard bytes than {sh['file']} has now "
                                   f"(the dataset changed after caching); rebuild with `metricnet-data features "
                                   f"{self.root}`")
            try:
                from ..core.untrusted import json_file

                rec = json_file(rec_path, self.dir, what="feature cache record")
                file = Path(str(rec["file"])).name  # a bare file name inside the cache folder, never a path
                if file != rec["file"] or not file.endswith(".npy"):
                    raise ValueError(f"bad file name {rec['file']!r}")
                for tid, (row, count) in rec["trajectories"].items():
                    self._where[str(tid)] = (file, int(row), int(count))
                sha, size = rec.get("sha256"), rec.get("bytes")
            except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
                raise DatasetError(f"{rec_path}: not a valid feature-cache record ({e}); rebuild with "
                                   f"`metricnet-data features {self.root}`") from None
            # the bytes the record promises, hashed once per file (train reads the cache, so it checks it)
            check_file_hash(self.dir / file, sha, size, "feature cache",
                            f"rebuild it with `metricnet-data features {self.root} --force`")

    def _array(self, file: str) -> np.ndarray:
        a = self._arrays.get(file)
        if a is None:
            try:
                a = np.load(self.dir / file, mmap_mode="r", allow_pickle=False)
            except (OSError, ValueError) as e:
                raise DatasetError(f"{self.dir / file}: unreadable feature array ({e}); rebuild with "
                                   f"`metricnet-data features {self.root}`") from None
            want = (self.spec.channels, *self.spec.grid())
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
            shard_sha = {Path(sh["file"]).stem: sh.get("sha256") for sh in dataset_manifest(Path(root)).get("shards", [])}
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
            elif file_sha256(f) != rec.get("sha256"):
                problems.append(f"{f}: sha256 differs from its record (corrupted or modified)")
    return problems
