"""Write the GNM folder layout that the ViNT / NoMaD / FlowNav / MetricNet training code reads.

One export of one dataset under the name NAME (``--name``, default the manifest's name) writes::

    DEST/NAME/<traj>/{0..T-1}.jpg, traj_data.pkl        the frames and poses (position (T, 2), yaw (T,))
    DEST/splits/NAME/{train,test}/traj_names.txt        one trajectory name a line (shared by every loader)
    DEST/splits-<consumer>/NAME/{train,test}/...        instead, with ``split_folders=("vint", "metricnet")``
    DEST/.metricnet-export/NAME.json                    which dataset wrote NAME (ownership, for --force)
    DEST/data_config.yaml                               every export in DEST: NAME: {metric_waypoint_spacing}

Exports of several datasets share one DEST, each under its own name; replacing one (``force``) touches only the
files its own record names. The ViNT/NoMaD loader (``vint_train/data/vint_dataset.py``) and the MetricNet loader
(``metricnet/data/dataset.py``) both cache images in ``<split folder>/dataset_<NAME>.lmdb`` with different keys
(the full image path, and ``<traj>/<i>.jpg``), so one split folder serves one of them: per-consumer split
folders let one export serve both.
"""

from __future__ import annotations

import json
import math
import os
import pickle
import shutil
import stat
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import yaml

from ..core.untrusted import yaml_loads
from ..progress import bar
from .dataset import open_dataset
from .layout import DatasetError, FolderLock, atomic_write_bytes, check_name
from .segments import LabelConfig, split_map
from .shard_reader import open_shard

RECORDS = ".metricnet-export"
SHARED_SPLITS = "splits"
CONSUMERS = {
    "vint": "ViNT / NoMaD / FlowNav (visualnav-transformer train/train.py, utn-air/flownav train.py)",
    "metricnet": "MetricNet (utn-air/metricnet train.py)",
}
# the file each loader reads beside its dataset class, and the training configs holding its `datasets:` mapping
DATA_CONFIG_FILES = ("train/vint_train/data/data_config.yaml (ViNT/NoMaD)", "flownav/data/data_config.yaml (FlowNav)",
                     "metricnet/data/data_config.yaml (MetricNet)")
TRAIN_CONFIGS = {"vint": "train/config/{vint,nomad}.yaml or flownav/config/flownav.yaml",
                 "metricnet": "metricnet/config/metricnet.yaml"}
MAX_RECORD_BYTES = 1 << 20
_TOOL = "metricnet-data export gnm"


# ---------------------------------------------------------------------------------------------- names
def check_export_name(name: str) -> str:
    """A name that is one folder of DEST and a key of their ``data_config.yaml`` (read with ``yaml.safe_load``):
    it must come back from YAML as the same text (``1.5``, ``true``, ``null``, ``0x10`` would not)."""
    try:
        n = check_name(name, "export name (--name)")
    except ValueError as e:
        raise DatasetError(str(e)) from None
    try:
        back = yaml_loads(f"{n}: 0", "export name (--name)")  # what their yaml.safe_load reads
    except yaml.YAMLError:
        back = None
    if back != {n: 0}:
        raise DatasetError(f"export name (--name) {n!r} is read by YAML as {next(iter(back)) if isinstance(back, dict) else back!r}"
                           f", not as the text {n!r}: their data_config.yaml could not find it; use a name starting "
                           f"with a letter (e.g. {('d-' + n)!r})")
    return n


def parse_split_folders(text: str | None) -> tuple[str, ...]:
    """``"vint,metricnet"`` -> ("metricnet", "vint"); ``None``/``""`` -> () (one split folder for every loader)."""
    if not text:
        return ()
    parts = [p.strip().lower() for p in str(text).split(",") if p.strip()]
    bad = [p for p in parts if p not in CONSUMERS]
    if bad or not parts:
        raise ValueError(f"--split-folders {text!r}: expected a comma-separated list of {', '.join(CONSUMERS)} "
                         f"(e.g. --split-folders vint,metricnet)")
    return tuple(sorted(set(parts)))


