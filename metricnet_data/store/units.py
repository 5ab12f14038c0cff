"""One unit of a dataset build: a fixed group of sources converted into one shard (``convert_unit``, the CPU
part) and made durable with its record (``commit_unit``: fsync, rename, sha256, then ``part-NNNNN.json``).
``builder.py`` plans and schedules the units; ``ray_units.py`` runs them on Ray."""


from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

from ..core.trajectory import SourceError
from ..core.untrusted import plain
from .layout import DatasetError, DatasetLayout, atomic_write_json, commit_file, tmp_path_for
from .shard_writer import ShardWriter
from .source_files import SOURCE_HASH, ReadFn, Source, file_digest, source_stamp


def plan_units(sources: list[Source], per_unit: int) -> list[list[Source]]:
    srcs = sorted(sources, key=lambda s: s.key)
    keys = [s.key for s in srcs]
    if len(set(keys)) != len(keys):
        raise DatasetError("two sources share one key: " + ", ".join(sorted({k for k in keys if keys.count(k) > 1})))
    per_unit = max(1, int(per_unit))
    return [srcs[i : i + per_unit] for i in range(0, len(srcs), per_unit)]


def run_unit(index: int, sources: list[Source], read_fn: ReadFn, cfg: dict, root: str, chash: str) -> dict:
    """Convert one unit into one shard and its record. Runs in a worker process; never raises for bad data."""
    return commit_unit(convert_unit(index, sources, read_fn, cfg, root, chash))


def run_units(todo: list[tuple[int, list[Source]]], read_fn: ReadFn, cfg: dict, root: str, chash: str,
              done: Callable[[], None] | None = None) -> list[dict]:
    """Units one after another, unit i committing (fsync, shard hash, record) in a thread while unit i + 1
    converts, so the disk's latency hides behind the next unit's reading and writing."""
    from concurrent.futures import ThreadPoolExecutor

    records: list[dict] = []

    def finish(pending) -> None:
        records.append(pending.result())
        if done is not None:
            done()

    with ThreadPoolExecutor(max_workers=1) as committer:
        pending = None
        for i, sources in todo:
            converted = convert_unit(i, sources, read_fn, cfg, root, chash)
            if pending is not None:
                finish(pending)
            pending = committer.submit(commit_unit, converted)
        if pending is not None:
            finish(pending)
    return records


def convert_unit(index: int, sources: list[Source], read_fn: ReadFn, cfg: dict, root: str, chash: str) -> dict:
    """The CPU part of a unit: read its sources and write the shard under a temporary name (not yet durable).
    :func:`commit_unit` then makes it durable and writes the record that marks the unit done."""
    layout = DatasetLayout(Path(root))
    final = layout.shard(index)
    tmp = tmp_path_for(final)
    layout.shards_dir.mkdir(parents=True, exist_ok=True)
    records, summaries = [], []
    check_jpeg = bool(cfg.get("store", {}).get("check_jpeg", True))
    # content hashes computed in a background thread while the sources convert (hashlib releases the GIL)
    from concurrent.futures import ThreadPoolExecutor

    hasher = ThreadPoolExecutor(max_workers=1)
    digests = {src.key: hasher.submit(file_digest, src.path, algo=SOURCE_HASH) for src in sources if src.path}
    with ShardWriter(tmp) as w, hasher:
        for src in sources:
            rec = {"key": src.key, **source_stamp(src), "status": "ok", "reason": "", "trajectories": 0, "frames": 0}
            if src.path:
                rec[SOURCE_HASH] = digests[src.key]  # a future, resolved below
            written: list[str] = []
            try:
                for traj in read_fn(src, cfg):
                    row = w.add(traj, check_jpeg=check_jpeg)
                    written.append(traj.traj_id)
                    summaries.append(row | {"shard": final.name})
                    rec["trajectories"] += 1
                    rec["frames"] += row["frames"]
                if not written:
                    raise SourceError(src.key, "no usable trajectory in this source")
            except SourceError as e:
                for tid in written:
                    w.remove(tid)
                summaries = [s for s in summaries if s["traj_id"] not in written]
                rec.update(status="rejected", reason=plain(e.reason, MAX_REASON), trajectories=0, frames=0)
            except Exception as e:  # a reader bug or an unexpected format problem: still never silent
                for tid in written:
                    w.remove(tid)
                summaries = [s for s in summaries if s["traj_id"] not in written]
                rec.update(status="rejected", reason=plain(unexpected_reason(e), MAX_REASON), trajectories=0, frames=0)
            if src.path:
                try:
                    rec[SOURCE_HASH] = rec[SOURCE_HASH].result()[1]
                except OSError as e:
                    rec[SOURCE_HASH] = ""
                    if rec["status"] == "ok":
                        for tid in written:
                            w.remove(tid)
                        summaries = [s for s in summaries if s["traj_id"] not in written]
                    rec.update(status="rejected", reason=f"cannot be hashed ({e.strerror or e})",
                               trajectories=0, frames=0)
            records.append(rec)
        n_traj = w.count
    return {"index": index, "root": root, "chash": chash, "tmp": str(tmp), "final": str(final), "n_traj": n_traj,
            "records": records, "summaries": summaries}


MAX_REASON = 600  # characters of a rejection reason kept in the manifest (crafted inputs make long ones)


def unexpected_reason(e: BaseException) -> str:
    """A rejection reason for an error no reader anticipated: what kind of problem, in words, then the detail."""
    text = " ".join(str(e).split())[:300] or type(e).__name__
    if isinstance(e, MemoryError):
        return "needs more memory than is available (its declared sizes are implausible or the file is corrupt)"
    if isinstance(e, (OSError, RuntimeError, KeyError)):
        return f"the file's structure is damaged or unsupported ({text}); check or download it again"
    if isinstance(e, (ValueError, TypeError, IndexError)):
        return f"holds values of an unexpected type or shape ({text}); the file is corrupt or of another layout"
    return f"could not be read ({type(e).__name__}: {text}); please report this with the file"


FAILED = "failed"  # a unit whose worker process died: recorded, never counted as done, retried by a rerun


def failed_record(layout: DatasetLayout, index: int, sources: list[Source], chash: str, why: str) -> dict:
    record = {"unit": index, "config_hash": chash, "status": FAILED, "shard": None, "trajectories": [],
              "sources": [{"key": s.key, "status": "rejected", "reason": why, "trajectories": 0, "frames": 0}
                          for s in sources]}
    atomic_write_json(layout.shard_record(index), record)
    return record


def commit_unit(c: dict) -> dict:
    """fsync and rename the shard, hash it, then write the unit's record atomically (the order resume relies on:
    a record exists only for a durable shard)."""
    layout = DatasetLayout(Path(c["root"]))
    tmp, final, n_traj, summaries, index = Path(c["tmp"]), Path(c["final"]), c["n_traj"], c["summaries"], c["index"]
    shard = None
    if n_traj:
        commit_file(tmp, final)
        size, digest = file_digest(final)
        shard = {"file": final.name, "sha256": digest, "bytes": size, "trajectories": n_traj,
                 "frames": sum(s["frames"] for s in summaries)}
    else:
        os.unlink(tmp)
        if final.exists():
            os.unlink(final)
    record = {
        "unit": index,
        "config_hash": c["chash"],
        "sources": c["records"],
        "shard": shard,
        "trajectories": summaries,
    }
    atomic_write_json(layout.shard_record(index), record)
    return record
