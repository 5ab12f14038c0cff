"""Write the GNM folder layout that the NoMaD / FlowNav / MetricNet training code reads.

``DEST/<dataset>/<traj>/{0..T-1}.jpg, traj_data.pkl`` and ``DEST/splits/<dataset>/{train,test}/traj_names.txt``.
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import h5py
import numpy as np

from ..progress import bar
from .layout import DatasetError, DatasetLayout, atomic_write_bytes
from .segments import LabelConfig, trajectory_split
import pandas as pd
from .shard_reader import read_poses


def export_gnm(root: str | Path, dest: str | Path, force: bool = False) -> dict:
    layout = DatasetLayout(Path(root))
    dest = Path(dest)
    if not layout.manifest.exists():
        raise DatasetError(f"{layout.manifest}: missing; only complete datasets can be exported")
    manifest = json.loads(layout.manifest.read_text())
    if dest.exists() and any(dest.iterdir()) and not force:
        raise DatasetError(f"{dest} is not empty; pass --force to write into it")
    labels = LabelConfig.from_dict(manifest.get("labels"))
    splits: dict[str, dict[str, list[str]]] = {}
    split_of = None  # the dataset's own per-group split (trajectories.parquet), so the export keeps it exactly
    if layout.trajectories.is_file():
        table = pd.read_parquet(layout.trajectories)
        if "split" in table.columns:
            split_of = dict(zip(table["traj_id"].astype(str), table["split"].astype(str)))
    n_traj = n_frames = 0
    with bar("export gnm", total=manifest["totals"]["trajectories"]) as b:
        for sh in manifest["shards"]:
            path = layout.shards_dir / sh["file"]
            poses = {tp.traj_id: tp for tp in read_poses(path, sh["file"])}
            with h5py.File(path, "r") as f:
                for tid, tp in poses.items():
                    ds = tp.attrs.get("dataset", manifest["name"])
                    tdir = dest / ds / tid
                    tdir.mkdir(parents=True, exist_ok=True)
                    images = f["trajectories"][tid]["images"]
                    for i in range(tp.num_frames):
                        (tdir / f"{i}.jpg").write_bytes(images[i].tobytes())
                    data = {"position": tp.position.astype(np.float64), "yaw": tp.yaw.astype(np.float64)}
                    atomic_write_bytes(tdir / "traj_data.pkl", pickle.dumps(data, protocol=4))
                    splits.setdefault(ds, {"train": [], "test": []})[
                        split_of[tid] if split_of and tid in split_of else trajectory_split(tp, labels)].append(tid)
                    n_traj += 1
                    n_frames += tp.num_frames
                    b.advance()
    for ds, parts in splits.items():
        for split, names in parts.items():
            p = dest / "splits" / ds / split / "traj_names.txt"
            atomic_write_bytes(p, ("".join(f"{n}\n" for n in sorted(names))).encode())
    return {"trajectories": n_traj, "frames": n_frames, "datasets": sorted(splits)}