def split_folder_name(consumer: str | None) -> str:
    return SHARED_SPLITS if consumer is None else f"{SHARED_SPLITS}-{consumer}"


# ---------------------------------------------------------------------------------------------- safe writing
@dataclass
class _Dest:
    """Every write under DEST goes through here: no folder on the way may be a link, no file written may be a
    symbolic link, a hard link (another name for a file elsewhere) or anything but a regular file."""

    root: Path
    checked: set = field(default_factory=set)

    def rel(self, p: Path) -> str:
        return str(p.relative_to(self.root)) if p != self.root else "."

    def folder(self, d: Path) -> Path:
        """Create ``d`` (and its parents below DEST), each a real folder."""
        if d in self.checked:
            return d
        parts = d.relative_to(self.root).parts
        cur = self.root
        for part in parts:
            cur = cur / part
            if cur in self.checked:
                continue
            try:
                st = os.lstat(cur)
            except FileNotFoundError:
                os.mkdir(cur)
            else:
                if stat.S_ISLNK(st.st_mode):
                    raise DatasetError(f"{cur}: a symbolic link inside DEST {self.root}; refusing to write through "
                                       f"it (remove it)")
                if not stat.S_ISDIR(st.st_mode):
                    raise DatasetError(f"{cur}: exists and is not a folder; refusing to write there (remove it)")
            self.checked.add(cur)
        return d

    def target(self, p: Path) -> Path:
        """``p`` may be (re)written: its folder is real and it is absent or a plain file with one name."""
        self.folder(p.parent)
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            return p
        if stat.S_ISLNK(st.st_mode):
            raise DatasetError(f"{p}: a symbolic link inside DEST {self.root}; refusing to write through it "
                               f"(remove it)")
        if not stat.S_ISREG(st.st_mode):
            raise DatasetError(f"{p}: exists and is not a regular file; refusing to write there (remove it)")
        if st.st_nlink > 1:
            raise DatasetError(f"{p}: a hard link ({st.st_nlink} names for one file); writing would change the "
                               f"file behind its other names, refused (remove it)")
        return p

    def write(self, p: Path, data: bytes) -> None:
        """A frame: written in place (no fsync per frame), never following a link."""
        self.target(p)
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0), 0o644)
        with os.fdopen(fd, "wb") as f:
            f.write(data)

    def write_atomic(self, p: Path, data: bytes) -> None:
        self.target(p)
        atomic_write_bytes(p, data)


def _lexists(p: Path) -> bool:
    return os.path.lexists(p)


def _is_traj_folder(p: Path) -> bool:
    if p.is_symlink() or not p.is_dir():
        return False
    return all(c.is_file() and not c.is_symlink() and (c.name == "traj_data.pkl" or (c.suffix == ".jpg" and c.stem.isdigit()))
               for c in p.iterdir())


def _remove_caches(split_dir: Path, name: str) -> int:
    """The caches their loaders write into a split folder: the image cache ``dataset_<name>.lmdb`` (both) and
    the sample indices ``dataset_dist_*.pkl`` (ViNT) and ``dataset.pkl`` (MetricNet). Stale once the export
    changes, so a replaced export removes them. A link is removed itself, never followed."""
    if split_dir.is_symlink() or not split_dir.is_dir():
        return 0
    n = 0
    for c in sorted(split_dir.iterdir()):
        cache = c.name == f"dataset_{name}.lmdb" or c.name == "dataset.pkl" or (
            c.name.startswith("dataset_dist_") and c.name.endswith(".pkl"))
        if not cache:
            continue
        if c.is_symlink() or c.is_file():
            c.unlink()
        elif c.is_dir() and all(x.name in ("data.mdb", "lock.mdb") and x.is_file() and not x.is_symlink()
                                for x in c.iterdir()):
            shutil.rmtree(c)
        else:
            continue
        n += 1
    return n


