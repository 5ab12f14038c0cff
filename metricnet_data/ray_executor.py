"""``--executor ray``: the heavy stages (ingest, synth, eval sim) as Ray tasks on a local runtime or a cluster.

Where it runs: ``RAY_ADDRESS`` unset starts a local runtime on this machine (all its cores); ``RAY_ADDRESS=auto``
joins the runtime that ``ray start --head`` started here; ``RAY_ADDRESS=HOST:6379`` (or ``ray://HOST:10001``)
joins a cluster. The driver (the command you run) plans, sends the work, and writes every output itself:

* ingest / synth (``store.ray_units``): one task per unit. A worker converts its unit into a shard in its own
  temporary folder and returns the shard's bytes; the driver writes them under the dataset, fsyncs, renames,
  hashes and only then writes the unit's record (the order resume relies on). Workers need the *inputs* (raw
  files, scene meshes) at the same paths, but no shared output folder, and a unit's bytes are the local
  executor's bytes.
* eval sim (``evaluation.ray_runner``): one task per (episode, seed). The driver puts every episode (its scene,
  topomap images and camera) and every model once into the object store; a worker builds an episode's world once
  and keeps it for its next tasks; results come back to the driver, which writes the report.

A task that fails (an exception, a worker that dies) is recorded with its reason and the rest goes on; the
command then exits 3 and a rerun retries what failed.
"""

from __future__ import annotations

import os
from typing import Callable, Iterable, Iterator

from .store.layout import DatasetError

RAY_HINT = "pip install 'metricnet-data[ray]'"
CPUS_PER_TASK_ENV = "METRICNET_RAY_CPUS_PER_TASK"


def connect():
    """The ``ray`` module, connected to ``RAY_ADDRESS`` (or a fresh local runtime when it is unset)."""
    try:
        import ray
    except ImportError as e:
        raise DatasetError(f"--executor ray needs the optional dependency ray: {RAY_HINT}") from e
    if not ray.is_initialized():
        address = os.environ.get("RAY_ADDRESS") or None
        try:
            ray.init(address=address, ignore_reinit_error=True, include_dashboard=False, log_to_driver=True)
        except ConnectionError as e:
            raise DatasetError(f"RAY_ADDRESS={address}: no Ray cluster answers there ({e}); start one with "
                               "`ray start --head` or unset RAY_ADDRESS for a local runtime") from e
    return ray


def cpus_per_task() -> int:
    """CPUs each task reserves (``METRICNET_RAY_CPUS_PER_TASK``, default 1): its renderer's thread count."""
    try:
        n = int(os.environ.get(CPUS_PER_TASK_ENV, "1"))
    except ValueError as e:
        raise DatasetError(f"{CPUS_PER_TASK_ENV} must be a whole number of CPUs") from e
    if n < 1:
        raise DatasetError(f"{CPUS_PER_TASK_ENV} must be at least 1")
    return n


def cluster_cpus(ray) -> int:
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


def reason(exc: BaseException) -> str:
    """One line for a failed task: the exception type and its first line (Ray wraps the worker's traceback)."""
    cause = getattr(exc, "cause", None) or exc
    text = str(cause).strip().splitlines()
    return f"{type(cause).__name__}: {text[-1] if text else ''}".strip()


def as_completed(ray, tasks: Iterable, submit: Callable, window: int) -> Iterator[tuple[object, object, BaseException | None]]:
    """Submit ``submit(task)`` for every task, at most ``window`` in flight (backpressure on the object store),
    and yield ``(task, result, None)`` or ``(task, None, error)`` in completion order."""
    it = iter(tasks)
    pending: dict = {}

    def top_up():
        while len(pending) < window:
            try:
                t = next(it)
            except StopIteration:
                return
            pending[submit(t)] = t

    top_up()
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        task = pending.pop(ready[0])
        try:
            result, err = ray.get(ready[0]), None
        except Exception as e:  # a task that raised, or a worker that died: recorded by the caller
            result, err = None, e
        top_up()
        yield task, result, err
