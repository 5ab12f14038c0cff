"""The demo's plan: what each stage is asked to do, without running it."""

from pathlib import Path

import pytest

from metricnet_data.demo import PROFILES, plan


def _eval_args(stages) -> list[list[str]]:
    return [[str(a) for a in s.args] for s in stages if s.args[:2] == ["eval", "sim"]]


def _opt(args: list[str], name: str) -> str:
    return args[args.index(name) + 1]


@pytest.mark.parametrize("profile", ["default", "small", "full"])
def test_lockstep_groups_follow_the_profile_not_the_workers(profile):
    """Every evaluation runs as the profile's slices of the episodes, each one process of one worker running
    lockstep groups of the profile's size: the same commands whatever --workers is (so the demo's results do not
    depend on it), and in the default each slice's 24 units are one whole group."""
    by_workers = {w: _eval_args(plan(Path("out"), w, profile=profile)) for w in (1, 2, 5)}
    assert by_workers[1] == by_workers[2] == by_workers[5]
    p = PROFILES[profile]
    k = p["eval_slices"]
    args = by_workers[2]
    assert len(args) == 3 * k
    assert {_opt(a, "--batch-runs") for a in args} == {str(p["batch_runs"])}
    assert {_opt(a, "--workers") for a in args} == {"1"}
    assert sorted((_opt(a, "--out"), _opt(a, "--shard-index"), _opt(a, "--num-shards")) for a in args) == sorted(
        (f"out/eval/{name}-{i}", str(i), str(k)) for name in ("oracle", "policies", "guided") for i in range(k))
    for a in args:
        units = p["bench_trajectories"] * int(_opt(a, "--seeds")) // k
        if profile != "small":
            assert units == p["batch_runs"]


def test_the_queue_holds_the_evaluations_and_reports_at_most_workers_at_a_time():
    """The evaluations' slices (the costliest first) and the reports share one queue of --workers slots; the
    combined table reads every slice."""
    for w in (1, 3):
        stages = plan(Path("out"), w)
        queue = [s for s in stages if s.group == "queue"]
        assert {s.slots for s in queue} == {w}
        assert [s.args[0] for s in queue] == ["eval"] * 6 + ["verify"] + ["report"] * 5
        assert "NaviDiffusor" in queue[0].name
        combine = [s for s in stages if s.args[:2] == ["eval", "combine"]]
        assert len(combine) == 1 and stages.index(combine[0]) > stages.index(queue[-1])
        ins = [str(a) for a in combine[0].args[2:combine[0].args.index("--out")]]
        assert sorted(ins) == sorted(_opt([str(a) for a in s.args], "--out") for s in queue if s.args[0] == "eval")


_FAKE = r"""
import fcntl, json, sys, time
from pathlib import Path
out, rc = Path(sys.argv[1]), int(sys.argv[2])
book = out.parent / "book.json"
def change(d):
    with open(out.parent / "lock", "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        b = json.loads(book.read_text()) if book.exists() else {"now": 0, "max": 0, "order": []}
        b["now"] += d
        b["max"] = max(b["max"], b["now"])
        if d > 0:
            b["order"].append(out.name)
        book.write_text(json.dumps(b))
change(1)
time.sleep(0.3)
change(-1)
sys.exit(rc)
"""


def _fake_queue(tmp_path, monkeypatch, codes, slots):
    import sys

    from metricnet_data import demo

    monkeypatch.setattr(demo, "_cli", lambda *a: [sys.executable, "-c", _FAKE, str(a[a.index("--out") + 1]),
                                                   str(a[a.index("--rc") + 1])])
    started, popen = [], demo.subprocess.Popen

    def record(cmd, **kw):
        started.append(Path(cmd[3]).name)
        return popen(cmd, **kw)

    monkeypatch.setattr(demo.subprocess, "Popen", record)
    stages = [demo.Stage(f"s{i}", ["x", "--rc", rc, "--out", tmp_path / f"s{i}"], group="queue", slots=slots)
              for i, rc in enumerate(codes)]
    rc = demo._run_stages(stages, {})
    book = __import__("json").loads((tmp_path / "book.json").read_text())
    book["order"] = started  # the order the queue started them in
    return rc, stages, book


def test_a_queued_group_runs_at_most_its_slots_at_once_in_plan_order(tmp_path, monkeypatch):
    rc, stages, book = _fake_queue(tmp_path, monkeypatch, [0, 0, 3, 0, 0], slots=2)
    assert rc == 0 and [s.status for s in stages] == ["ok"] * 2 + ["ok (some sources rejected)"] + ["ok"] * 2
    assert book["max"] <= 2 and book["order"] == [f"s{i}" for i in range(5)]
    assert all((tmp_path / f"s{i}.log").exists() for i in range(5))  # each stage's output beside its folder


def test_after_a_failure_no_further_stage_of_the_queue_starts(tmp_path, monkeypatch):
    rc, stages, book = _fake_queue(tmp_path, monkeypatch, [0, 5, 0, 0], slots=1)
    assert rc == 5 and [s.status for s in stages] == ["ok", "failed (exit 5)", "pending", "pending"]
    assert book["order"] == ["s0", "s1"]


def test_every_stage_of_a_queue_gets_its_own_status_and_resume_marker(tmp_path, monkeypatch):
    """A stage that ends after another failed is still marked (its status, and DONE for an evaluation slice)."""
    import sys

    from metricnet_data import demo

    slow = _FAKE.replace("time.sleep(0.3)", "time.sleep(0.3 if rc else 1.5)")
    monkeypatch.setattr(demo, "_cli", lambda *a: [sys.executable, "-c", slow, str(a[a.index("--out") + 1]),
                                                   str(a[a.index("--rc") + 1])])
    stages = [demo.Stage(f"s{i}", ["eval", "sim", "--rc", rc, "--out", tmp_path / f"s{i}"], group="queue", slots=2)
              for i, rc in enumerate([0, 4, 0])]
    for s in stages:
        (tmp_path / s.name).mkdir()
    assert demo._run_stages(stages, {}) == 4
    assert [s.status for s in stages] == ["ok", "failed (exit 4)", "pending"]
    assert (tmp_path / "s0" / "DONE").exists() and not (tmp_path / "s1" / "DONE").exists()
