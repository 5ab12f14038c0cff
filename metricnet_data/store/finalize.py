"""Finish a dataset: segment index, trajectory table, manifest (written last, atomically)."""

from __future__ import annotations

import io
import json
import os
import time
from pathlib import Path

import pandas as pd

from .. import FORMAT_VERSION, __version__
from .layout import DatasetError, DatasetLayout, atomic_write_bytes, atomic_write_json
from .segments import LabelConfig, build_segments, group_of, label_statistics, split_map
from .shard_reader import read_poses


def parquet_bytes(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    df.to_parquet(buf, index=False, engine="pyarrow", compression="zstd")
    return buf.getvalue()


def _created() -> str:
    epoch = os.environ.get("SOURCE_DATE_EPOCH")
    t = float(epoch) if epoch else time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def load_records(layout: DatasetLayout) -> list[dict]:
    if not layout.plan.exists():
        raise DatasetError(f"{layout.root}: no plan.json; this folder was not written by metricnet-data")
    plan = json.loads(layout.plan.read_text())
    out = []
    for i in range(len(plan["units"])):
        p = layout.shard_record(i)
        if not p.exists():
            raise DatasetError(f"{layout.root}: unit {i} is not converted yet ({p.name} missing); rerun the command")
        out.append(json.loads(p.read_text()))
    return out


def all_poses(layout: DatasetLayout, records: list[dict]):
    poses = []
    for r in records:
        if r.get("shard"):
            poses.extend(read_poses(layout.shards_dir / r["shard"]["file"], r["shard"]["file"]))
    return poses


def write_index(layout: DatasetLayout, poses, labels: LabelConfig):
    segs, sstats = build_segments(poses, labels)
    atomic_write_bytes(layout.segments, parquet_bytes(segs))
    return segs, sstats


def write_trajectory_table(layout: DatasetLayout, records: list[dict], poses, labels: LabelConfig) -> None:
    trajs = pd.DataFrame([t for r in records for t in r["trajectories"]])
    if len(trajs):
        split_of = split_map(poses, labels)
        trajs["split"] = trajs["traj_id"].map(split_of)
        trajs["group"] = trajs["traj_id"].map({tp.traj_id: group_of(tp) for tp in poses})
        trajs = trajs.sort_values(["dataset", "traj_id"], kind="stable").reset_index(drop=True)
    atomic_write_bytes(layout.trajectories, parquet_bytes(trajs))


def pose_warnings(poses) -> list[tuple[str, str]]:
    """(source, warning) of the warnings readers recorded on trajectories (e.g. most steps backwards), one per
    source, sorted."""
    out: dict[str, str] = {}
    for tp in poses:
        w = tp.attrs.get("warning")
        if w:
            out.setdefault(str(tp.attrs.get("source", tp.traj_id)), str(w))
    return sorted(out.items())


def finalize_dataset(layout: DatasetLayout, name: str, cfg: dict, input_root: str = "",
                     warnings: list | None = None) -> dict:
    """Segments, trajectory table and manifest of a dataset whose units are all done; its manifest. ``warnings``
    (a list) receives :func:`pose_warnings` of the trajectories read for it (no second read of the shards)."""
    records = load_records(layout)
    labels = LabelConfig.from_dict(cfg.get("labels"))
    poses = all_poses(layout, records)
    if warnings is not None:
        warnings.extend(pose_warnings(poses))
    segs, sstats = write_index(layout, poses, labels)
    write_trajectory_table(layout, records, poses, labels)
    manifest = make_manifest(layout, name, cfg, records, segs, sstats, poses, labels, input_root)
    atomic_write_json(layout.manifest, manifest)
    return manifest


def make_manifest(layout, name, cfg, records, segs, sstats, poses, labels, input_root="") -> dict:
    import hashlib

    sources = [s for r in records for s in r["sources"]]
    shards = [r["shard"] for r in records if r.get("shard")]
    frames = sum(s["frames"] for s in shards)
    seg_sha = hashlib.sha256(layout.segments.read_bytes()).hexdigest()
    traj_sha = hashlib.sha256(layout.trajectories.read_bytes()).hexdigest()
    per_split = segs.groupby("split").size().to_dict() if len(segs) else {}
    return {
        "format_version": FORMAT_VERSION,
        "tool_version": __version__,
        "name": name,
        "created": _created(),
        "input_root": input_root,
        "config": cfg,
        "labels": labels.to_dict(),
        "sources": sources,
        "shards": shards,
        "index": {"segments": {"file": layout.segments.name, "sha256": seg_sha},
                  "trajectories": {"file": layout.trajectories.name, "sha256": traj_sha}},
        "totals": {
            "sources": len(sources),
            "sources_ok": sum(1 for s in sources if s["status"] == "ok"),
            "sources_rejected": sum(1 for s in sources if s["status"] != "ok"),
            "shards": len(shards),
            "trajectories": len(poses),
            "frames": frames,
            "segments": int(len(segs)),
            "segments_per_split": {k: int(v) for k, v in sorted(per_split.items())},
            "excluded_stationary": sstats.excluded_stationary,
            "excluded_after_collision": sstats.excluded_target,
        },
        "label_stats": label_statistics(segs, poses, labels),
        "split": {"rule": labels.to_dict()["split_rule"], "seed": labels.seed, "test_fraction": labels.test_fraction,
                  "fixed_by_source": any(tp.attrs.get("split") in ("train", "test") for tp in poses),
                  "groups": _split_groups(segs)},
    }


def _split_groups(segs: pd.DataFrame) -> dict:
    """{dataset: {"train": [groups], "test": [groups]}}: which scenes / recordings each side holds."""
    out: dict = {}
    if not len(segs):
        return out
    for (ds, split), part in segs.groupby(["dataset", "split"], sort=True):
        out.setdefault(str(ds), {"train": [], "test": []})[str(split)] = sorted(map(str, part["group"].unique()))
    return out


def reindex(root: str | Path, labels: dict) -> dict:
    """Rebuild segments.parquet (and the manifest's label parts) with other labelling parameters."""
    from .layout import FolderLock

    from .dataset import open_dataset

    layout = DatasetLayout(Path(root))
    manifest = open_dataset(root, any_version=True).manifest
    with FolderLock(layout.lock()):
        cfg = dict(manifest["config"])
        cfg["labels"] = {**cfg.get("labels", {}), **labels}
        records = load_records(layout)
        lab = LabelConfig.from_dict(cfg["labels"])
        poses = all_poses(layout, records)
        segs, sstats = write_index(layout, poses, lab)
        write_trajectory_table(layout, records, poses, lab)
        new = make_manifest(layout, manifest["name"], cfg, records, segs, sstats, poses, lab, manifest.get("input_root", ""))
        atomic_write_json(layout.manifest, new)
    return new


def merge_slices(out: str | Path, parts: list[str | Path], link: bool = True) -> dict:
    """Combine dataset slices written on different machines (same plan, disjoint units) into ``out``.

    With ``parts`` empty, ``out`` itself holds every unit (slices written to one shared folder) and is finalized.
    """
    import shutil

    from .layout import FolderLock

    layout = DatasetLayout(Path(out))
    plans = []
    for part in parts:
        pl = DatasetLayout(Path(part))
        if not pl.plan.exists():
            raise DatasetError(f"{pl.root}: no plan.json; not a metricnet-data dataset slice")
        plans.append((pl, json.loads(pl.plan.read_text())))
    if plans:
        ref = plans[0][1]
        for pl, p in plans[1:]:
            if any(p.get(k) != ref.get(k) for k in ("config_hash", "name", "units")):
                raise DatasetError(f"{pl.root}: built from other sources or another configuration than {plans[0][0].root}")
        if layout.plan.exists():
            mine = json.loads(layout.plan.read_text())
            if any(mine.get(k) != ref.get(k) for k in ("config_hash", "name", "units")):
                raise DatasetError(f"{layout.root}: holds another dataset; choose an empty --out")
    layout.root.mkdir(parents=True, exist_ok=True)
    with FolderLock(layout.lock()):
        layout.shards_dir.mkdir(exist_ok=True)
        for pl, plan in plans:
            for rec_path in sorted(pl.shards_dir.glob("part-*.json")):
                rec = json.loads(rec_path.read_text())
                if rec.get("config_hash") != plan["config_hash"]:
                    continue
                if rec.get("shard"):
                    src = pl.shards_dir / rec["shard"]["file"]
                    dst = layout.shards_dir / rec["shard"]["file"]
                    if not dst.exists():
                        tmp = dst.with_name(f".{dst.name}.merge.tmp")
                        try:
                            if link:
                                os.link(src, tmp)
                            else:
                                raise OSError
                        except OSError:
                            shutil.copyfile(src, tmp)
                        os.replace(tmp, dst)
                atomic_write_json(layout.shard_record(rec["unit"]), rec)
            if not layout.plan.exists():
                atomic_write_json(layout.plan, plan)
        plan = json.loads(layout.plan.read_text())
        return finalize_dataset(layout, name=plan["name"], cfg=plan.get("config", {}), input_root=plan.get("input_root", ""))
