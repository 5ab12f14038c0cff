"""Units in, results out, failures recorded: the one way the heavy stages (ingest, synth, eval sim) run
independent tasks, in this process, over a local process pool (``--workers N``) or as Ray tasks
(``--executor ray``).

:func:`run_tasks` calls ``fn(task, *args)`` for every task and yields one :class:`Outcome` per task in
completion order: its result, or the exception it raised (a worker that died is a :class:`WorkerLost`). What a
result means, how failures are recorded and in which order results are kept is the caller's: the dataset builder
(``store/builder.py``, ``store/ray_units.py``) commits shards and records failed units; the benchmark
(``evaluation/runner.py``, ``evaluation/ray_runner.py``) sorts the episodes' results and lists failed units.
Results never depend on the executor or the number of workers: every task is a pure function of its inputs.

Where Ray runs: ``RAY_ADDRESS`` unset starts a local runtime on this machine (all its cores); ``RAY_ADDRESS=auto``
joins the runtime that ``ray start --head`` started here; ``RAY_ADDRESS=HOST:6379`` (or ``ray://HOST:10001``)
joins a cluster. The driver (the command you run) plans, sends the work, and writes every output itself: each
of ``args`` goes into the object store once, not once per task; a task that fails (an exception, a worker that
dies) is retried once, then recorded with its reason while the rest goes on; the command then exits 3 and a
rerun retries what failed.

Local pool workers end when the process that started them ends, even by kill -9 (:func:`die_with_parent`).
"""

from __future__ import annotations

import os
from concurrent.futures import ProcessPoolExecutor, as_completed as futures_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator, Sequence

from .store.layout import DatasetError

EXECUTORS = ("local", "ray")
RAY_HINT = "pip install 'metricnet-data[ray]'"
CPUS_PER_TASK_ENV = "METRICNET_RAY_CPUS_PER_TASK"


class WorkerLost(RuntimeError):
    """The worker process running a task died (the out-of-memory killer, kill -9) or the pool it was in broke.

    ``exitcode``: the dead process's status when known (negative: the signal), else None."""

    def __init__(self, message: str, exitcode: int | None = None):
        super().__init__(message)
        self.exitcode = exitcode


@dataclass
class Outcome:
    """One task's end: ``result`` when it returned, ``error`` (the exception) when it did not."""

    task: Any
    result: Any = None
    error: BaseException | None = None


def run_tasks(fn: Callable, tasks: Sequence, args: tuple = (), *, executor: str = "local", workers: int = 1,
              start: str = "spawn", initializer: Callable | None = None, isolate: bool = False,
              window_per_cpu: int = 4) -> Iterator[Outcome]:
    """``fn(task, *args)`` for every task of ``tasks``; one :class:`Outcome` each, in completion order.

    ``executor="local"``: in this process when ``workers`` <= 1 or there is one task, else over a pool of
    ``workers`` processes started by ``start`` (spawn, fork or forkserver), each running ``initializer()`` first;
    ``isolate=True`` runs each task in a process of its own instead (at most ``workers`` at once), so a task whose
    process dies is known. ``executor="ray"``: a Ray task each (``METRICNET_RAY_CPUS_PER_TASK`` CPUs), at most
    ``window_per_cpu`` x the cluster's CPUs in flight."""
    if executor not in EXECUTORS:
        raise DatasetError(f"unknown executor {executor!r} (local or ray)")
    tasks = list(tasks)
    if not tasks:
        return iter(())
    if executor == "ray":
        return _ray(fn, tasks, args, window_per_cpu)
    if isolate:
        return _isolated(fn, tasks, args, max(1, workers), start, initializer)
    if workers <= 1 or len(tasks) == 1:
        return _here(fn, tasks, args)
    return _pool(fn, tasks, args, workers, start, initializer)


def _here(fn, tasks, args) -> Iterator[Outcome]:
    for t in tasks:
        try:
            yield Outcome(t, fn(t, *args))
        except Exception as e:  # noqa: BLE001 - handed to the caller, which records or re-raises it
            yield Outcome(t, error=e)


def _start_worker(parent: int, initializer: Callable | None) -> None:  # pragma: no cover - in a worker
    die_with_parent(parent)
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if initializer is not None:
        initializer()


def _pool(fn, tasks, args, workers, start, initializer) -> Iterator[Outcome]:
    import multiprocessing as mp

    with ProcessPoolExecutor(max_workers=min(workers, len(tasks)), mp_context=mp.get_context(start),
                             initializer=_start_worker, initargs=(os.getpid(), initializer)) as pool:
        futs = {pool.submit(fn, t, *args): t for t in tasks}
        for f in futures_completed(futs):
            try:
                yield Outcome(futs[f], f.result())
            except BrokenProcessPool:
                yield Outcome(futs[f], error=WorkerLost("a worker process of the pool was killed (out of memory, or "
                                                         "kill -9); the tasks it held are lost"))
            except Exception as e:  # noqa: BLE001 - handed to the caller
                yield Outcome(futs[f], error=e)


def _run_alone(parent: int, conn, initializer, fn, task, args) -> None:  # pragma: no cover - in a child
    _start_worker(parent, initializer)
    try:
        msg = (True, fn(task, *args))
    except Exception as e:  # noqa: BLE001 - sent to the parent
        msg = (False, e)
    try:
        conn.send(msg)
    except Exception as e:  # noqa: BLE001 - a result or an exception that does not pickle
        conn.send((False, RuntimeError(f"{type(e).__name__}: {e}")))
    conn.close()


def _isolated(fn, tasks, args, workers, start, initializer) -> Iterator[Outcome]:
    import multiprocessing as mp

    ctx = mp.get_context(start)
    pending, running = list(tasks), []
    while pending or running:
        while pending and len(running) < workers:
            t = pending.pop(0)
            recv, send = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_run_alone, args=(os.getpid(), send, initializer, fn, t, args), daemon=True)
            proc.start()
            send.close()  # the child holds the only write end: its death reads as end of file
            running.append((proc, t, recv))
        for item in list(running):
            proc, t, recv = item
            if not recv.poll(0.05 / max(1, len(running))):
                continue
            try:
                ok, value = recv.recv()
            except EOFError:
                ok, value = None, None
            proc.join()
            recv.close()
            running.remove(item)
            if ok is None:
                code = proc.exitcode
                yield Outcome(t, error=WorkerLost(f"its worker process died (exit status {code})", code))
            else:
                yield Outcome(t, value) if ok else Outcome(t, error=value)


def _ray(fn, tasks, args, window_per_cpu) -> Iterator[Outcome]:
    ray = connect()
    cpus = cpus_per_task()
    remote = ray.remote(num_cpus=cpus, max_retries=1)(fn)  # a lost worker: retried once
    refs = [ray.put(a) for a in args]  # once, not once per task
    window = max(2, window_per_cpu * cluster_cpus(ray) // cpus)
    for t, result, err in as_completed(ray, tasks, lambda t: remote.remote(t, *refs), window):
        yield Outcome(t, result, err)


def die_with_parent(parent: int) -> None:
    """Pool-worker initializer (every process pool's: ingest, ``features``, ``eval sim``): the worker ends when
    the process that started it ends, even by kill -9.

    Linux: the kernel sends SIGKILL on the parent's death (prctl PR_SET_PDEATHSIG); elsewhere, and as a
    second guard, a daemon thread exits as soon as the parent pid changes (the worker was re-parented)."""
    import signal
    import threading
    import time

    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # the parent died before prctl took effect
        os._exit(1)

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(0.5)

    threading.Thread(target=watch, daemon=True, name="parent-watch").start()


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
