"""Write the GNM folder layout that the NoMaD / FlowNav / MetricNet training code reads.

``DEST/<dataset>/<traj>/{0..T-1}.jpg, traj_data.pkl`` and ``DEST/splits/<dataset>/{train,test}/traj_names.txt``.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np

from ..progress import bar
from .layout import DatasetError, DatasetLayout, atomic_write_bytes, check_shard
from .segments import LabelConfig, trajectory_split
import pandas as pd
from .shard_reader import open_shard, read_poses


def _safe_component(name: str, what: str) -> str:
    from .layout import check_name

    try:
        return check_name(name, what)
    except ValueError as e:
        raise DatasetError(f"{e}; refusing to write outside DEST") from None


def _inside(path: Path, dest: Path) -> Path:
    rp = path.resolve()
    if rp != dest and dest not in rp.parents:
        raise DatasetError(f"{path}: would be written outside DEST {dest}; refused")
    return path


def _cut(tp) -> int:
    """Frames kept: up to (not including) the first frame that may not be a target (RECON: the first collision)."""
    if tp.target_ok is None or tp.target_ok.all():
        return tp.num_frames
    return int(np.flatnonzero(~tp.target_ok)[0])


def _is_traj_folder(p: Path) -> bool:
    return p.is_dir() and not p.is_symlink() and all(
        c.is_file() and (c.name == "traj_data.pkl" or (c.suffix == ".jpg" and c.stem.isdigit())) for c in p.iterdir())


def export_gnm(root: str | Path, dest: str | Path, force: bool = False) -> dict:
    """Export a dataset in the GNM layout. Each trajectory is cut at its first collision (frames from the first
    frame that may not be a segment target on are left out: peer loaders have no collision flag). With ``force``,
    files of an earlier export that this one does not rewrite (extra frames, trajectories, split lists) are removed.
    Writes ``DEST/data_config.yaml`` with each dataset's measured ``metric_waypoint_spacing``."""
    import shutil

    from .verify import read_manifest

    layout = DatasetLayout(Path(root))
    dest = Path(dest)
    if not layout.manifest.exists():
        raise DatasetError(f"{layout.manifest}: missing; only complete datasets can be exported")
    rep_problems: list = []

    class _R:
        def add(self, m):
            rep_problems.append(m)

    manifest = read_manifest(layout, _R())
    if manifest is None:
        raise DatasetError("; ".join(rep_problems))
    if dest.exists() and not dest.is_dir():
        raise DatasetError(f"{dest} is an existing file, not a folder; choose a folder for DEST")
    if dest.exists() and any(dest.iterdir()) and not force:
        raise DatasetError(f"{dest} is not empty; pass --force to write into it")
    src_root = layout.root.resolve()
    if dest.resolve() == src_root or src_root in dest.resolve().parents or dest.resolve() in src_root.parents:
        raise DatasetError(f"DEST {dest} is the dataset {root}, lies inside it or holds it; export to a folder "
                           f"outside the dataset")
    dest.mkdir(parents=True, exist_ok=True)
    dest = dest.resolve()
    labels = LabelConfig.from_dict(manifest.get("labels"))
    splits: dict[str, dict[str, list[str]]] = {}
    split_of = None  # the dataset's own per-group split (trajectories.parquet), so the export keeps it exactly
    if layout.trajectories.is_file():
        table = pd.read_parquet(layout.trajectories)
        if "split" in table.columns:
            split_of = dict(zip(table["traj_id"].astype(str), table["split"].astype(str)))
    steps: dict[str, list[float]] = {}
    n_traj = n_frames = n_cut = 0
    with bar("export gnm", total=manifest["totals"]["trajectories"]) as b:
        for sh in manifest["shards"]:
            path = check_shard(layout, sh)  # never export damaged bytes: the manifest's sha256, once per file
            poses = {tp.traj_id: tp for tp in read_poses(path, sh["file"])}
            with open_shard(path) as f:
                for tid, tp in poses.items():
                    ds = _safe_component(str(tp.attrs.get("dataset", manifest["name"])), "dataset name")
                    _safe_component(tid, "trajectory name")
                    tdir = _inside(dest / ds / tid, dest)
                    if tdir.is_symlink():
                        raise DatasetError(f"{tdir}: a symbolic link inside DEST; refused")
                    keep = _cut(tp)
                    if keep < 2:
                        n_cut += 1
                        b.advance()
                        continue  # a collision at once: nothing a peer loader could use
                    n_cut += keep < tp.num_frames
                    tdir.mkdir(parents=True, exist_ok=True)
                    images = f["trajectories"][tid]["images"]
                    for i in range(keep):
                        fp = tdir / f"{i}.jpg"
                        # never write through a link left in DEST, symbolic or hard: a new file each time
                        fp.unlink(missing_ok=True)
                        fp.write_bytes(images[i].tobytes())
                    if force:  # frames of an earlier, longer export
                        for old in tdir.glob("*.jpg"):
                            if old.stem.isdigit() and int(old.stem) >= keep:
                                old.unlink()
                    data = {"position": tp.position[:keep].astype(np.float64), "yaw": tp.yaw[:keep].astype(np.float64)}
                    atomic_write_bytes(tdir / "traj_data.pkl", pickle.dumps(data, protocol=4))
                    splits.setdefault(ds, {"train": [], "test": []})[
                        split_of[tid] if split_of and tid in split_of else trajectory_split(tp, labels)].append(tid)
                    steps.setdefault(ds, []).extend(np.linalg.norm(np.diff(tp.position[:keep], axis=0), axis=1))
                    n_traj += 1
                    n_frames += keep
                    b.advance()
    stale = 0
    if force:  # trajectories of an earlier export of the same datasets
        for ds, parts in splits.items():
            mine = {t for names in parts.values() for t in names}
            for p in sorted((dest / ds).iterdir()):
                if p.name not in mine and _is_traj_folder(p):
                    shutil.rmtree(p)
                    stale += 1
    for ds, parts in splits.items():
        for split, names in parts.items():
            p = _inside(dest / "splits" / ds / split / "traj_names.txt", dest)
            atomic_write_bytes(p, ("".join(f"{n}\n" for n in sorted(names))).encode())
    spacing = {ds: round(float(np.mean(v)), 6) for ds, v in sorted(steps.items()) if len(v)}
    entry = "".join(f"{ds}:\n  metric_waypoint_spacing: {sp}\n" for ds, sp in spacing.items())
    atomic_write_bytes(dest / "data_config.yaml", ("# measured mean step between exported frames (m); merge into the "
                                                   "peer code's data/data_config.yaml\n" + entry).encode())
    return {"trajectories": n_traj, "frames": n_frames, "datasets": sorted(splits), "cut_at_collision": n_cut,
            "stale_removed": stale, "metric_waypoint_spacing": spacing, "data_config": entry}
