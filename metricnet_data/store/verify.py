"""Check a dataset thoroughly: hashes, schema, every image decodes, finite poses, segments inside trajectories."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pandas as pd

from .dataset import Dataset, open_dataset
from .layout import DatasetError, DatasetLayout, file_sha256
from .segments import SEGMENT_COLUMNS

REQUIRED_ATTRS = ("dataset", "source", "camera", "robot", "environment", "rate_hz")


@dataclass
class VerifyReport:
    root: Path
    problems: list[str] = field(default_factory=list)
    checked: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, msg: str) -> None:
        self.problems.append(msg)


def verify_dataset(root: str | Path, decode_images: bool = True, max_problems: int = 200) -> VerifyReport:
    layout = DatasetLayout(Path(root))
    rep = VerifyReport(layout.root)
    if not layout.root.exists():
        rep.add(f"{layout.root}: no such folder (check the path)")
        return rep
    if not layout.root.is_dir():
        rep.add(f"{layout.root}: a file, not a dataset folder")
        return rep
    if not layout.manifest.exists():
        rep.add(f"{layout.manifest}: missing (the dataset is incomplete; rerun the command that writes it)")
        return rep
    ds = read_dataset(layout.root, rep)
    if ds is None:
        return rep
    try:
        _verify(ds, rep, decode_images, max_problems)
    except _Stop:
        pass
    except Exception as e:  # noqa: BLE001 - a malformed manifest or index: reported, never a traceback
        rep.add(f"{layout.root}: could not be checked further ({type(e).__name__}: {' '.join(str(e).split())[:200]})")
    return rep


class _Stop(Exception):
    pass


def read_dataset(root: Path, rep: VerifyReport | None = None) -> Dataset | None:
    """The dataset if its manifest is usable (any format version: ``verify`` reports another one); else None,
    with every problem of the manifest added to ``rep``."""
    try:
        return open_dataset(root, any_version=True)
    except DatasetError as e:
        if rep is not None:
            for p in getattr(e, "problems", None) or [str(e)]:
                rep.add(p)
        return None


def _verify(ds: Dataset, rep: VerifyReport, decode_images: bool, max_problems: int) -> None:
    layout, manifest = ds.layout, ds.manifest
    if manifest.get("format_version") != 1:
        rep.add(f"{layout.manifest}: format_version {manifest.get('format_version')!r}, expected 1")
    # index files
    for key, path in (("segments", layout.segments), ("trajectories", layout.trajectories)):
        want = manifest.get("index", {}).get(key, {}).get("sha256")
        if not path.exists():
            rep.add(f"{path}: missing")
        elif want and file_sha256(path) != want:
            rep.add(f"{path}: sha256 differs from the manifest (modified after writing)")
    lengths: dict[tuple[str, str], int] = {}
    counts = {"images": 0, "frames": 0}
    listed = set(ds.shard_names)
    if layout.shards_dir.is_dir():
        for extra in sorted(x.name for x in layout.shards_dir.glob("part-*.h5")):
            if extra not in listed:
                rep.add(f"{layout.shards_dir / extra}: a shard the manifest does not list (left from another run, or "
                        f"added by hand); remove it or rebuild the dataset")
    for sh in ds.shards:
        try:
            _verify_shard(layout, sh, rep, decode_images, max_problems, lengths, counts)
        except _Stop:
            raise
        except Exception as e:  # noqa: BLE001 - corrupt HDF5 metadata raises anything; each is a problem
            rep.add(f"{layout.shards_dir / sh['file']}: damaged HDF5 structure ({type(e).__name__}: "
                    f"{' '.join(str(e).split())[:200]})")
    images_checked, frames = counts["images"], counts["frames"]
    try:
        _verify_segments(layout, manifest, rep, lengths)
    except Exception as e:  # noqa: BLE001
        rep.add(f"{layout.segments}: could not be checked ({type(e).__name__}: {' '.join(str(e).split())[:200]})")
    for problem in ds.feature_cache_problems():  # frozen-encoder feature caches beside the shards
        rep.add(problem)
    rep.checked = {"shards": len(manifest.get("shards", [])), "trajectories": len(lengths), "frames": frames,
                   "images_decoded": images_checked}


def _verify_shard(layout, sh, rep, decode_images, max_problems, lengths, counts) -> None:
    from ..core.jpeg import decodes

    if True:
        p = layout.shards_dir / sh["file"]
        if layout.shards_dir.is_symlink():
            rep.add(f"{layout.shards_dir}: a symbolic link; a dataset's shards are never read through a link")
            return
        if p.is_symlink() and not p.resolve().is_relative_to(layout.root.resolve()):
            rep.add(f"{p}: a link to {p.resolve()}, outside the dataset; not read")
            return
        if not p.exists():
            rep.add(f"{p}: missing (listed in the manifest)")
            return
        if p.stat().st_size != sh["bytes"]:
            rep.add(f"{p}: {p.stat().st_size} bytes, the manifest says {sh['bytes']} (truncated or modified)")
        if file_sha256(p) != sh["sha256"]:
            rep.add(f"{p}: sha256 differs from the manifest (corrupted or modified)")
        from ..core.untrusted import UntrustedInputError, h5_open, h5_read

        try:
            # a regular file, and nothing in it reaching other files: else nothing is read from it
            f = h5_open(p, self_contained=True)
        except UntrustedInputError as e:
            rep.add(f"{e} (a shard holds all its data inside itself)")
            return
        with f:
            if "trajectories" not in f or not isinstance(f["trajectories"], h5py.Group):
                rep.add(f"{p}: no 'trajectories' group")
                return
            n_traj = 0
            for tid, g in f["trajectories"].items():
                n_traj += 1
                where = f"{p.name}:{tid}"
                try:
                    missing = [k for k in ("images", "position", "yaw", "time") if k not in g]
                    if missing:
                        rep.add(f"{where}: missing arrays {missing}")
                        continue
                    pos, yaw, tim = (h5_read(g[k], where) for k in ("position", "yaw", "time"))
                    n = len(pos)
                    lengths[(sh["file"], tid)] = n
                    counts["frames"] += n
                    if pos.shape != (n, 2) or yaw.shape != (n,) or tim.shape != (n,) or g["images"].shape != (n,):
                        rep.add(f"{where}: inconsistent shapes position {pos.shape} yaw {yaw.shape} time {tim.shape} images {g['images'].shape}")
                    if not (np.isfinite(pos).all() and np.isfinite(yaw).all() and np.isfinite(tim).all()):
                        rep.add(f"{where}: non-finite position, yaw or time")
                    for a in REQUIRED_ATTRS:
                        if a not in g.attrs:
                            rep.add(f"{where}: missing attribute {a!r}")
                    try:
                        json.loads(g.attrs.get("camera", "{}"))
                    except (TypeError, json.JSONDecodeError):
                        rep.add(f"{where}: camera attribute is not JSON")
                    from ..core.jpeg import frame_size_problem

                    imgs = g["images"]
                    for i in (range(n) if decode_images else range(min(n, 1))):  # headers: cheap, always
                        why = frame_size_problem(np.asarray(imgs[i]).tobytes())
                        if why:
                            rep.add(f"{where}: frame {i}: {why}")
                            break
                    if decode_images:
                        for i in range(n):
                            buf = np.asarray(imgs[i])
                            if buf.size == 0 or not decodes(buf.tobytes()):
                                rep.add(f"{where}: frame {i} does not decode as an image")
                                break
                            counts["images"] += 1
                except Exception as e:  # noqa: BLE001 - corrupt metadata: TypeError, RuntimeError, KeyError, ...
                    rep.add(f"{where}: unreadable ({type(e).__name__}: {' '.join(str(e).split())[:200]})")
                if len(rep.problems) >= max_problems:
                    rep.add("too many problems; stopping")
                    raise _Stop
            if n_traj != sh.get("trajectories"):
                rep.add(f"{p}: {n_traj} trajectories, the manifest says {sh.get('trajectories')}")


def _verify_segments(layout, manifest, rep, lengths) -> None:
    # segments point inside their trajectories
    if layout.segments.exists():
        try:
            segs = pd.read_parquet(layout.segments)
        except Exception as e:  # noqa: BLE001 - any parquet failure is a problem to report
            rep.add(f"{layout.segments}: unreadable ({e})")
            segs = None
        if segs is not None:
            miss = [c for c in SEGMENT_COLUMNS if c not in segs.columns and c != "group"]  # group: since 0.2
            if miss:
                rep.add(f"{layout.segments}: missing columns {miss}")
            else:
                labels = manifest.get("labels", {})
                H, C = int(labels.get("horizon", 8)), int(labels.get("context", 4))
                n = segs.apply(lambda r: lengths.get((r["shard"], r["traj_id"]), -1), axis=1) if len(segs) else pd.Series(dtype=int)
                if len(segs):
                    unknown = segs[n < 0]
                    if len(unknown):
                        rep.add(f"{layout.segments}: {len(unknown)} segments name trajectories not in the shards "
                                f"(e.g. {unknown.iloc[0]['shard']}:{unknown.iloc[0]['traj_id']})")
                    known = n >= 0
                    lo = segs["t"] - (C - 1) * segs["stride"]
                    hi = segs["t"] + H * segs["stride"]
                    bad = known & ((lo < 0) | (hi >= n))
                    if bad.any():
                        r = segs[bad].iloc[0]
                        rep.add(f"{layout.segments}: {int(bad.sum())} segments reach outside their trajectory "
                                f"(e.g. {r['traj_id']} t={r['t']} stride={r['stride']})")
                    if not np.isfinite(segs["phi_gt"]).all() or (segs["phi_gt"] <= 0).any():
                        rep.add(f"{layout.segments}: non-finite or non-positive phi_gt")
                    if not set(segs["split"]).issubset({"train", "test"}):
                        rep.add(f"{layout.segments}: split values other than train/test")
                if len(segs) != manifest.get("totals", {}).get("segments"):
                    rep.add(f"{layout.segments}: {len(segs)} rows, the manifest says {manifest.get('totals', {}).get('segments')}")
