"""The frozen-encoder feature cache: every frame of a dataset encoded once, beside its shards.

When a recipe's image encoder is frozen (``model.features`` in the CPU recipes), decoding a JPEG and running the
encoder is the same work at every epoch and for every sample that shows the frame. The cache does it once::

    DATASET/features/<key>/spec.json           the FeatureSpec (encoder, weights sha256, preprocessing) + key
    DATASET/features/<key>/part-00000.npy      float16 (frames of the shard, C, h, w), trajectories in shard order
    DATASET/features/<key>/part-00000.json     {"file", "bytes", "sha256", "trajectories": {traj_id: [row, count]}}

``key`` is the first 16 hex digits of the sha256 of the spec's canonical JSON, so another encoder, weight file,
input size or preprocessing version is another cache, never a stale one. Each shard's array is written to a
temporary name, fsynced and renamed, and its record is written after it: a killed build leaves whole shards or
nothing, and a rerun encodes only the shards without a record. ``metricnet-data verify`` re-hashes every cache.

Frames are encoded in batches by the frozen encoder's runtime (``models.encoders.runtime``: ONNX Runtime when
installed), the batches spread over every core with threads, each runtime call on one intra-op thread. The
shards to encode form one stream of batches, so the cores stay busy across a shard's end, and a writer thread
saves shard k's features (fsync, sha256, record) while shard k + 1 encodes. Each shard's batches are cut from
its first frame by a rule of the input size alone and each call is deterministic, so the same command gives the
same bytes on any number of threads or ``workers``; the cached features equal those that
:meth:`FrameEncoder.encode_rgb` computes on the fly within one float16 ulp per value (tested; bit for bit with
ONNX Runtime, whose output does not depend on the batch).

Where the parts live: what a feature is a function of (``FeatureSpec``) and the encoder in
``models.encoders.frame_encoder``, the cache's folder, reader and check in ``store.feature_cache`` (reached
through ``store.dataset.Dataset.feature_store``); this module builds caches.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
import torch

from ..models.encoders.frame_encoder import FrameEncoder
from ..models.encoders.runtime import available_threads
from ..store.dataset import Dataset, open_dataset
from ..store.feature_cache import cache_dir, record_current
from ..store.layout import DatasetError, FolderLock, atomic_write_json, file_sha256, fsync_dir


def feature_config(model_cfg: dict) -> dict | None:
    """The ``features`` block of a recipe's model settings (None: the recipe encodes images itself)."""
    f = (model_cfg or {}).get("features")
    return dict(f) if f else None


def build_cache(root: str | Path, encoder: FrameEncoder, say=None, progress: bool = True, force: bool = False,
                workers: int = 1) -> Path:
    """Encode every frame of the dataset ``root`` not yet cached; returns the cache folder. Resumable.

    ``force`` re-encodes every shard (a damaged cache that ``verify`` reports). One process encodes on every
    core with threads; ``workers`` > 1 encodes shards in that many processes, the cores shared out between them:
    the same bytes either way (tested)."""
    root = Path(root)
    ds = open_dataset(root, any_version=True, incomplete="an incomplete dataset cannot be cached; rerun the "
                                                          "command that writes it")
    spec = encoder.spec
    out = cache_dir(root, spec)
    out.mkdir(parents=True, exist_ok=True)
    if force:
        for sh in ds.shards:
            (out / (Path(sh["file"]).stem + ".json")).unlink(missing_ok=True)
    todo = [sh for sh in ds.shards if not record_current(out, sh)]
    if not todo:
        return out
    threads = torch.get_num_threads()
    # parallelism comes from concurrent batches, each on one intra-op thread (torch's setting matters to the torch
    # fallback: intra-op threads collapse to a crawl when the cores are shared, 24 frames/s on 1 thread vs 0.3 on 2)
    torch.set_num_threads(1)
    try:
        return _build(ds, encoder, out, spec, todo, say, max(1, int(workers)))
    finally:
        torch.set_num_threads(threads)


_WORKER_ENCODERS: dict = {}