# ---------------------------------------------------------------------------------------------- records
def _read_record(p: Path) -> dict:
    from .source_files import open_regular

    try:
        st = os.lstat(p)
        if stat.S_ISLNK(st.st_mode):
            raise DatasetError(f"{p}: a symbolic link; export records must be plain files (remove it)")
        with open_regular(p) as f:
            raw = f.read(MAX_RECORD_BYTES + 1)
    except OSError as e:
        raise DatasetError(f"{p}: unreadable ({e.strerror or e})") from None
    if len(raw) > MAX_RECORD_BYTES:
        raise DatasetError(f"{p}: over {MAX_RECORD_BYTES} bytes; not an export record (remove it)")
    try:
        rec = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise DatasetError(f"{p}: not an export record ({e}); remove it and export that dataset again") from None
    ok = (isinstance(rec, dict) and rec.get("tool") == _TOOL and isinstance(rec.get("name"), str)
          and isinstance(rec.get("dataset"), str) and isinstance(rec.get("split_folders"), list)
          and all(isinstance(s, str) and s in {split_folder_name(None)} | {split_folder_name(c) for c in CONSUMERS}
                  for s in rec["split_folders"])
          and isinstance(rec.get("metric_waypoint_spacing"), (int, float))
          and math.isfinite(rec["metric_waypoint_spacing"]) and rec["metric_waypoint_spacing"] > 0)
    if not ok or rec["name"] != p.stem:
        raise DatasetError(f"{p}: not an export record of {_TOOL} for {p.stem!r}; remove it and export that "
                           f"dataset again")
    check_export_name(rec["name"])
    return rec


def _areas(dest: Path, name: str, split_folders) -> list[Path]:
    return [dest / name] + [dest / s / name for s in split_folders]


def _records(dest: Path) -> dict[str, dict]:
    """Every export record in DEST whose export still exists (a record whose folders were all removed by hand
    is stale and ignored)."""
    d = dest / RECORDS
    if not d.is_dir() or d.is_symlink():
        return {}
    out = {}
    for p in sorted(d.iterdir()):
        if p.suffix != ".json" or p.name.startswith("."):
            continue
        rec = _read_record(p)
        if any(_lexists(a) for a in _areas(dest, rec["name"], rec["split_folders"])):
            out[rec["name"]] = rec
    return out


def _yaml_number(x: float) -> float:
    return float(f"{x:.6g}")


def data_config_text(records: dict[str, dict]) -> str:
    """The ``data_config.yaml`` fragment: one ``NAME: {metric_waypoint_spacing}`` entry each, only the key their
    loaders read. It starts with an empty line and ends with a newline, so appending it to their file (which may
    end without one) keeps both mappings valid YAML."""
    body = {n: {"metric_waypoint_spacing": _yaml_number(r["metric_waypoint_spacing"])} for n, r in sorted(records.items())}
    return "\n" + (yaml.safe_dump(body, sort_keys=False, default_flow_style=False) if body else "")


def datasets_entry(consumer: str, name: str, data_folder: Path, train: Path | None, test: Path | None,
                   strides) -> str:
    """One entry of the ``datasets:`` mapping of their training config, indented as it sits under it."""
    e: dict = {"data_folder": str(data_folder)}
    if train is not None:
        e["train"] = str(train)
    if test is not None:
        e["test"] = str(test)
    if consumer == "vint":
        # end_slack 0: every trajectory is already cut before its first collision; waypoint_spacing 1: frames
        e.update(end_slack=0, goals_per_obs=1, negative_mining=True, waypoint_spacing=1)
    else:
        e["waypoint_spacing"] = [int(s) for s in strides]  # the dataset's label strides
    return f"  {_scalar(name)}:\n" + "".join(f"    {k}: {_scalar(v)}\n" for k, v in e.items())


def _scalar(v) -> str:
    """``v`` as one YAML flow value (paths quoted where YAML needs it, lists as ``[1, 2]``)."""
    return yaml.safe_dump([v], default_flow_style=True, width=1 << 16).strip()[1:-1]


