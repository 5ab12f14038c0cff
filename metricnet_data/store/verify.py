"""Check a dataset thoroughly: hashes, schema, every image decodes, finite poses, segments inside trajectories."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np
import pandas as pd

from .layout import DatasetLayout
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


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for b in iter(lambda: f.read(1 << 22), b""):
            h.update(b)
    return h.hexdigest()


def verify_dataset(root: str | Path, decode_images: bool = True, max_problems: int = 200) -> VerifyReport:
    layout = DatasetLayout(Path(root))
    rep = VerifyReport(layout.root)
    if not layout.manifest.exists():
        rep.add(f"{layout.manifest}: missing (the dataset is incomplete; rerun the command that writes it)")
        return rep
    try:
        manifest = json.loads(layout.manifest.read_text())
    except json.JSONDecodeError as e:
        rep.add(f"{layout.manifest}: not valid JSON ({e})")
        return rep
    if manifest.get("format_version") != 1:
        rep.add(f"{layout.manifest}: format_version {manifest.get('format_version')!r}, expected 1")
    # index files
    for key, path in (("segments", layout.segments), ("trajectories", layout.trajectories)):
        want = manifest.get("index", {}).get(key, {}).get("sha256")
        if not path.exists():
            rep.add(f"{path}: missing")
        elif want and _sha256(path) != want:
            rep.add(f"{path}: sha256 differs from the manifest (modified after writing)")
    lengths: dict[tuple[str, str], int] = {}
    images_checked = frames = 0
    for sh in manifest.get("shards", []):
        p = layout.shards_dir / sh["file"]
        if not p.exists():
            rep.add(f"{p}: missing (listed in the manifest)")
            continue
        if p.stat().st_size != sh["bytes"]:
            rep.add(f"{p}: {p.stat().st_size} bytes, the manifest says {sh['bytes']} (truncated or modified)")
        if _sha256(p) != sh["sha256"]:
            rep.add(f"{p}: sha256 differs from the manifest (corrupted or modified)")
        try:
            f = h5py.File(p, "r")
        except OSError as e:
            rep.add(f"{p}: cannot be opened as HDF5 ({e})")
            continue
        with f:
            if "trajectories" not in f:
                rep.add(f"{p}: no 'trajectories' group")
                continue
            n_traj = 0
            for tid, g in f["trajectories"].items():
                n_traj += 1
                where = f"{p.name}:{tid}"
                try:
                    missing = [k for k in ("images", "position", "yaw", "time") if k not in g]
                    if missing:
                        rep.add(f"{where}: missing arrays {missing}")
                        continue
                    pos, yaw, tim = g["position"][()], g["yaw"][()], g["time"][()]
                    n = len(pos)
                    lengths[(sh["file"], tid)] = n
                    frames += n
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
                    if decode_images:
                        import cv2

                        imgs = g["images"]
                        for i in range(n):
                            buf = imgs[i]
                            if buf.size == 0 or cv2.imdecode(buf, cv2.IMREAD_REDUCED_COLOR_8) is None:
                                rep.add(f"{where}: frame {i} does not decode as an image")
                                break
                            images_checked += 1
                except (OSError, KeyError, ValueError) as e:
                    rep.add(f"{where}: unreadable ({e})")
                if len(rep.problems) >= max_problems:
                    rep.add("too many problems; stopping")
                    return rep
            if n_traj != sh.get("trajectories"):
                rep.add(f"{p}: {n_traj} trajectories, the manifest says {sh.get('trajectories')}")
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
    from ..training.features import verify_caches  # frozen-encoder feature caches beside the shards

    for problem in verify_caches(layout.root):
        rep.add(problem)
    rep.checked = {"shards": len(manifest.get("shards", [])), "trajectories": len(lengths), "frames": frames,
                   "images_decoded": images_checked}
    return rep
