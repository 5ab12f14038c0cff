"""One unit of a dataset build: a fixed group of sources converted into one shard (``convert_unit``, the CPU
part) and made durable with its record (``commit_units``: fsync, sha256, rename, then ``part-NNNNN.json``).
A :class:`Committer` runs the commits in a background thread, so that a converting process never waits on the
disk. ``builder.py`` plans and schedules the units; ``ray_units.py`` runs them on Ray."""


from __future__ import annotations

import os
import queue
import threading
from pathlib import Path
from typing import Callable

from ..core.trajectory import SourceError
from ..core.untrusted import plain
from .layout import DatasetError, DatasetLayout, atomic_write_json, fsync_dir, fsync_file, tmp_path_for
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
    return commit_units([convert_unit(index, sources, read_fn, cfg, root, chash)])[0]


def run_units(todo: list[tuple[int, list[Source]]], read_fn: ReadFn, cfg: dict, root: str, chash: str,
              done: Callable[[], None] | None = None) -> list[dict]:
    """Units one after another, each handed to a :class:`Committer` as soon as it is converted, so the disk's
    latency hides behind the next units' reading and writing; returns once every record is durable."""
    with Committer(done) as committer:
        for i, sources in todo:
            committer.submit(convert_unit(i, sources, read_fn, cfg, root, chash))
    return committer.records


def convert_units(todo: list[tuple[int, list[Source]]], read_fn: ReadFn, cfg: dict, root: str,
                  chash: str) -> list[dict]:
    """Units converted one after another and left uncommitted (for a process that commits them elsewhere)."""
    return [convert_unit(i, sources, read_fn, cfg, root, chash) for i, sources in todo]


class Committer:
    """Makes converted units durable in a background thread: :func:`commit_units` on every unit submitted, in
    batches of those waiting (one directory fsync per batch, not one per file).

    Leaving the ``with`` block (or :meth:`close`) is the barrier: it returns when every submitted unit has its
    durable record, or raises the first commit error. The units of earlier batches are committed then; those of
    the failing batch, and everything after it, are left without a record (a rerun redoes them). An interrupt
    while waiting stops the thread after the batch in hand, so no commit outlives the call. ``done`` is called
    once per committed unit, from the thread. The thread starts at the first :meth:`submit`, so a process
    pool forked before that never copies a running thread."""

    def __init__(self, done: Callable[[], None] | None = None):
        self.records: list[dict] = []
        self._done = done
        self._queue: queue.Queue = queue.Queue()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._stop = threading.Event()

    def submit(self, converted: dict) -> None:
        if self._error is not None:
            raise self._error
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="shard-committer", daemon=True)
            self._thread.start()
        self._queue.put(converted)

    def _run(self) -> None:
        end = False
        while not end:
            batch = [self._queue.get()]
            while True:
                try:
                    batch.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            if None in batch:
                end = True
                batch = batch[: batch.index(None)]
            if not batch or self._error is not None or self._stop.is_set():
                continue  # after an error nothing more is committed: its units stay temporary, a rerun redoes them
            try:
                for rec in commit_units(batch):
                    self.records.append(rec)
                    if self._done is not None:
                        self._done()
            except BaseException as e:  # noqa: BLE001 - raised by close() in the submitting thread
                self._error = e

    def close(self) -> list[dict]:
        if self._thread is not None:
            self._queue.put(None)
            try:
                self._thread.join()
            except KeyboardInterrupt:  # finish the batch in hand, start no other, then let the interrupt through
                self._stop.set()
                self._thread.join()
                raise
            finally:
                self._thread = None
        if self._error is not None:
            raise self._error
        return self.records

    def __enter__(self) -> "Committer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def convert_unit(index: int, sources: list[Source], read_fn: ReadFn, cfg: dict, root: str, chash: str) -> dict:
    """The CPU part of a unit: read its sources and write the shard under a temporary name (not yet durable).
    :func:`commit_units` then makes it durable and writes the record that marks the unit done."""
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


def commit_units(batch: list[dict]) -> list[dict]:
    """Make converted units durable, in the order resume relies on (a record exists only for a durable shard):
    every shard's bytes fsynced and hashed, then renamed to its final name, the folder fsynced, and only then
    the records written (each fsynced, renamed), the folder fsynced again. Returns the records, in order."""
    if not batch:
        return []
    layout = DatasetLayout(Path(batch[0]["root"]))
    shards: list[dict | None] = []
    for c in batch:
        tmp, final = Path(c["tmp"]), Path(c["final"])
        if c["n_traj"]:
            fsync_file(tmp)
            size, digest = file_digest(tmp)
            shards.append({"file": final.name, "sha256": digest, "bytes": size, "trajectories": c["n_traj"],
                           "frames": sum(s["frames"] for s in c["summaries"])})
        else:
            shards.append(None)
    for c, shard in zip(batch, shards):
        tmp, final = Path(c["tmp"]), Path(c["final"])
        if shard:
            os.replace(tmp, final)
        else:
            os.unlink(tmp)
            if final.exists():
                os.unlink(final)
    fsync_dir(layout.shards_dir)
    records = []
    for c, shard in zip(batch, shards):
        record = {
            "unit": c["index"],
            "config_hash": c["chash"],
            "sources": c["records"],
            "shard": shard,
            "trajectories": c["summaries"],
        }
        atomic_write_json(layout.shard_record(c["index"]), record, sync_dir=False)
        records.append(record)
    fsync_dir(layout.shards_dir)
    return records
