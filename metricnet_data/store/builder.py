"""The dataset writer: sources -> units -> shards (+ records) -> segments + manifest.

Work is cut into *units*: fixed groups of sources in sorted order, one shard each. A unit is written under a
temporary name and renamed with its record (``part-NNNNN.json``) when complete, so a crash loses at most the
units in flight and a rerun skips the rest. Units depend only on the sorted source list and the configuration,
never on the number of workers or slices, so every way of running gives the same bytes.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from ..executor import EXECUTORS, WorkerLost, run_tasks
from ..progress import bar, console
from .layout import DatasetError, DatasetLayout, FolderLock, atomic_write_json
from .source_files import ReadFn, Source, config_hash, source_stamp
from .units import (FAILED, Committer, convert_units, failed_record, plan_units, run_unit, run_units,
                    unexpected_reason)

EXIT_OK, EXIT_USAGE, EXIT_REJECTED = 0, 2, 3


def _record_current(layout: DatasetLayout, index: int, unit: list[Source], chash: str) -> bool:
    p = layout.shard_record(index)
    if not p.exists():
        return False
    try:
        rec = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    if not isinstance(rec, dict) or rec.get("status") == FAILED:
        return False
    if rec.get("config_hash") != chash or [s["key"] for s in rec["sources"]] != [s.key for s in unit]:
        return False
    for r, src in zip(rec["sources"], unit):
        stamp = source_stamp(src)
        if "size" in stamp and (r.get("size") != stamp["size"] or r.get("mtime_ns") != stamp["mtime_ns"]
                                or r.get("files") != stamp.get("files")):
            return False
        if "params_sha256" in stamp and r.get("params_sha256") != stamp["params_sha256"]:
            return False
    if rec.get("shard"):
        sp = layout.shards_dir / rec["shard"]["file"]
        if not sp.exists() or sp.stat().st_size != rec["shard"]["bytes"]:
            return False
    return True


@dataclass
class BuildResult:
    root: Path
    complete: bool
    units_total: int
    units_done: int
    units_run: int
    rejected: list[dict]
    manifest: dict | None
    failed: list[dict] = field(default_factory=list)  # units whose task failed (not data): a rerun retries them
    warnings: list | None = None  # (source, warning) recorded on the trajectories, when this call finalized

    @property
    def exit_code(self) -> int:
        return EXIT_REJECTED if self.rejected or self.failed else EXIT_OK


def _clear_dataset(layout: DatasetLayout) -> None:
    for p in [layout.manifest, layout.segments, layout.trajectories, layout.plan]:
        if p.exists():
            p.unlink()
    if layout.shards_dir.exists():
        for p in layout.shards_dir.iterdir():
            p.unlink()


def build_dataset(
    out: str | Path,
    name: str,
    sources: list[Source],
    read_fn: ReadFn,
    cfg: dict,
    *,
    workers: int = 1,
    force: bool = False,
    num_shards: int = 1,
    shard_index: int = 0,
    executor: str = "local",
    input_root: str = "",
) -> BuildResult:
    """Convert ``sources`` with ``read_fn`` into the dataset ``out`` (resumable, deterministic)."""
    layout = DatasetLayout(Path(out))
    if num_shards < 1:
        raise DatasetError(f"--num-shards must be at least 1 (got {num_shards}): it is the number of slices the "
                           f"work is cut into; 1 converts everything in this process")
    if not (0 <= shard_index < num_shards):
        raise DatasetError(f"--shard-index must be in 0..{num_shards - 1} for --num-shards {num_shards} "
                           f"(got {shard_index})")
    if layout.root.exists() and not layout.root.is_dir():
        raise DatasetError(f"--out {layout.root} is an existing file, not a folder; choose a folder path")
    if not sources:
        raise DatasetError(f"{input_root or out}: no sources found to convert")
    chash = config_hash(cfg)
    units = plan_units(sources, cfg.get("store", {}).get("sources_per_shard", 1))
    plan = {"config_hash": chash, "name": name, "units": [[s.key for s in u] for u in units], "config": cfg,
            "input_root": input_root}
    layout.root.mkdir(parents=True, exist_ok=True)
    lock_name = "" if num_shards == 1 else f"slice-{shard_index}-of-{num_shards}"
    with FolderLock(layout.lock(lock_name)):
        if force:
            if num_shards > 1:
                raise DatasetError(f"{layout.root}: --force cannot be combined with slices; clear the dataset first")
            _clear_dataset(layout)
        elif layout.plan.exists():
            if not _same_plan(json.loads(layout.plan.read_text()), plan):
                raise DatasetError(
                    f"{layout.root} holds a dataset built from other sources or another configuration; "
                    f"pass --force to overwrite it, or choose another --out"
                )
        elif layout.manifest.exists() or (layout.shards_dir.exists() and any(layout.shards_dir.iterdir())):
            raise DatasetError(f"{layout.root} already holds data; pass --force to overwrite it")
        atomic_write_json(layout.plan, plan)
        mine = [i for i in range(len(units)) if i % num_shards == shard_index]
        _remove_leftovers(layout, mine)
        todo = [i for i in mine if not _record_current(layout, i, units[i], chash)]
        if todo and layout.manifest.exists():
            layout.manifest.unlink()  # the dataset is about to change: it is incomplete until finalized
        failed = _execute(todo, units, read_fn, cfg, layout, chash, workers, executor)
    # finalize when every unit is done (any slice may; the main lock serialises it)
    from .finalize import finalize_dataset

    done = sum(1 for i in range(len(units)) if _record_current(layout, i, units[i], chash))
    manifest, warnings = None, None
    if done == len(units):
        warnings = []
        with FolderLock(layout.lock()) if num_shards > 1 else _nullctx():
            manifest = finalize_dataset(layout, name=name, cfg=cfg, input_root=input_root, warnings=warnings)
    records = [json.loads(layout.shard_record(i).read_text()) for i in range(len(units)) if layout.shard_record(i).exists()]
    records = [r for r in records if isinstance(r, dict)]
    rejected = [s for r in records for s in r["sources"] if s["status"] != "ok"]
    return BuildResult(layout.root, manifest is not None, len(units), done, len(todo), rejected, manifest, failed,
                       warnings)


def _remove_leftovers(layout: DatasetLayout, mine: list[int]) -> None:
    """Temporary shards of this slice's units left by a killed run (we hold the lock: nobody writes them now)."""
    if not layout.shards_dir.is_dir():
        return
    for i in mine:
        for p in layout.shards_dir.glob(f".{layout.shard(i).name}.*.tmp"):
            try:
                p.unlink()
            except OSError:
                pass