# ---------------------------------------------------------------------------------------------- export
def _cut(tp) -> int:
    """Frames kept: up to (not including) the first frame that may not be a target (RECON: the first collision)."""
    if tp.target_ok is None or tp.target_ok.all():
        return tp.num_frames
    return int(np.flatnonzero(~tp.target_ok)[0])


def _inside(a: Path, b: Path) -> bool:
    return a == b or b in a.parents


def export_gnm(root: str | Path, dest: str | Path, force: bool = False, *, name: str | None = None,
               split_folders=()) -> dict:
    """Export a complete dataset into DEST under ``name`` (default: the manifest's name).

    Each trajectory is cut at its first collision (frames from the first frame that may not be a segment target
    on are left out: peer loaders have no collision flag); trajectories with fewer than two frames left are
    skipped. ``split_folders`` (consumers from :data:`CONSUMERS`) writes one split folder per loader instead of
    the shared ``splits/``. An existing export of the same name is replaced only with ``force`` and only if the
    same dataset folder wrote it; then files of the earlier export that this one does not rewrite (frames,
    trajectories, split folders) and the loaders' caches in its split folders are removed. Nothing else in DEST
    is touched, except ``data_config.yaml``, rewritten with every export in DEST."""
    ds = open_dataset(root, any_version=True, incomplete="only complete datasets can be exported")
    layout, manifest = ds.layout, ds.manifest
    if name is None:
        name = manifest.get("name")
        if not isinstance(name, str):
            raise DatasetError(f"{layout.manifest}: no dataset name; pass --name NAME")
    name = check_export_name(name)
    consumers = tuple(sorted(set(split_folders or ())))
    for c in consumers:
        if c not in CONSUMERS:
            raise ValueError(f"unknown split-folder consumer {c!r}; expected one of {', '.join(CONSUMERS)}")
    sfolders = [split_folder_name(c) for c in consumers] or [split_folder_name(None)]

    # ---- where: DEST is a folder outside the dataset, and NAME's folders are this dataset's or free
    dest = Path(dest)
    if _lexists(dest) and not dest.is_dir():
        raise DatasetError(f"{dest} is an existing file, not a folder; choose a folder for --out")
    src = layout.root.resolve()
    dest_r = dest.resolve()
    if _inside(dest_r, src):
        raise DatasetError(f"{dest}: inside the dataset {layout.root} (or the dataset itself); choose a folder "
                           f"outside it for --out")
    for a in _areas(dest_r, name, sfolders + [RECORDS]):
        if _inside(src, a):
            raise DatasetError(f"the dataset {layout.root} lies inside {a}, which this export would write; choose "
                               f"another --out or --name")
    # ---- what: the poses of every trajectory (no images), the frames kept, the splits
    labels = LabelConfig.from_dict(manifest.get("labels"))
    # never export damaged bytes: each shard is checked against the manifest's sha256, once per file
    poses = ds.all_poses(checked=True)
    kinds = sorted({str(tp.attrs.get("dataset", "")) for tp in poses})
    if len(kinds) > 1:
        raise DatasetError(f"{layout.root}: its trajectories name {len(kinds)} datasets ({', '.join(kinds[:5])}); one "
                           f"export holds one dataset (one metric_waypoint_spacing)")
    for tp in poses:
        try:
            check_name(tp.traj_id, "trajectory name")
        except ValueError as e:
            raise DatasetError(f"{layout.root}: {e}; refusing to write outside DEST") from None
    split_of = None  # the dataset's own split (trajectories.parquet), so the export keeps it exactly
    if layout.trajectories.is_file():
        table = pd.read_parquet(layout.trajectories)
        if {"traj_id", "split"} <= set(table.columns):
            split_of = dict(zip(table["traj_id"].astype(str), table["split"].astype(str)))
    drawn = split_map(poses, labels) if split_of is None or any(tp.traj_id not in split_of for tp in poses) else {}
    keep = {tp.traj_id: _cut(tp) for tp in poses}
    exported = [tp for tp in poses if keep[tp.traj_id] >= 2]
    if not exported:
        raise DatasetError(f"{layout.root}: no trajectory has two frames before its first collision; nothing to export")
    steps = np.concatenate([np.linalg.norm(np.diff(tp.position[: keep[tp.traj_id], :2], axis=0), axis=1)
                            for tp in exported])
    spacing = float(np.mean(steps))
    if not (math.isfinite(spacing) and spacing > 0):
        raise DatasetError(f"{layout.root}: the exported frames do not move (mean step {spacing} m); their loaders "
                           f"divide by metric_waypoint_spacing")
    splits: dict[str, list[str]] = {"train": [], "test": []}
    for tp in exported:
        s = split_of[tp.traj_id] if split_of and tp.traj_id in split_of else drawn[tp.traj_id]
        splits.setdefault(s if s in ("train", "test") else "train", []).append(tp.traj_id)
    plan = {"poses": poses, "keep": keep, "exported": exported, "spacing": spacing, "splits": splits,
            "labels": labels}

    # ---- write, holding DEST's export lock: whose NAME is, then this export's record first (so an interrupted
    # export is still this dataset's, and --force redoes it), the files, data_config.yaml last
    created = not _lexists(dest_r)
    dest_r.mkdir(parents=True, exist_ok=True)
    out = _Dest(dest_r)
    rec_dir = dest_r / RECORDS
    had_records = _lexists(rec_dir)
    lock = FolderLock(out.target(out.folder(rec_dir) / ".lock"))
    try:
        with lock:
            return _write(ds, out, name, src, sfolders, consumers, force, plan)
    finally:
        if not had_records and rec_dir.is_dir() and not any(rec_dir.iterdir()):  # refused before any record
            rec_dir.rmdir()
            if created and not any(dest_r.iterdir()):
                dest_r.rmdir()


