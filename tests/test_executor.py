"""``metricnet_data.executor.run_tasks``: one outcome per task, the same results in this process and over a pool,
errors handed back, a worker that dies named (Ray: tests/test_ray_executor.py)."""

from __future__ import annotations

import os
import signal

import pytest

from metricnet_data.executor import WorkerLost, run_tasks
from metricnet_data.store.layout import DatasetError


def square_plus(x: int, k: int) -> int:
    if x == 3:
        raise ValueError("three is refused")
    return x * x + k


def die_on_two(x: int) -> int:
    if x == 2:
        os.kill(os.getpid(), signal.SIGKILL)  # what the out-of-memory killer does
    return x


def _by_task(outcomes):
    return {o.task: (o.result, type(o.error).__name__ if o.error else None) for o in outcomes}


@pytest.mark.parametrize("workers,isolate", [(1, False), (2, False), (2, True)])
def test_results_and_errors_do_not_depend_on_how_tasks_run(workers, isolate):
    got = _by_task(run_tasks(square_plus, range(5), (10,), workers=workers, start="fork", isolate=isolate))
    assert got == {0: (10, None), 1: (11, None), 2: (14, None), 3: (None, "ValueError"), 4: (26, None)}


def test_a_worker_that_dies_is_named_and_the_others_complete():
    out = list(run_tasks(die_on_two, [0, 1, 2, 3], workers=2, start="fork", isolate=True))
    assert sorted(o.task for o in out) == [0, 1, 2, 3]
    lost = [o for o in out if o.error is not None]
    assert [o.task for o in lost] == [2] and isinstance(lost[0].error, WorkerLost)
    assert lost[0].error.exitcode == -signal.SIGKILL
    assert sorted(o.result for o in out if o.error is None) == [0, 1, 3]


def test_a_broken_pool_reports_worker_lost():
    out = list(run_tasks(die_on_two, [0, 1, 2, 3], workers=2, start="fork"))
    assert len(out) == 4 and any(isinstance(o.error, WorkerLost) for o in out)


def test_unknown_executor_and_no_tasks():
    with pytest.raises(DatasetError, match="unknown executor 'dask'"):
        run_tasks(square_plus, [1], (0,), executor="dask")
    assert list(run_tasks(square_plus, [], (0,), workers=4)) == []