def _same_plan(a: dict, b: dict) -> bool:
    return all(a.get(k) == b.get(k) for k in ("config_hash", "name", "units"))


class _nullctx:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _execute(todo, units, read_fn, cfg, layout, chash, workers, executor) -> list[dict]:
    """Run the units ``todo``; returns the units whose task failed (Ray), never retried silently."""
    if executor not in EXECUTORS:
        raise DatasetError(f"unknown executor {executor!r} (local or ray)")
    if not todo:
        return []
    with bar(f"{layout.root.name}: units", total=len(todo)) as b:
        if executor == "ray":  # workers return shard bytes, this process commits them (store/ray_units.py)
            from .ray_units import execute_ray

            return execute_ray(todo, units, read_fn, cfg, layout, chash, advance=lambda: b.advance())
        _run_local(todo, units, read_fn, cfg, layout, chash, workers, b)
    return []


def convert_batch(batch: list[tuple[int, list[Source]]], read_fn: ReadFn, cfg: dict, root: str, chash: str,
                  done=None) -> int:
    """The local executor in one process: a run of units, pipelined by :func:`units.run_units`; their count."""
    run_units(batch, read_fn, cfg, root, chash, done=done)
    return len(batch)


def convert_one(item: tuple[int, list[Source]], read_fn: ReadFn, cfg: dict, root: str, chash: str) -> None:
    run_unit(item[0], item[1], read_fn, cfg, root, chash)


def _run_local(todo, units, read_fn, cfg, layout, chash, workers, b) -> None:
    """``todo`` in this process, or over a pool of ``workers`` processes. Pool workers only convert; this process
    commits what they return (:class:`units.Committer`), so no worker ever waits on fsync. A worker killed from
    outside (the OOM killer, kill -9) breaks the pool: the units still to do are then run one process each, so
    the one that dies is known; it is recorded as failed (reason named, retried by a rerun) and every other unit
    still completes."""
    root = str(layout.root)
    if not (workers > 1 and len(todo) > 1):
        convert_batch([(i, units[i]) for i in todo], read_fn, cfg, root, chash, lambda: b.advance())
        return
    # each task is a short run of units; a few tasks per worker keep the load balanced and the progress bar moving
    per = max(1, math.ceil(len(todo) / (4 * workers)))
    batches = [[(i, units[i]) for i in todo[k : k + per]] for k in range(0, len(todo), per)]
    start = "forkserver" if os.environ.get("METRICNET_FORKSERVER") else "fork"
    broken = False
    with Committer(lambda: b.advance()) as committer:  # its thread starts after the pool has forked its workers
        for o in run_tasks(convert_units, batches, (read_fn, cfg, root, chash), workers=workers, start=start):
            if isinstance(o.error, WorkerLost):
                broken = True
            elif o.error is not None:
                raise o.error
            else:
                for converted in o.result:
                    committer.submit(converted)
    if not broken:
        return
    left = [(i, units[i]) for i in todo if not _record_current(layout, i, units[i], chash)]
    for o in run_tasks(convert_one, left, (read_fn, cfg, root, chash), workers=workers, start=start, isolate=True):
        i = o.task[0]
        if not _record_current(layout, i, units[i], chash):
            err, code = o.error, getattr(o.error, "exitcode", None)
            if isinstance(err, WorkerLost) and code is not None and code < 0:
                why = (f"the worker converting it was killed by signal {-code} (SIGKILL usually means the "
                       f"out-of-memory killer); the other units completed; rerun the command to retry it")
            elif isinstance(err, WorkerLost):
                why = f"the worker converting it exited with status {code}; rerun the command to retry it"
            else:
                why = (f"the worker converting it failed ({unexpected_reason(err) if err else 'no record written'}); "
                       "rerun the command to retry it")
            failed_record(layout, i, units[i], chash, why)
        b.advance()


def summarise(result: BuildResult) -> list[str]:
    lines = []
    if result.complete and result.manifest:
        t = result.manifest["totals"]
        lines.append(
            f"{result.root}: {t['trajectories']} trajectories, {t['frames']} frames, {t['segments']} segments "
            f"in {t['shards']} shards ({result.units_run} units converted now, {result.units_total - result.units_run} reused)"
        )
    else:
        lines.append(f"{result.root}: {result.units_done}/{result.units_total} units done; the manifest is written when all are")
    for r in result.rejected:
        lines.append(f"REJECTED {r['key']}: {r['reason']}")
    for f in result.failed:
        lines.append(f"FAILED unit {f['unit']} ({', '.join(f['sources'])}): {f['reason']} (rerun the command to retry it)")
    return lines


def print_summary(result: BuildResult) -> None:
    from rich.text import Text

    from ..core.untrusted import plain

    for line in summarise(result):  # names and reasons come from input files: printed as text, never as markup
        console.print(Text(plain(line, 2000), style="red" if line.startswith(("REJECTED", "FAILED")) else ""),
                      highlight=False)