def _owner_check(dest_r: Path, name: str, src: Path, sfolders, force: bool) -> tuple[dict, dict | None]:
    others = _records(dest_r)
    mine = others.pop(name, None)
    rec_path = dest_r / RECORDS / f"{name}.json"
    if mine is not None and mine["dataset"] != str(src):
        raise DatasetError(f"{dest_r / name}: holds the export of another dataset ({mine['dataset']}) under the name "
                           f"{name!r}; pass another --name (or remove that export yourself); --force replaces only "
                           f"an export of the same dataset")
    if mine is None:
        taken = [a for a in _areas(dest_r, name, sfolders) if _lexists(a)]
        if taken:
            raise DatasetError(f"{taken[0]}: exists and no export record ({rec_path}) says which dataset wrote it; "
                               f"pass another --name, or remove it yourself")
        if not others and _lexists(dest_r / "data_config.yaml"):
            raise DatasetError(f"{dest_r / 'data_config.yaml'}: exists but DEST holds no export records "
                               f"({dest_r / RECORDS}); it was not written by {_TOOL}; choose another --out or remove it")
    elif not force:
        what = "already exported there" if mine.get("complete") else "partly exported there (interrupted)"
        raise DatasetError(f"{dest_r / name}: this dataset is {what} as {name!r}; pass --force to replace that "
                           f"export (only it)")
    return others, mine


