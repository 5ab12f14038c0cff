"""The store's units as Ray tasks (``--executor ray`` for ingest and synth; see ``metricnet_data.executor``).

A worker runs :func:`units.convert_unit` into a temporary folder of its own and returns the record it made
and the shard's bytes; the driver writes the bytes under the dataset's temporary shard name and runs
:func:`units.commit_units` (fsync, sha256, rename, then the record) through a :class:`units.Committer`, so that
receiving the next results overlaps the disk. HDF5 shards hold no path, so the bytes are those of the local executor.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

from .layout import tmp_path_for
from .units import Committer, convert_unit


def convert_elsewhere(item: tuple[int, list], read_fn, cfg: dict, chash: str, threads: int) -> tuple[dict, bytes]:
    """(the unit's conversion result, the shard file's bytes), made in a temporary folder of this worker;
    ``item`` is (unit index, its sources)."""
    index, sources = item
    os.environ["METRICNET_RENDER_THREADS"] = str(int(threads))  # synth's renderer: the CPUs this task reserved
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    work = tempfile.mkdtemp(prefix=f"metricnet-unit-{index:05d}-")
    try:
        converted = convert_unit(index, sources, read_fn, cfg, work, chash)
        data = Path(converted["tmp"]).read_bytes()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return converted, data


def _write_here(converted: dict, data: bytes, layout) -> dict:
    """The shard's bytes under the dataset's temporary name (committed later); the conversion result for it."""
    final = layout.shard(converted["index"])
    tmp = tmp_path_for(final)
    layout.shards_dir.mkdir(parents=True, exist_ok=True)
    with open(tmp, "wb") as f:
        f.write(data)
    return dict(converted, root=str(layout.root), tmp=str(tmp), final=str(final))


def execute_ray(todo: list[int], units: list, read_fn, cfg: dict, layout, chash: str, advance) -> list[dict]:
    """Run the units ``todo`` on Ray; returns the failed ones ({unit, sources, reason}), the rest committed."""
    from ..executor import cpus_per_task, reason, run_tasks

    failed: list[dict] = []
    with Committer(advance) as committer:  # a driver-side disk error stops the run (as in the local executor)
        for o in run_tasks(convert_elsewhere, [(i, units[i]) for i in todo], (read_fn, cfg, chash, cpus_per_task()),
                           executor="ray", window_per_cpu=2):
            i = o.task[0]
            if o.error is not None:
                failed.append({"unit": i, "sources": [s.key for s in units[i]], "reason": reason(o.error)})
                advance()
                continue
            committer.submit(_write_here(o.result[0], o.result[1], layout))
    return failed