def _encode_shard_job(job) -> int:
    """One shard in a worker process (its own encoder and reader); returns the frames encoded."""
    ds, enc_args, out, sh, threads = job
    torch.set_num_threads(1)
    if enc_args not in _WORKER_ENCODERS:
        _WORKER_ENCODERS[enc_args] = FrameEncoder(*enc_args)
    reader = ds.reader(max_open=1)
    try:
        return _encode_shards(ds, _WORKER_ENCODERS[enc_args], Path(out), reader, [sh], threads=threads)
    finally:
        reader.close() if hasattr(reader, "close") else None


def _chunks(items: Iterable, size: int) -> Iterator[tuple[int, list]]:
    """(position of the first, items) in runs of ``size`` (the last shorter)."""
    chunk, start, n = [], 0, 0
    for it in items:
        chunk.append(it)
        n += 1
        if len(chunk) == size:
            yield start, chunk
            chunk, start = [], n
    if chunk:
        yield start, chunk


def _encode_shards(ds: Dataset, encoder, out, reader, shards, advance=None, threads: int = 1) -> int:
    """Encode the frames of ``shards`` (those without a current record) as one ordered stream of batches on
    ``threads`` threads; each shard's features and record are written (atomically) by a writer thread as soon as
    its last batch is encoded. Returns the frames encoded."""
    from concurrent.futures import ThreadPoolExecutor

    from ..models.encoders.frame_encoder import FrameDecodeError
    from ..models.encoders.runtime import map_ordered

    todo = []  # (shard entry, poses, {traj_id: [row, count]}, first row of each trajectory, frames)
    for sh in shards:
        if record_current(out, sh):
            continue
        poses = ds.poses(sh["file"])
        index, starts, row = {}, [], 0
        for tp in poses:
            index[tp.traj_id] = [row, tp.num_frames]
            starts.append(row)
            row += tp.num_frames
        todo.append((sh, poses, index, starts, row))
    if not todo:
        return 0

    def batches():
        for k, (sh, poses, _index, _starts, _rows) in enumerate(todo):
            jpegs = (data for tp in poses for data in reader.jpegs(sh["file"], tp.traj_id, range(tp.num_frames)))
            for start, chunk in _chunks(jpegs, encoder.batch_frames()):
                yield k, start, chunk

    def job(item):
        k, start, chunk = item
        try:
            return k, start, encoder.encode_jpegs(chunk, start)
        except FrameDecodeError as e:
            sh, poses, _index, starts, _rows = todo[k]
            j = int(np.searchsorted(starts, e.index, side="right")) - 1
            raise DatasetError(f"{ds.shard_path(sh['file'])}: trajectory {poses[j].traj_id}, frame "
                               f"{e.index - starts[j]}: {e}; run `metricnet-data verify {ds.root}`") from e

    def short(k: int, got: int) -> DatasetError:
        sh, _poses, _index, _starts, rows = todo[k]
        return DatasetError(f"{ds.shard_path(sh['file'])}: {got} frames read, its trajectories list {rows}; run "
                            f"`metricnet-data verify {ds.root}`")

    threads = threads if getattr(encoder.runtime, "concurrent", False) else 1
    encoded = 0
    with ThreadPoolExecutor(1, thread_name_prefix="feature-writer") as writer:
        writes: list = []

        def write(k: int, arr: np.ndarray) -> None:
            if writes:
                writes[-1].result()  # one shard's write in flight at a time (bounded memory); its error raised
            writes.append(writer.submit(_write_features, ds, out, todo[k][0], arr, todo[k][2]))

        for k, item in enumerate(todo):
            if item[4] == 0:  # a shard without frames: an empty array and its record
                write(k, np.zeros((0, 0), dtype=np.float16))
        arr, cur, filled = None, -1, 0
        for k, start, feats in map_ordered(job, batches(), threads):
            rows = todo[k][4]
            if k != cur:
                if cur >= 0 and filled != todo[cur][4]:
                    raise short(cur, filled)
                arr, cur, filled = np.empty((rows, *feats.shape[1:]), dtype=np.float16), k, 0
            if start != filled or start + len(feats) > rows:
                raise short(k, start + len(feats))
            arr[start:start + len(feats)] = feats
            filled += len(feats)
            if advance is not None:
                advance(len(feats))
            if filled == rows:
                write(k, arr)
                encoded += rows
        if cur >= 0 and filled != todo[cur][4]:
            raise short(cur, filled)
        for w in writes:
            w.result()
    return encoded