def _write(ds, out: _Dest, name, src, sfolders, consumers, force, plan) -> dict:
    manifest = ds.manifest
    dest_r = out.root
    others, mine = _owner_check(dest_r, name, src, sfolders, force)
    old_folders = list(mine["split_folders"]) if mine else []
    poses, keep, exported, splits, labels = (plan[k] for k in ("poses", "keep", "exported", "splits", "labels"))
    spacing = plan["spacing"]
    n_frames = sum(keep[tp.traj_id] for tp in exported)
    rec_path = dest_r / RECORDS / f"{name}.json"
    record = {"tool": _TOOL, "name": name, "dataset": str(src), "dataset_name": str(manifest.get("name", "")),
              "split_folders": sfolders, "trajectories": len(exported), "frames": n_frames, "complete": False,
              "metric_waypoint_spacing": _yaml_number(spacing), "strides": list(labels.strides),
              "horizon": labels.horizon, "context": labels.context,
              "splits": {s: len(v) for s, v in sorted(splits.items())}}
    out.write_atomic(rec_path, (json.dumps(record, indent=2, sort_keys=True) + "\n").encode())
    data_dir = out.folder(dest_r / name)
    by_shard: dict[str, list] = {}
    for tp in exported:
        by_shard.setdefault(tp.shard, []).append(tp)
    with bar("export gnm", total=len(exported)) as b:
        for shard, tps in by_shard.items():
            with open_shard(ds.shard_path(shard)) as f:
                for tp in tps:
                    k = keep[tp.traj_id]
                    tdir = out.folder(data_dir / tp.traj_id)
                    images = f["trajectories"][tp.traj_id]["images"]
                    for i in range(k):
                        out.write(tdir / f"{i}.jpg", images[i].tobytes())
                    for old in tdir.iterdir():  # frames of an earlier, longer export
                        if old.suffix == ".jpg" and old.stem.isdigit() and int(old.stem) >= k:
                            old.unlink()
                    data = {"position": tp.position[:k, :2].astype(np.float64), "yaw": tp.yaw[:k].astype(np.float64)}
                    out.write_atomic(tdir / "traj_data.pkl", pickle.dumps(data, protocol=4))
                    b.advance()
    stale = 0
    names = {tp.traj_id for tp in exported}
    for p in sorted(data_dir.iterdir()):  # trajectories of an earlier export of this dataset
        if p.name not in names and _is_traj_folder(p):
            shutil.rmtree(p)
            stale += 1
    caches = 0
    for sf in sorted(set(old_folders) - set(sfolders)):  # split folders an earlier export wrote and this one not
        base = dest_r / sf / name
        if base.is_symlink() or not base.is_dir():
            continue
        for s in ("train", "test"):
            d = base / s
            caches += _remove_caches(d, name)
            t = d / "traj_names.txt"
            if t.is_symlink() or t.is_file():
                t.unlink()
            if d.is_dir() and not d.is_symlink() and not any(d.iterdir()):
                d.rmdir()
        if not any(base.iterdir()):
            base.rmdir()
    written = {}
    for sf in sfolders:
        for s in ("train", "test"):
            d = out.folder(dest_r / sf / name / s)
            caches += _remove_caches(d, name)
            out.write_atomic(d / "traj_names.txt", "".join(f"{n}\n" for n in sorted(splits.get(s, []))).encode())
        written[sf] = {s: dest_r / sf / name / s for s in ("train", "test")}
    record["complete"] = True
    out.write_atomic(rec_path, (json.dumps(record, indent=2, sort_keys=True) + "\n").encode())
    everything = dict(others)
    everything[name] = record
    out.write_atomic(dest_r / "data_config.yaml", data_config_text(everything).encode())

    entries = {}
    for c in CONSUMERS:
        sf = split_folder_name(c) if consumers else SHARED_SPLITS
        if sf not in written:
            continue
        tr = written[sf]["train"] if splits.get("train") else None
        te = written[sf]["test"] if splits.get("test") else None
        entries[c] = datasets_entry(c, name, dest_r / name, tr, te, labels.strides)
    return {"name": name, "dest": dest_r, "trajectories": len(exported), "frames": n_frames,
            "datasets": [name], "cut_at_collision": sum(keep[tp.traj_id] < tp.num_frames for tp in poses),
            "skipped": len(poses) - len(exported), "stale_removed": stale, "caches_removed": caches,
            "metric_waypoint_spacing": {name: _yaml_number(spacing)},
            "data_config": data_config_text({name: record}), "data_config_path": dest_r / "data_config.yaml",
            "split_folders": {sf: dest_r / sf / name for sf in sfolders}, "splits": {s: len(v) for s, v in splits.items()},
            "entries": entries, "shared_split_folder": not consumers, "strides": list(labels.strides),
            "horizon": labels.horizon, "context": labels.context}
