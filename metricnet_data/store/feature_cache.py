"""The frozen-encoder feature cache on disk: the folder ``DATASET/features/<key>/`` (``cache_key`` names it from
its spec), read-only access (``FeatureStore``) and ``verify_caches`` (what ``metricnet-data verify`` checks).

What a cached feature is a function of (``FeatureSpec``: encoder, weights, layer, input size, preprocessing) is
the encoder's concept and lives beside it, in ``models.encoders.frame_encoder``; this module only needs a spec's
``key``, and ``channels`` and ``grid()`` for the shape of its arrays. ``training.features`` builds the caches;
see its docstring for the layout and the guarantees. A dataset's caches are reached through
``store.dataset.Dataset.feature_store``."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Iterable

import numpy as np

from .layout import DatasetError, check_file_hash, file_sha256


def cache_key(spec: dict) -> str:
    """The folder name of the cache of a spec (its ``to_dict()``): the first 16 hex digits of the sha256 of its
    canonical JSON, so another encoder, weight file, input size or preprocessing is another cache."""
    blob = json.dumps(spec, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def cache_dir(root: str | Path, spec) -> Path:
    """``<dataset>/features/<key>``: refused (``DatasetError``) when ``features/`` or the key folder is a link, so a
    cache is never read or written outside its dataset."""
    from ..core.untrusted import UntrustedInputError, safe_child

    try:
        return safe_child(Path("features") / spec.key, Path(root))
    except UntrustedInputError as e:
        raise DatasetError(f"{e}; remove the link and rebuild the cache with `metricnet-data features`") from None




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

    def __init__(self, dataset, spec):
        """``dataset``: a ``store.dataset.Dataset``; ``spec``: a ``models.encoders.frame_encoder.FeatureSpec``."""
        self.root = Path(dataset.root)
        self.dir = cache_dir(self.root, spec)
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
        for sh in dataset.shards:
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


def verify_caches(dataset) -> list[str]:
    """Problems of every feature cache of ``dataset`` (a ``store.dataset.Dataset``): a folder name that is not
    its spec's key, records made from other shard bytes, missing, truncated or modified feature files."""
    problems = []
    root = dataset.root
    base = Path(root) / "features"
    if not base.is_dir():
        return problems
    shard_sha = {Path(sh["file"]).stem: sh.get("sha256") for sh in dataset.shards}
    for d in sorted(p for p in base.iterdir() if p.is_dir()):
        spec_path = d / "spec.json"
        try:
            spec = json.loads(spec_path.read_text())
            if not isinstance(spec, dict):
                raise TypeError(f"a JSON {type(spec).__name__}")
            spec.pop("key", None)  # the builder records the key beside the spec it is the digest of
            key = cache_key(spec)
        except (OSError, ValueError, TypeError) as e:
            problems.append(f"{spec_path}: unreadable feature-cache spec ({type(e).__name__})")
            continue
        if key != d.name:
            problems.append(f"{d}: the folder name does not match its spec's key {key} (spec edited?)")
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
