"""The benchmark's protocol choices as the paper runs it; docs/benchmark.md says why for each."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> Path:
    from test_eval_closed_loop import make_benchmark

    return make_benchmark(tmp_path_factory.mktemp("protocol") / "bench", episodes=3, size=32)


# ------------------------------------------------------------------------------------------- 2. benchmark paths
def test_benchmark_episodes_are_shortest_paths_touching_the_clearance_limit(bench):
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.sim_world import SimWorld

    mins = []
    for ep in load_episodes(bench):
        nav = ep.attrs["episode"]["nav"]
        assert nav["path_cost"] == "geodesic" and nav["margin_m"] == 0.0 and nav["smoothing_m"] == 0.0
        assert nav["robot_radius_m"] == 0.17
        # a shortest path: its length is the geodesic distance (no detour for clearance, no smoothing)
        assert ep.attrs["path_length_m"] <= 1.03 * ep.attrs["geodesic_m"]
        world = SimWorld(ep, render_size=(16, 16))
        c = world.grid.clearance(ep.positions[:, 0], ep.positions[:, 1])
        assert c.min() > 0.17
        mins.append(float(c.min()))
    # they pass walls as closely as the robot allows: within 0.03 m of the 0.17 m limit somewhere
    assert min(mins) < 0.20


def _chain(pose, wp):
    c, s = math.cos(pose[2]), math.sin(pose[2])
    world = np.c_[pose[0] + c * wp[:, 0] - s * wp[:, 1], pose[1] + s * wp[:, 0] + c * wp[:, 1]]
    return np.vstack([pose[None, :2], world])


def _chord_clearance(grid, chain) -> float:
    t = np.linspace(0, 1, 26)[:, None]
    pts = np.vstack([a + t * (b - a) for a, b in zip(chain[:-1], chain[1:])])
    return float(grid.clearance(pts[:, 0], pts[:, 1]).min())


def test_the_expert_oracle_plans_chords_that_clear_the_footprint_and_reaches_every_goal(tmp_path):
    """The topomap's 0.25 m chords cut the corners of clearance-limit episodes; the expert (``--policy oracle``)
    plans on the grid from wherever the robot is, so its waypoints clear the footprint and the harness check
    (oracle policy, oracle scale, position control) reaches every goal."""
    from test_eval_closed_loop import make_benchmark

    from metricnet_data.evaluation.conditions import Condition, LoopConfig
    from metricnet_data.evaluation.experts import planned_path_ahead, true_path_ahead
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.runner import run_benchmark
    from metricnet_data.evaluation.sim_world import SimWorld

    bench = make_benchmark(tmp_path / "bench", episodes=2, size=16, seed=2)  # the first: topomap chords cut a corner
    eps = load_episodes(bench)
    topomap_worst = []
    for ep in eps:
        grid = SimWorld(ep, render_size=(16, 16)).grid
        nodes = ep.positions
        for i in range(0, len(nodes) - 1, 2):  # from poses along the path, heading to the next node
            d = nodes[i + 1] - nodes[i]
            pose = np.array([*nodes[i], math.atan2(d[1], d[0])])
            wp = planned_path_ahead(grid, nodes, i, pose, 0.25)
            assert wp is not None and wp.shape == (8, 2)
            chain = _chain(pose, wp)
            assert _chord_clearance(grid, chain) >= 0.17, (ep.episode_id, i)
            topomap_worst.append(_chord_clearance(grid, _chain(pose, true_path_ahead(nodes, i, pose, 0.25))))
            steps = np.linalg.norm(np.diff(chain, axis=0), axis=1)
            assert np.all(steps <= 0.25 + 1e-6)
            if i + 10 < len(nodes):  # 0.25 m apart until the last 2 m, where the rest is split evenly
                assert steps.mean() > 0.2
    assert min(topomap_worst) < 0.17  # the topomap's own chords would collide
    ids = [e.episode_id for e in eps]
    conds = [Condition("oracle", "oracle", "position"), Condition("oracle-topomap", "oracle", "position")]
    res = run_benchmark(bench, ids, [0], conds, LoopConfig(), render_size=(16, 16))
    expert = [r for r in res if r.condition == conds[0]]
    topo = [r for r in res if r.condition == conds[1]]
    assert len(expert) == len(topo) == len(ids)
    assert all(r.success and not r.collided for r in expert)
    assert any(r.collided for r in topo)  # following the topomap's chords, the same robot hits the corner
    assert np.mean([r.fraction for r in expert]) > np.mean([r.fraction for r in topo])


# ------------------------------------------------------------------------------------------- 7. scoring
class StillPolicy:
    """Never moves: every waypoint at the robot."""

    kind = "still"

    def sample(self, context, goal, num_samples, guidance=None, generator=None):
        return np.zeros((num_samples, 8, 2), np.float32)


def test_a_robot_that_never_moves_scores_zero(bench):
    from metricnet_data.evaluation.closed_loop import run_episode
    from metricnet_data.evaluation.conditions import Condition, LoopConfig
    from metricnet_data.evaluation.controllers import ConstantScale
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.sim_world import SimWorld

    ep = load_episodes(bench)[0]
    world = SimWorld(ep, render_size=(16, 16))
    for control in ("position", "velocity"):
        r = run_episode(ep, world, ep.images(size=(16, 16)), Condition("still", "constant", control),
                        LoopConfig(max_steps=4), seed=0, camera=world.camera, policy=StillPolicy(),
                        scale=ConstantScale(0.05))
        assert r.steps == 4 and r.distance == 0.0 and not r.collided
        # the nodes at 0.25 m and 0.5 m lie within the 0.5 m reach radius: reached at the spawn, not progress
        assert r.start_index >= 2 and r.reached_index == r.start_index
        assert r.fraction == 0.0
        assert r.row()["fraction"] == 0.0 and r.row()["start_index"] == r.start_index


# ------------------------------------------------------------------------------------------- 3. goal waypoint
def test_metricnav_goal_direction_uses_waypoint_5():
    from metricnet_data.evaluation import metricnav as mn

    cfg = mn.MetricNavConfig()
    assert cfg.goal_waypoint == 5
    wp = np.zeros((6, 8, 2))
    wp[:, 4] = [0.0, 1.0]  # waypoint 4 points left
    wp[:, 5] = [1.0, -1.0]  # waypoint 5 points right-forward
    assert np.allclose(mn.goal_direction(wp, cfg), np.array([1.0, -1.0]) / math.sqrt(2))
    assert np.allclose(mn.goal_direction(wp, mn.MetricNavConfig(goal_waypoint=4)), [0.0, 1.0])
    g = mn.goal_cost(torch.as_tensor(wp, dtype=torch.float32), torch.tensor([1.0, -1.0]), cfg)
    assert torch.allclose(g, torch.zeros(6), atol=1e-5)


# ------------------------------------------------------------------------------------------- 4. T_W
def test_paper_target_index_rule():
    from metricnet_data.evaluation.conditions import paper_target_index

    assert paper_target_index("metricnav", "velocity") == 1
    assert paper_target_index("metricnav", "position") == 3
    for g in ("none", "navidiffusor", "metricnav-no-goal"):
        assert paper_target_index(g, "velocity") == 3 and paper_target_index(g, "position") == 3
    assert paper_target_index("none", "velocity", default=2) == 2


def test_cli_metricnav_velocity_row_runs_with_tw_1(bench, tmp_path):
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app

    out = tmp_path / "rep"
    res = CliRunner().invoke(app, [
        "eval", "sim", "--episodes", str(bench), "--policy", "oracle", "--scale", "oracle", "--guidance", "none",
        "--guidance", "metricnav", "--control", "velocity", "--control", "position", "--depth-source", "sim",
        "--samples", "4", "--seeds", "1", "--max-steps", "2", "--limit", "1", "--render-size", "16",
        "--trajectory-plots", "0", "--out", str(out)])
    assert res.exit_code == 0, res.output
    df = pd.read_csv(out / "results.csv")
    tw = {(g, c): int(t) for g, c, t in zip(df["guidance"], df["control"], df["target_index"])}
    assert tw == {("metricnav", "velocity"): 1, ("metricnav", "position"): 3, ("none", "velocity"): 3,
                  ("none", "position"): 3}
    # simulator depth is in every guided label; the budget is stated
    assert set(df.loc[df["guidance"] == "metricnav", "depth"]) == {"sim"}
    assert all("sim depth" in c for c in df.loc[df["guidance"] == "metricnav", "condition"])
    md = (out / "table.md").read_text()
    assert "sim depth" in md and "Budget: simulated time, 2 x path length / v_max" in md
    # --target-index moves every other cell, and a non-paper T_W is named in the label
    res = CliRunner().invoke(app, [
        "eval", "sim", "--episodes", str(bench), "--policy", "oracle", "--scale", "oracle", "--control", "velocity",
        "--target-index", "2", "--seeds", "1", "--max-steps", "1", "--limit", "1", "--render-size", "16",
        "--trajectory-plots", "0", "--out", str(tmp_path / "rep2")])
    assert res.exit_code == 0, res.output
    df2 = pd.read_csv(tmp_path / "rep2" / "results.csv")
    assert df2["target_index"].tolist() == [2] and df2["condition"].iloc[0].endswith("T_W=2")


# ------------------------------------------------------------------------------------------- 1. depth
def test_depth_model_is_the_default_and_missing_weights_say_what_to_pass(bench, tmp_path):
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app
    from metricnet_data.evaluation.conditions import LoopConfig

    assert LoopConfig().depth_source == "model"
    res = CliRunner().invoke(app, ["eval", "sim", "--episodes", str(bench), "--policy", "oracle", "--guidance",
                                   "metricnav", "--out", str(tmp_path / "r")])
    assert res.exit_code == 2
    text = " ".join(res.output.split())
    assert "--weights-depth" in text and "Depth-Anything-V2-Metric-Indoor-Base-hf" in text
    assert "--depth-source sim" in text
    res = CliRunner().invoke(app, ["eval", "sim", "--episodes", str(bench), "--policy", "oracle", "--guidance",
                                   "navidiffusor", "--weights-depth", str(tmp_path / "nope"), "--out",
                                   str(tmp_path / "r")])
    assert res.exit_code == 2 and "nope" in res.output


# ------------------------------------------------------------------------------------------- 5. NaviDiffusor
def test_navidiffusor_schedule_single_sample_fixed_scale():
    from metricnet_data.evaluation import metricnav as mn

    cfg = mn.NaviDiffusorConfig()
    assert cfg.num_samples == 1 and cfg.from_timestep == 6 and cfg.scale == 0.4
    # 10 DDPM steps, step_index 0 = timestep 9: guided from timestep 6 (step_index 3) down to 0
    assert [cfg.guided(i, 10) for i in range(10)] == [False] * 3 + [True] * 7
    # an obstacle 1.2 m ahead, 0.3 m left of the path: free space far away costs 0, the obstacle costs > 0
    obst = np.array([[1.2 + dx, 0.3 + dy, z] for dx in np.linspace(-0.1, 0.1, 6) for dy in np.linspace(0, 0.6, 12)
                     for z in (0.3, 0.6)])
    floor = np.array([[x, y, 0.0] for x in np.linspace(0.2, 7.0, 40) for y in np.linspace(-2.5, 2.5, 30)])
    cmap = mn.navidiffusor_cost_map(np.concatenate([obst, floor]), cfg)
    assert float(cmap.sample(torch.tensor([[6.0, -2.0]]))) == pytest.approx(0.0, abs=1e-6)
    assert float(cmap.sample(torch.tensor([[1.2, 0.5]]))) >= 1.0
    guide = mn.make_navidiffusor_guidance(cmap, cfg)
    wp = torch.stack([torch.arange(1, 9, dtype=torch.float32) * 0.375, torch.zeros(8)], 1)[None]  # 0.15 m apart
    assert guide(wp, 2, 10) is None
    corr = guide(wp, 3, 10)
    assert corr is not None and corr.shape == (1, 8, 2)
    assert float(corr[0, 0].abs().sum()) == 0.0  # the ramp: the first waypoint is not moved
    moved = wp - corr
    assert float(moved[0, :, 1].min()) < 0.0 and float(corr[0, :, 1].max()) > 0.0  # pushed right, away from it
    # the cost sees the waypoints at the fixed scale 0.4 (not MetricNet's phi)
    x = wp.clone().requires_grad_(True)
    total = mn.navidiffusor_cost(x * 0.4, cmap, cfg).sum()
    (g,) = torch.autograd.grad(total, x)
    assert torch.allclose(corr, torch.linspace(0, 1, 8)[None, :, None] * g)


class RecordingPolicy:
    kind = "nomad"

    def __init__(self):
        self.calls = []

    def sample(self, context, goal, num_samples, guidance=None, generator=None):
        self.calls.append((num_samples, guidance is not None))
        x = torch.stack([torch.arange(1, 9, dtype=torch.float32), torch.zeros(8)], 1).repeat(num_samples, 1, 1)
        if guidance is not None:
            for i in range(10):
                c = guidance(x.clone(), i, 10)
                if c is not None:
                    x = x - c
        return x.numpy()


def test_navidiffusor_is_one_guided_sample_metricnav_no_goal_keeps_the_old_variant(bench):
    from metricnet_data.evaluation.closed_loop import run_episode
    from metricnet_data.evaluation.conditions import Condition, LoopConfig
    from metricnet_data.evaluation.controllers import ConstantScale
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.sim_world import SimWorld

    ep = load_episodes(bench)[0]
    world = SimWorld(ep, render_size=(16, 16))
    topo = ep.images(size=(16, 16))
    cfg = LoopConfig(max_steps=2, depth_source="sim")
    pol = RecordingPolicy()
    r = run_episode(ep, world, topo, Condition("nd", "constant", "position", "navidiffusor"), cfg, seed=0,
                    camera=world.camera, policy=pol, scale=ConstantScale(0.05))
    assert pol.calls == [(1, True)] * r.steps and r.depth == "sim"
    pol = RecordingPolicy()
    r = run_episode(ep, world, topo, Condition("nd", "constant", "position", "metricnav-no-goal"), cfg, seed=0,
                    camera=world.camera, policy=pol, scale=ConstantScale(0.05))
    assert pol.calls[:2] == [(40, False), (40, True)]


# ------------------------------------------------------------------------------------------- 8. budget
def test_time_budget_lets_both_controllers_finish_the_longest_episode():
    from metricnet_data.evaluation.conditions import LoopConfig
    from metricnet_data.evaluation.controllers import ControlConfig, execute_position, execute_velocity

    cfg = LoopConfig()
    assert cfg.budget == "time" and cfg.step_cap() is None
    longest = 30.0  # max_geodesic_m of the benchmark
    # velocity control at its top speed covers budget_factor x the path
    assert cfg.time_limit(longest) * cfg.control.v_max >= 2.0 * longest
    # the literal 500 steps cannot: 500 x v_max / f = 25 m
    steps = LoopConfig(budget="steps")
    assert steps.step_cap() == 500 and 500 * steps.control.v_max / steps.control.rate_hz < longest
    # durations: velocity one period; position the rotate-translate time at w_max and v_max
    c = ControlConfig()
    wp = np.array([[0.0, 0.5]] + [[0.0, 0.5]] * 7)  # 0.5 m to the left: turn pi/2, then drive 0.5 m
    m = execute_position(np.zeros(3), wp, c)
    assert m.duration == pytest.approx(math.pi / 2 / c.w_max + 0.5 / c.v_max)
    assert execute_velocity(np.zeros(3), wp, c).duration == pytest.approx(c.dt)
    assert execute_position(np.zeros(3), np.zeros((8, 2)), c).duration == pytest.approx(c.dt)  # at least a period


# ------------------------------------------------------------------------------------------- 10. constant scale
def test_constant_scale_multiplies_the_raw_output_renorm_is_an_option():
    from metricnet_data.evaluation.conditions import LoopConfig, make_scale
    from metricnet_data.evaluation.controllers import ScaleContext, apply_scale

    raw = np.stack([np.arange(1, 9) * 2.0, np.zeros(8)], 1)[None]  # mean step 2
    cfg = LoopConfig()
    out = apply_scale(make_scale("constant", cfg), raw, ScaleContext())
    assert np.allclose(out, raw * 0.05)  # the paper's A = phi_tuned * A~
    out = apply_scale(make_scale("constant-renorm", cfg), raw, ScaleContext())
    assert np.allclose(out, raw / 2.0 * 0.05)
    assert np.allclose(apply_scale(make_scale("constant:0.1", cfg), raw, ScaleContext()), raw * 0.1)


# ------------------------------------------------------------------------------------------- 6. the paper's table
def _row(kind, guidance, control, scale="scalenet:runs/s", depth=None, tw=None, frac=0.5, mode="navigation"):
    from metricnet_data.evaluation.conditions import paper_target_index

    return {"episode": "e", "seed": 0, "policy": f"runs/{kind}", "policy_kind": kind, "scale": scale,
            "control": control, "guidance": guidance, "mode": mode, "fraction": frac, "distance": 3.0 * frac,
            "target_index": paper_target_index(guidance, control) if tw is None else tw,
            "depth": depth or ("none" if guidance == "none" else "model"), "steps": 3, "success": False,
            "collided": True, "budget": "time:2x", "protocol": 2, "condition": f"{kind}/{guidance}/{control}"}


def test_paper_table_layout_labels_and_missing_cells(tmp_path):
    from metricnet_data.evaluation.report import paper_table, write_report

    rows = [_row("nomad", "none", c, frac=0.4) for c in ("velocity", "position")]
    rows += [_row("flownav", "none", "position", frac=0.6)]
    rows += [_row("nomad", "navidiffusor", c, depth="sim", frac=0.45) for c in ("velocity", "position")]
    rows += [_row("nomad", "metricnav", "velocity", frac=0.55), _row("nomad", "metricnav", "position", frac=0.7)]
    rows += [_row("nomad", "metricnav", "velocity", tw=3, frac=0.0)]  # not the paper's T_W: not in its table
    rows += [_row("nomad", "none", "velocity", scale="constant", frac=0.1)]  # constant scale: not in its table
    df = pd.DataFrame(rows)
    t = paper_table(df, "navigation")
    assert list(t.index) == ["Vel. control", "Pos. control"]
    assert list(t.columns) == ["NoMaD", "FlowNav", "NaviDiffusor (sim depth)", "MetricNav"]
    assert t.loc["Vel. control", "NoMaD"] == pytest.approx(0.4) and np.isnan(t.loc["Vel. control", "FlowNav"])
    assert t.loc["Vel. control", "MetricNav"] == pytest.approx(0.55)
    assert t.loc["Pos. control", "MetricNav"] == pytest.approx(0.7)
    assert t.loc["Pos. control", "NaviDiffusor (sim depth)"] == pytest.approx(0.45)
    write_report(tmp_path, rows + [_row("nomad", "none", "position", mode="exploration")], {})
    md = (tmp_path / "table.md").read_text()
    assert "| Method | NoMaD | FlowNav | NaviDiffusor (sim depth) | MetricNav |" in md
    assert "| Vel. control | 0.40 | - |" in md
    assert "MetricNav T_W=3 (MetricNet)" in md and "NoMaD (v_max/f)" in md  # the full table names the departures
    assert (tmp_path / "boxplots.png").read_bytes()[:4] == b"\x89PNG"


def test_the_report_page_has_the_reports_style_and_shows_each_box_plot_once(tmp_path):
    """Navigation only: the two-panel section says exploration is missing instead of repeating the navigation box
    plot; both modes: the paper's two-panel figure. The page uses the reports' style sheet."""
    from metricnet_data.evaluation.report import write_report
    from metricnet_data.report.html import CSS

    nav = [_row("nomad", "none", c, frac=0.4) for c in ("velocity", "position")]
    write_report(tmp_path / "nav", nav, {})
    page = (tmp_path / "nav" / "index.html").read_text()
    assert CSS in page
    assert page.count("boxplot_navigation.png") == 1 and "boxplots.png" not in page
    assert "no exploration mode" in page
    write_report(tmp_path / "both", nav + [_row("nomad", "none", "position", mode="exploration")], {})
    page = (tmp_path / "both" / "index.html").read_text()
    assert page.count("boxplots.png") == 1 and "no exploration mode" not in page


def test_old_reports_combine_with_honest_names(tmp_path):
    """Rows of protocol 1: 'navidiffusor' was MetricNav without its goal terms, on simulator depth."""
    import json

    from metricnet_data.evaluation.report import combine_reports

    old = tmp_path / "old"
    old.mkdir()
    row = {"episode": "e", "seed": 0, "policy": "runs/nomad", "scale": "scalenet:runs/s", "control": "position",
           "guidance": "navidiffusor", "condition": "x", "mode": "navigation", "steps": 3, "fraction": 0.5,
           "distance": 1.0, "success": False, "collided": True}
    (old / "results.json").write_text(json.dumps({"settings": {}, "results": [row]}))
    combine_reports([old], tmp_path / "all")
    df = pd.read_csv(tmp_path / "all" / "results.csv")
    assert df["guidance"].tolist() == ["metricnav-no-goal"] and df["depth"].tolist() == ["sim"]
    assert "NoMaD + MetricNav w/o goal (sim depth) (MetricNet)" in (tmp_path / "all" / "table.md").read_text()


@pytest.mark.parametrize("timing", [
    "[" * 100_000,  # nesting deep enough to overflow the parser's recursion
    '{"runs": [{"seconds": 1e999999}, {"seconds": ' + "9" * 400 + '}, {"seconds": "x"}, [1], "s", {"seed": 0}]}',
    '{"runs": {"seconds": 1}}', "not json", "link to /dev/zero", "link to a valid file outside"])
def test_combine_survives_a_crafted_timing_json(tmp_path, timing):
    """timing.json is informative: a bad one loses its timings, never the results, and is not followed out."""
    import json

    from metricnet_data.evaluation.report import combine_reports

    rep = tmp_path / "rep"
    rep.mkdir()
    row = {"episode": "e", "seed": 0, "policy": "oracle", "scale": "oracle", "control": "position",
           "guidance": "none", "condition": "x", "mode": "navigation", "steps": 3, "fraction": 0.5,
           "distance": 1.0, "success": False, "collided": False, "protocol": 2}
    (rep / "results.json").write_text(json.dumps({"settings": {}, "results": [row]}))
    if timing == "link to /dev/zero":
        (rep / "timing.json").symlink_to("/dev/zero")
    elif timing == "link to a valid file outside":
        (tmp_path / "outside.json").write_text(json.dumps({"runs": [dict(episode="secret", seconds=1.0)]}))
        (rep / "timing.json").symlink_to(tmp_path / "outside.json")
    else:
        (rep / "timing.json").write_text(timing)
    combine_reports([rep], tmp_path / "all")
    assert pd.read_csv(tmp_path / "all" / "results.csv")["fraction"].tolist() == [0.5]
    assert json.loads((tmp_path / "all" / "timing.json").read_text()) == {}


@pytest.mark.parametrize("results", ["[" * 100_000, "not json", "[1, 2]", '{"results": 7}', '{"results": ["row"]}',
                                     '{"results": [{"episode": [1]}]}', "link to /dev/zero"])
def test_combine_names_a_crafted_results_json(tmp_path, results):
    """A crafted results.json is a clear error naming it (exit 2), never a traceback, a hang or a read elsewhere;
    a trajectory plot that is a link is not copied."""
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app

    rep = tmp_path / "rep"
    (rep / "trajectories").mkdir(parents=True)
    if results == "link to /dev/zero":
        (rep / "results.json").symlink_to("/dev/zero")
    else:
        (rep / "results.json").write_text(results)
    res = CliRunner().invoke(app, ["eval", "combine", str(rep), "--out", str(tmp_path / "all")])
    assert res.exit_code == 2, res.output
    assert "results.json" in res.output and "Traceback" not in res.output


def test_combine_copies_no_linked_trajectory_plot(tmp_path):
    import json

    from metricnet_data.evaluation.report import combine_reports

    rep = tmp_path / "rep"
    (rep / "trajectories").mkdir(parents=True)
    (rep / "results.json").write_text(json.dumps({"settings": {}, "results": []}))
    (tmp_path / "secret.png").write_bytes(b"not for the report")
    (rep / "trajectories" / "a.png").symlink_to(tmp_path / "secret.png")
    (rep / "trajectories" / "b.png").symlink_to("/dev/zero")
    combine_reports([rep], tmp_path / "all")
    assert not list((tmp_path / "all").glob("trajectories/*"))


def test_two_metricnet_runs_in_one_report_keep_their_own_columns():
    from metricnet_data.evaluation.report import summary_table

    rows = [_row("oracle", "none", "position", scale="scalenet:a/run-noise", frac=0.9),
            _row("oracle", "none", "position", scale="scalenet:b/run-plain", frac=0.5)]
    for r in rows:
        r["policy"], r["policy_kind"] = "oracle", "oracle"
    t = summary_table(pd.DataFrame(rows), "navigation")
    assert t.loc["Pos. control", "oracle (MetricNet run-noise)"] == pytest.approx(0.9)
    assert t.loc["Pos. control", "oracle (MetricNet run-plain)"] == pytest.approx(0.5)
    one = summary_table(pd.DataFrame(rows[:1]), "navigation")
    assert list(one.columns) == ["oracle (MetricNet)"]  # one run: the plain name


def test_the_expert_remembers_its_plans_and_they_equal_a_fresh_search(tmp_path, monkeypatch):
    """A plan repeated on one grid (the seeds of an episode retrace one another) is answered from the grid's memo,
    without a search, and every plan equals that of a new search from the same cells; the memo is bounded."""
    from skimage.graph import MCP_Geometric
    from test_eval_closed_loop import make_benchmark

    from metricnet_data.evaluation import experts
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.sim_world import SimWorld

    ep = load_episodes(make_benchmark(tmp_path / "bench", episodes=1, size=16, seed=2))[0]
    grid = SimWorld(ep, render_size=(16, 16)).grid
    cfg = experts.ExpertConfig()
    cost = experts._expert_cost(grid, cfg)
    nodes = ep.positions
    searches = []
    real = experts._expert_mcp

    class Counted:  # the grid's search, counting its calls
        def __init__(self, m):
            self.m = m

        def find_costs(self, *a, **k):
            searches.append(1)
            return self.m.find_costs(*a, **k)

        def traceback(self, end):
            return self.m.traceback(end)

    monkeypatch.setattr(experts, "_expert_mcp", lambda *a: Counted(real(*a)))
    poses = []
    for i in range(0, len(nodes) - 1, 3):
        d = nodes[i + 1] - nodes[i]
        poses.append((i, np.array([*nodes[i], math.atan2(d[1], d[0])])))
    first = [experts.planned_path_ahead(grid, nodes, i, pose, 0.25) for i, pose in poses]
    made = len(searches)
    assert made == len(poses)
    again = [experts.planned_path_ahead(grid, nodes, i, pose, 0.25) for i, pose in poses]
    assert len(searches) == made  # all from the memo
    assert all(np.array_equal(a, b) for a, b in zip(first, again))
    for i, pose in poses:
        s = experts._free_cell_near(grid, cost, pose[:2])
        g = experts._free_cell_near(grid, cost, nodes[min(i + 9, len(nodes) - 1)])
        m = MCP_Geometric(cost, fully_connected=True)
        m.find_costs([tuple(s)], [tuple(g)])
        assert np.array_equal(experts._expert_plan(grid, cfg, cost, s, g), np.array(m.traceback(tuple(g))))
    monkeypatch.setattr(experts, "PLAN_MEMO", 2)
    for i, pose in poses[:4]:
        experts.planned_path_ahead(grid, nodes, i, pose + [0.05, 0.0, 0.0], 0.25)
    assert len(grid._expert_plan_memo[1]) <= 2
