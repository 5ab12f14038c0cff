"""The closed loop on a small procedural benchmark (real format v1, real renderer and navigable grid)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest


SIZE = 48


def make_benchmark(path: Path, episodes: int = 3, size: int = SIZE, seed: int = 0) -> Path:
    """A small benchmark written by the real producer: `metricnet-data synth --purpose benchmark`."""
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app

    res = CliRunner().invoke(app, ["synth", "--scenes", "procedural", "--purpose", "benchmark", "--trajectories",
                                   str(episodes), "--per-scene", "1", "--image-size", f"{size}x{size}", "--seed", str(seed),
                                   "--out", str(path)])
    assert res.exit_code == 0, res.output
    return path


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> Path:
    return make_benchmark(tmp_path_factory.mktemp("eval") / "bench")


def test_episodes_load(bench):
    from metricnet_data.evaluation.episodes import load_episodes

    eps = load_episodes(bench)
    assert len(eps) == 3 and [e.episode_id for e in eps] == sorted(e.episode_id for e in eps)
    for e in eps:
        assert e.length >= 7.0 and abs(e.spacing - 0.25) < 0.02
        assert e.scene["kind"] == "procedural"
        assert np.allclose(e.start[:2], e.positions[0])
        imgs = e.images(size=(32, 32))
        assert len(imgs) == e.num_nodes and imgs[0].shape == (32, 32, 3)


def test_oracle_position_reaches_goals_and_beats_constant_velocity(bench):
    from metricnet_data.evaluation.conditions import Condition, LoopConfig
    from metricnet_data.evaluation.runner import run_benchmark

    from metricnet_data.evaluation.episodes import load_episodes

    ids = [e.episode_id for e in load_episodes(bench)]
    best = Condition("oracle", "oracle", "position")
    base = Condition("oracle", "constant", "velocity")
    # equal step budget (each step = one policy call and one control period): 150 steps of v_max / f = 0.05 m
    # cover at most 7.5 m, less than any topomap; metric waypoints executed in full cover ~1 m per step
    cfg = LoopConfig(max_steps=150)
    res = run_benchmark(bench, ids, [0, 1], [best, base], cfg, workers=1, render_size=(32, 32))
    a = [r for r in res if r.condition == best]
    b = [r for r in res if r.condition == base]
    assert len(a) == len(b) == 6
    assert np.mean([r.fraction for r in a]) >= 0.95
    assert sum(r.success for r in a) >= 5
    assert np.mean([r.fraction for r in a]) > np.mean([r.fraction for r in b])
    # same episode and seed: identical results when run again (determinism)
    again = run_benchmark(bench, ids[:1], [0], [best], cfg, workers=1, render_size=(32, 32))
    assert again[0].fraction == a[0].fraction and np.array_equal(again[0].path, a[0].path)


class TinyDiffusionPolicy:
    """A stand-in for a trained policy with the models' sampling protocol: a few denoising steps from noise
    towards a straight path ahead, calling ``guidance(waypoints, i, n)`` and subtracting its correction."""

    def __init__(self, steps: int = 4):
        import torch

        self.steps = steps
        self.target = torch.stack([torch.arange(1, 9, dtype=torch.float32), torch.zeros(8)], 1)
        self.calls = 0  # corrections the guidance returned
        self.samples = 0  # sample() calls

    def sample(self, context, goal, num_samples, guidance=None, generator=None):
        import torch

        self.samples += 1

        assert len(context) == 4 and context[-1].dtype == np.uint8
        x = torch.randn((num_samples, 8, 2), generator=generator) * 1.5 + self.target
        for i in range(self.steps):
            x = x + 0.5 * (self.target - x)
            if guidance is not None:
                c = guidance(x.clone(), i, self.steps)
                if c is not None:
                    self.calls += 1
                    x = x - c
        return x.numpy()


class FixedScale:
    def predict(self, frame, waypoints_norm):
        assert frame.ndim == 3
        return np.full(len(waypoints_norm), 0.25, dtype=np.float32)


def test_metricnav_runs_end_to_end_with_sim_depth(bench):
    from metricnet_data.evaluation.closed_loop import run_episode
    from metricnet_data.evaluation.conditions import Condition, LoopConfig
    from metricnet_data.evaluation.controllers import NetworkScale
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.metricnav import MetricNavConfig
    from metricnet_data.evaluation.sim_world import SimWorld

    ep = load_episodes(bench)[0]
    world = SimWorld(ep, render_size=(32, 32))
    topo = ep.images(size=(32, 32))
    cfg = LoopConfig(max_steps=6, metricnav=MetricNavConfig(num_samples=12), depth_source="sim")
    out, calls = {}, {}
    for g in ("metricnav", "navidiffusor", "none"):
        pol = TinyDiffusionPolicy()
        r = run_episode(ep, world, topo, Condition("tiny", "scalenet:x", "position", g), cfg, seed=1,
                        camera=world.camera, policy=pol, scale=NetworkScale(FixedScale()))
        assert r.num_nodes == len(topo) and 0 <= r.start_index <= r.reached_index < r.num_nodes
        reachable = max(r.num_nodes - 1 - r.start_index, 1)  # the nodes past those reached at the spawn
        assert r.fraction == pytest.approx((r.reached_index - r.start_index) / reachable)
        assert r.steps == cfg.max_steps or r.collided or r.success  # it stops early only for a reason
        assert r.path is not None and len(r.path) > r.steps  # the spawn plus at least one pose per step
        assert pol.samples >= r.steps  # at least one policy query per step
        out[g], calls[g] = r, (pol.calls, pol.samples, r.steps)
    # (corrections returned, sample() calls, steps). MetricNav samples twice a step (unguided, then guided in the
    # last guided_steps of its 4 denoising steps); NaviDiffusor once, guided at every step from timestep 6 on (all
    # 4 here); no guidance, no correction
    k = MetricNavConfig().guided_steps
    s = {g: r.steps for g, r in out.items()}
    assert calls == {"metricnav": (s["metricnav"] * k, 2 * s["metricnav"], s["metricnav"]),
                     "navidiffusor": (4 * s["navidiffusor"], s["navidiffusor"], s["navidiffusor"]),
                     "none": (0, s["none"], s["none"])}
    r2 = run_episode(ep, world, topo, Condition("tiny", "scalenet:x", "position", "metricnav"), cfg, seed=1,
                     camera=world.camera, policy=TinyDiffusionPolicy(), scale=NetworkScale(FixedScale()))
    assert np.array_equal(r2.path, out["metricnav"].path)


def test_exploration_scores_distance(bench):
    from metricnet_data.evaluation.conditions import Condition, LoopConfig
    from metricnet_data.evaluation.runner import run_benchmark

    from metricnet_data.evaluation.episodes import load_episodes

    eid = load_episodes(bench)[1].episode_id
    res = run_benchmark(bench, [eid], [0], [Condition("oracle", "oracle", "position")],
                        LoopConfig(max_steps=5, mode="exploration"), render_size=(32, 32))
    r = res[0]
    assert r.mode == "exploration" and r.steps == 5 and r.distance > 3.0


def test_cli_eval_sim_writes_report(bench, tmp_path):
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app

    out = tmp_path / "report"
    grid = ["eval", "sim", "--episodes", str(bench), "--policy", "oracle", "--scale", "oracle", "--scale", "constant",
            "--control", "position", "--control", "velocity", "--seeds", "2", "--max-steps", "40", "--limit", "2",
            "--render-size", "32", "--trajectory-plots", "1"]
    res = CliRunner().invoke(app, grid + ["--workers", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    import pandas as pd

    df = pd.read_csv(out / "results.csv")
    assert len(df) == 2 * 2 * 4
    assert set(df["condition"]) == {"oracle/oracle/position", "oracle/constant/position", "oracle/oracle/velocity",
                                    "oracle/constant/velocity"}
    table = (out / "table.md").read_text()
    assert "Vel. control" in table and "Pos. control" in table
    for f in ("boxplot_navigation.png", "index.html", "results.json"):
        assert (out / f).exists(), f
    assert len(list((out / "trajectories").glob("*.png"))) == 1
    assert (out / "boxplot_navigation.png").read_bytes()[:4] == b"\x89PNG"
    # the same inputs and seeds give the same bytes, with 1 worker as with 2: wall-clock figures live apart
    again = tmp_path / "again"
    res = CliRunner().invoke(app, grid + ["--workers", "1", "--out", str(again)])
    assert res.exit_code == 0, res.output
    for f in ("results.csv", "results.json", "table.md", "table.html"):
        assert (out / f).read_bytes() == (again / f).read_bytes(), f
    assert "seconds" not in df
    timing = json.loads((out / "timing.json").read_text())
    assert len(timing["runs"]) == len(df) and all(r["seconds"] > 0 for r in timing["runs"])
    assert set(timing["steps_per_second_per_worker"]) == {"navigation"}
    # 2 worker processes give the same numbers as one process
    from metricnet_data.evaluation.conditions import Condition, LoopConfig
    from metricnet_data.evaluation.runner import run_benchmark

    eps = sorted(df["episode"].unique())
    one = run_benchmark(bench, eps, [0, 1], [Condition("oracle", "constant", "velocity")], LoopConfig(max_steps=40),
                        workers=1, render_size=(32, 32))
    sub = df[df["condition"] == "oracle/constant/velocity"].sort_values(["episode", "seed"])
    assert [r.steps for r in one] == sub["steps"].tolist()
    assert np.allclose([r.distance for r in one], sub["distance"].to_numpy())
    # one report from two runs
    out2 = tmp_path / "report2"
    res = CliRunner().invoke(app, [
        "eval", "sim", "--episodes", str(bench), "--policy", "oracle", "--scale", "oracle", "--control", "position",
        "--metricnav", "--depth-source", "sim", "--samples", "6", "--seeds", "1", "--max-steps", "3", "--limit", "1",
        "--render-size", "32",
        "--trajectory-plots", "0", "--out", str(out2)])
    assert res.exit_code == 0, res.output
    comb = tmp_path / "combined"
    res = CliRunner().invoke(app, ["eval", "combine", str(out), str(out2), "--out", str(comb)])
    assert res.exit_code == 0, res.output
    df = pd.read_csv(comb / "results.csv")
    assert len(df) == 16 + 1 and (df["guidance"] == "metricnav").sum() == 1
    # the inputs' timings carry over, as strict JSON; a report from before timing.json gives its rows' seconds
    runs = json.loads((comb / "timing.json").read_text(), parse_constant=lambda c: pytest.fail(c))["runs"]
    assert len(runs) == 16 + 1 and all(r["seconds"] > 0 for r in runs)
    old = json.loads((out2 / "results.json").read_text())
    for row, t in zip(old["results"], json.loads((out2 / "timing.json").read_text())["runs"]):
        row["seconds"] = t["seconds"]
    (out2 / "results.json").write_text(json.dumps(old))
    (out2 / "timing.json").unlink()
    res = CliRunner().invoke(app, ["eval", "combine", str(out), str(out2), "--out", str(tmp_path / "mixed")])
    assert res.exit_code == 0, res.output
    assert "seconds" not in pd.read_csv(tmp_path / "mixed" / "results.csv")
    runs = json.loads((tmp_path / "mixed" / "timing.json").read_text(), parse_constant=lambda c: pytest.fail(c))["runs"]
    assert len(runs) == 16 + 1


def test_cli_errors_name_the_problem(tmp_path):
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app

    res = CliRunner().invoke(app, ["eval", "sim", "--episodes", str(tmp_path / "nope"), "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "nope" in res.output
    res = CliRunner().invoke(app, ["eval", "sim", "--episodes", str(tmp_path), "--scale", "bogus",
                                   "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "--scale" in res.output


@pytest.fixture(scope="module")
def small_runs(tmp_path_factory):
    from untrained_runs import make_untrained_run

    d = tmp_path_factory.mktemp("runs")
    return make_untrained_run("nomad", d / "nomad"), make_untrained_run("scalenet", d / "scalenet")


def test_trained_run_folders_in_the_loop_with_metricnav(bench, small_runs, tmp_path):
    """The real inference path: PolicyHandle (DDPM with the guidance callback) and MetricNetHandle, via the CLI."""
    import torch
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app
    from metricnet_data.models import load_policy

    nomad, scalenet = small_runs
    # guidance really changes the samples of the real policy
    pol = load_policy(nomad)
    ctx = [np.full((32, 32, 3), 90, np.uint8)] * 4
    shift = lambda wp, i, n: torch.full_like(wp, -0.5) if i == n - 1 else None  # noqa: E731
    a = pol.sample(ctx, ctx[0], 3, None, torch.Generator().manual_seed(0))
    b = pol.sample(ctx, ctx[0], 3, shift, torch.Generator().manual_seed(0))
    assert not np.allclose(a, b)

    out = tmp_path / "rep"
    res = CliRunner().invoke(app, [
        "eval", "sim", "--episodes", str(bench), "--policy", str(nomad), "--scale", f"scalenet:{scalenet}",
        "--scale", "constant", "--control", "position", "--guidance", "none", "--guidance", "metricnav",
        "--depth-source", "sim", "--samples", "6", "--seeds", "1", "--max-steps", "2", "--limit", "1", "--render-size", "32",
        "--trajectory-plots", "1", "--out", str(out)])
    assert res.exit_code == 0, res.output
    import pandas as pd

    df = pd.read_csv(out / "results.csv")
    assert len(df) == 4 and set(df["guidance"]) == {"none", "metricnav"}
    assert (df["steps"] >= 1).all()
    assert set(df[df["guidance"] == "metricnav"]["plan"]) == {"guided/6"}
    # the report's note says the K this run drew, not the paper's 40
    assert "K = 6 samples, the paper&#x27;s 40" in (out / "index.html").read_text() or \
        "K = 6 samples, the paper's 40" in (out / "index.html").read_text()


def test_flownav_run_folder_in_the_loop_with_metricnav(bench, tmp_path):
    """FlowNav (Euler sampling with the guidance callback) through the same CLI path as NoMaD."""
    import pandas as pd
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app
    from untrained_runs import make_untrained_run

    flownav = make_untrained_run("flownav", tmp_path / "flownav")
    out = tmp_path / "rep"
    res = CliRunner().invoke(app, [
        "eval", "sim", "--episodes", str(bench), "--policy", str(flownav), "--scale", "constant",
        "--control", "velocity", "--guidance", "metricnav", "--depth-source", "sim", "--samples", "4",
        "--seeds", "1", "--max-steps", "2", "--limit", "1", "--render-size", "32", "--trajectory-plots", "0",
        "--out", str(out)])
    assert res.exit_code == 0, res.output
    df = pd.read_csv(out / "results.csv")
    assert len(df) == 1 and df["guidance"].iloc[0] == "metricnav" and df["steps"].iloc[0] >= 1


def test_plan_selection_through_the_cli_and_combine(bench, small_runs, tmp_path):
    """`--select medoid --policy-samples K` runs the real policy, is recorded per row, and a combined report keeps
    it apart from the first-sample rows (its own column; the paper table keeps the paper's first sample)."""
    import json

    import pandas as pd
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app

    nomad, scalenet = small_runs
    common = ["eval", "sim", "--episodes", str(bench), "--policy", str(nomad), "--scale", f"scalenet:{scalenet}", "--control",
              "position", "--seeds", "1", "--max-steps", "2", "--limit", "1", "--render-size", "32",
              "--trajectory-plots", "0"]
    res = CliRunner().invoke(app, [*common, "--select", "medoid", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "--policy-samples" in res.output  # a choice among one sample is no choice
    res = CliRunner().invoke(app, [*common, "--select", "best", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "--select" in res.output
    res = CliRunner().invoke(app, [*common, "--select", "medoid", "--policy-samples", "100000", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2 and "--policy-samples must be 1..256" in res.output
    a, b = tmp_path / "first", tmp_path / "medoid"
    assert CliRunner().invoke(app, [*common, "--out", str(a)]).exit_code == 0
    res = CliRunner().invoke(app, [*common, "--select", "medoid", "--policy-samples", "4", "--out", str(b)])
    assert res.exit_code == 0, res.output
    assert set(pd.read_csv(b / "results.csv")["plan"]) == {"medoid/4"}
    assert json.loads((b / "results.json").read_text())["settings"]["loop"]["select"] == "medoid"
    res = CliRunner().invoke(app, ["eval", "combine", str(a), str(b), "--out", str(tmp_path / "all")])
    assert res.exit_code == 0, res.output
    df = pd.read_csv(tmp_path / "all" / "results.csv")
    assert sorted(df["plan"]) == ["first/1", "medoid/4"]
    assert "medoid of 4" in (tmp_path / "all" / "index.html").read_text()
    # the paper table of a medoid-only report says whose plan it shows
    from metricnet_data.evaluation.report import combine_reports, normalise_rows, paper_table

    t = paper_table(normalise_rows(pd.read_csv(b / "results.csv")), "navigation")
    assert "NoMaD (medoid of 4)" in t.columns
    # rows written before plans existed (no plan key) are the first sample: combining them with a report that
    # already holds them (with plan filled in) keeps one copy each
    old = tmp_path / "old"
    old.mkdir()
    data = json.loads((a / "results.json").read_text())
    for r in data["results"]:
        del r["plan"]
    (old / "results.json").write_text(json.dumps(data))
    again = combine_reports([old, a], tmp_path / "again")
    assert len(pd.read_csv(tmp_path / "again" / "results.csv")) == len(data["results"]) and again