def _write_features(ds: Dataset, out: Path, sh: dict, arr: np.ndarray, index: dict) -> None:
    """One shard's features to ``part-NNNNN.npy`` (fsynced, renamed), then its record; a failed write (a full
    disk) is a DatasetError naming the shard and the cache folder, and leaves that shard without a record."""
    name = sh["file"]
    final = out / (Path(name).stem + ".npy")
    tmp = final.with_name(final.name + f".tmp{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            np.save(f, arr, allow_pickle=False)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, final)
        fsync_dir(out)
        atomic_write_json(out / (Path(name).stem + ".json"),
                          {"file": final.name, "bytes": final.stat().st_size, "sha256": file_sha256(final),
                           "shape": list(arr.shape), "shard_sha256": sh.get("sha256"), "trajectories": index})
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise DatasetError(f"{out}: writing the features of {ds.shard_path(name)} failed "
                           f"({e.strerror or type(e).__name__}); the shards cached before it are kept, a rerun "
                           "resumes") from None


def _build(ds: Dataset, encoder, out, spec, todo, say, workers: int = 1):
    from ..progress import bar

    import time

    root = ds.root

    lock = FolderLock(out / ".lock")
    for waited in range(7200):  # another process building the same cache (a second rank, a second user): wait
        try:
            lock.acquire()
            break
        except DatasetError:
            if waited == 0 and say:
                say(f"{out}: another process is building this cache; waiting for it")
            time.sleep(0.5)
    else:
        raise DatasetError(f"{out}: the cache lock was held for an hour; delete {out / '.lock'} if its process is gone")
    try:
        todo = [sh for sh in todo if not record_current(out, sh)]  # what the other process did not do
        atomic_write_json(out / "spec.json", dict(spec.to_dict(), key=spec.key))
        reader = ds.reader(max_open=2)
        total = sum(int(sh.get("frames", 0)) for sh in todo)
        if say:
            say(f"caching {spec.encoder} features of {root} ({total} frames) in {out}"
                + (f" with {workers} worker processes" if workers > 1 and len(todo) > 1 else ""))
        with bar(f"features {root.name}", total=total) as b:
            if workers > 1 and len(todo) > 1:
                import multiprocessing as mp
                from concurrent.futures import ProcessPoolExecutor

                enc_args = (spec.encoder, tuple(spec.input_size), getattr(encoder, "weights_file", None), spec.layer,
                            spec.is_mirrored)
                per = max(1, available_threads() // min(workers, len(todo)))  # the cores shared out
                jobs = [(ds, enc_args, str(out), sh, per) for sh in todo]
                from concurrent.futures.process import BrokenProcessPool

                from ..executor import die_with_parent

                try:
                    with ProcessPoolExecutor(min(workers, len(todo)), mp_context=mp.get_context("spawn"),
                                             initializer=die_with_parent, initargs=(os.getpid(),)) as pool:
                        for n in pool.map(_encode_shard_job, jobs):
                            if b is not None:
                                b.advance(n)
                except BrokenProcessPool:
                    raise DatasetError(f"{out}: a feature worker process was killed (out of memory, or kill -9); "
                                       f"the shards it finished are kept: rerun `metricnet-data features` (it "
                                       f"resumes), with fewer --workers if memory is short") from None
            else:
                _encode_shards(ds, encoder, out, reader, todo, advance=(b.advance if b is not None else None),
                               threads=available_threads())
        reader.close() if hasattr(reader, "close") else None
    finally:
        lock.release()
    return out


