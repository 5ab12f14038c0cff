"""One dataset on disk as one object: ``open_dataset(root) -> Dataset``.

Every reader of a format-v1 dataset (training, evaluation, feature caches, reports, verify, export, summary)
opens it here, so the answers below have one home:

* the manifest: read as untrusted input (a regular file inside the dataset, bounded, strict JSON) and checked
  (``layout.manifest_problems``); a problem raises ``DatasetError`` naming the file and the reason;
* the shard list: the manifest's ``shards`` entries, never what happens to lie in ``shards/`` (a leftover shard of
  another run, which ``verify`` flags, is never read); a shard path is made only for a listed name;
* poses and frames by trajectory: ``poses`` (``shard_reader.read_poses`` of listed shards) and ``reader``
  (``shard_reader.ShardReader``);
* the segment and trajectory tables, with their sha256 checked against the manifest's index;
* the content digest (the shards' digests: the same data whatever its split, labels or folder) and the split
  groups (scenes or recordings on each side);
* the frozen-encoder feature caches beside the shards (``feature_cache``).
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pandas as pd

from .. import FORMAT_VERSION
from .feature_cache import FeatureStore, verify_caches
from .layout import DatasetError, DatasetLayout, check_shard, file_sha256, read_manifest_checked
from .shard_reader import ShardReader, TrajectoryPoses, read_poses


def open_dataset(root: str | Path, *, any_version: bool = False, incomplete: str | None = None) -> "Dataset":
    """The complete dataset at ``root``, its manifest read and checked.

    ``DatasetError`` naming the folder or the file and the reason: no such folder, no manifest (``incomplete``
    replaces the default advice on finishing the dataset), an unreadable or malformed manifest (every problem is
    in the error's ``problems``), and, unless ``any_version``, another format version than this tool reads."""
    layout = DatasetLayout(Path(root))
    if not layout.root.is_dir():
        raise DatasetError(f"{root}: no such dataset folder")
    if not layout.manifest.is_file() and not layout.manifest.is_symlink():
        advice = incomplete or ("rerun the ingest/synth command that writes it (it resumes), then check it with "
                                f"`metricnet-data verify {root}`")
        raise DatasetError(f"{root}: no manifest.json, so this dataset is incomplete (its writer was interrupted or "
                           f"is still running) or is not a metricnet-data dataset; {advice}")
    manifest = read_manifest_checked(layout)
    if not any_version and manifest.get("format_version") != FORMAT_VERSION:
        raise DatasetError(f"{layout.manifest}: format version {manifest.get('format_version')!r}, this tool "
                           f"reads {FORMAT_VERSION}; convert it again with this version")
    return Dataset(layout, manifest)


class Dataset:
    """A complete dataset: its checked manifest and access to what the manifest lists (see the module text)."""

    def __init__(self, layout: DatasetLayout, manifest: dict):
        self.layout = layout
        self.manifest = manifest
        self._listed = {sh["file"]: sh for sh in manifest.get("shards", [])}

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, {len(self._listed)} shards)"

    # ---- the manifest -----------------------------------------------------------------------------------
    @property
    def root(self) -> Path:
        return self.layout.root

    @property
    def name(self):
        return self.manifest.get("name")

    @property
    def labels(self) -> dict:
        return self.manifest.get("labels") or {}

    @property
    def config(self) -> dict:
        return self.manifest.get("config") or {}

    @property
    def manifest_sha256(self) -> str:
        """The sha256 of the manifest file's bytes (what a checkpoint records to recognise this very dataset)."""
        return file_sha256(self.layout.manifest)

    @property
    def content_digest(self) -> str:
        """sha256 over the shards' digests: the same data whatever its split, labels or folder."""
        shas = sorted(str(sh.get("sha256")) for sh in self.manifest.get("shards", []))
        return hashlib.sha256("\n".join(shas).encode()).hexdigest()

    def split_groups(self, side: str | None = None) -> list[str]:
        """The groups (scenes, recordings) on one side of the split (both sides when ``side`` is None)."""
        out = set()
        for per_source in ((self.manifest.get("split") or {}).get("groups") or {}).values():
            if isinstance(per_source, dict):
                for k, names in per_source.items():
                    if (side is None or k == side) and isinstance(names, list):
                        out.update(str(n) for n in names)
        return sorted(out)

    # ---- shards -----------------------------------------------------------------------------------------
    @property
    def shards(self) -> list[dict]:
        """The manifest's shard entries (``file``, ``sha256``, ``bytes``, ``trajectories``, ...), in its order."""
        return list(self._listed.values())

    @property
    def shard_names(self) -> list[str]:
        return list(self._listed)

    def shard(self, name: str) -> dict:
        """The manifest's entry of shard ``name``; ``DatasetError`` when the manifest does not list it."""
        sh = self._listed.get(name)
        if sh is None:
            raise DatasetError(f"{self.layout.manifest}: lists no shard {str(name)[:80]!r}; run "
                               f"`metricnet-data verify {self.root}`")
        return sh

    def shard_path(self, name: str) -> Path:
        """Where the listed shard ``name`` lies (``DatasetError`` for a name the manifest does not list)."""
        return self.layout.shards_dir / self.shard(name)["file"]

    def checked_shard_path(self, name: str) -> Path:
        """``shard_path`` after the file was found to hold the bytes the manifest lists (hashed once per file)."""
        return check_shard(self.layout, self.shard(name))

    def poses(self, name: str, checked: bool = False) -> list[TrajectoryPoses]:
        """Every trajectory's poses in the listed shard ``name`` (``checked``: its bytes hashed first)."""
        path = self.checked_shard_path(name) if checked else self.shard_path(name)
        return read_poses(path, name)

    def all_poses(self, checked: bool = False) -> list[TrajectoryPoses]:
        """The poses of every listed shard, in the manifest's order."""
        return [tp for name in self._listed for tp in self.poses(name, checked)]

    def reader(self, **kw) -> ShardReader:
        """Random access to the frames of the listed shards (``ShardReader`` options as keywords)."""
        return ShardReader(self.root, **kw)

    # ---- index tables -----------------------------------------------------------------------------------
    @property
    def has_trajectories(self) -> bool:
        """Whether the trajectory table exists (datasets of every version since 0.1 have one)."""
        return self.layout.trajectories.is_file()

    def _table(self, path: Path, columns) -> pd.DataFrame:
        if not path.is_file():
            raise DatasetError(f"{path}: missing although the manifest exists; run `metricnet-data index "
                               f"{self.root}` to rebuild it")
        return pd.read_parquet(path, columns=columns)

    def segments(self, columns: list[str] | None = None) -> pd.DataFrame:
        """``segments.parquet`` (``check_index`` compares its sha256 with the manifest's)."""
        return self._table(self.layout.segments, columns)

    def trajectories(self, columns: list[str] | None = None) -> pd.DataFrame:
        """``trajectories.parquet`` (``check_index`` compares its sha256 with the manifest's)."""
        return self._table(self.layout.trajectories, columns)

    def check_index(self) -> None:
        """``DatasetError`` when the segment table is missing, or an index table differs from the manifest's sha256."""
        if not self.layout.segments.is_file():
            raise DatasetError(f"{self.layout.segments}: missing although the manifest exists; run `metricnet-data "
                               f"index {self.root}` to rebuild it")
        for key, path in (("segments", self.layout.segments), ("trajectories", self.layout.trajectories)):
            want = ((self.manifest.get("index") or {}).get(key) or {}).get("sha256")
            if want and path.is_file() and file_sha256(path) != want:
                raise DatasetError(f"{path}: its sha256 differs from the one in the manifest (changed after the "
                                   f"dataset was written); rebuild it with `metricnet-data index {self.root}` or "
                                   f"convert the dataset again, then `metricnet-data verify {self.root}`")

    # ---- feature caches ---------------------------------------------------------------------------------
    def feature_store(self, spec) -> FeatureStore:
        """Read-only access to the cache of ``spec`` (a ``models.encoders.frame_encoder.FeatureSpec``)."""
        return FeatureStore(self, spec)

    def feature_cache_problems(self) -> list[str]:
        """What is wrong with the feature caches beside the shards (``metricnet-data verify`` reports them)."""
        return verify_caches(self)
