"""The closed loop scores an episode with the robot radius it was planned for (``episode_robot_radius``)."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="module")
def wide(tmp_path_factory):
    """One benchmark episode planned for a 0.25 m robot (``--set nav.robot_radius_m=0.25``)."""
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app

    out = tmp_path_factory.mktemp("radius") / "bench"
    res = CliRunner().invoke(app, ["synth", "--scenes", "procedural", "--purpose", "benchmark", "--trajectories", "1",
                                   "--per-scene", "1", "--image-size", "16x16", "--seed", "0",
                                   "--set", "nav.robot_radius_m=0.25", "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out


class _Straight:
    """A policy that always plans straight ahead (normalised waypoints 1, 2, ..., 8 along x)."""

    kind = "straight"

    def sample(self, context, goal, num_samples, guidance=None, generator=None):
        wp = np.stack([np.arange(1, 9, dtype=np.float32), np.zeros(8, np.float32)], axis=1)
        return np.repeat(wp[None], int(num_samples), axis=0)


def _first_contact(grid, pose, radius: float, step: float = 0.005, reach: float = 30.0) -> float:
    """Metres straight ahead of ``pose`` to the first point where a disc of ``radius`` touches the scene."""
    s = np.arange(step, reach, step)
    x, y = pose[0] + s * np.cos(pose[2]), pose[1] + s * np.sin(pose[2])
    hit = np.flatnonzero(grid.clearance(x, y) < radius)
    assert hit.size, "no wall ahead"
    return float(s[hit[0]])


def test_an_episode_planned_at_0_25_m_is_scored_with_a_0_25_m_disc(wide):
    from metricnet_data.core.robot import ROBOT_RADIUS_M
    from metricnet_data.evaluation.closed_loop import run_episode
    from metricnet_data.evaluation.conditions import Condition, LoopConfig
    from metricnet_data.evaluation.controllers import ConstantScale
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.sim_world import SimWorld, episode_robot_radius

    ep = load_episodes(wide)[0]
    assert ep.attrs["episode"]["robot_radius_m"] == 0.25 and episode_robot_radius(ep.attrs) == 0.25
    world = SimWorld(ep, render_size=(16, 16))
    assert world.robot_radius == 0.25
    # driving straight from the spawn, a 0.25 m disc touches the scene well before a 0.17 m one would
    pose = np.asarray(ep.start, dtype=np.float64)
    at_wide, at_default = _first_contact(world.grid, pose, 0.25), _first_contact(world.grid, pose, ROBOT_RADIUS_M)
    assert at_wide < at_default - 0.05
    cfg = LoopConfig(mode="exploration", context="steps", record_path=False)
    r = run_episode(ep, world, [np.zeros((16, 16, 3), np.uint8)] * ep.num_nodes,
                    Condition("straight", "constant", "velocity"), cfg, seed=0, policy=_Straight(),
                    scale=ConstantScale())
    assert r.collided
    # it stops at the last collision-free substep (0.02 m apart) before the 0.25 m disc's contact
    assert at_wide - 0.03 <= r.distance <= at_wide, (r.distance, at_wide, at_default)


def test_the_expert_plans_for_the_episode_radius(wide):
    from metricnet_data.evaluation.closed_loop import run_episode
    from metricnet_data.evaluation.conditions import Condition, LoopConfig
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.sim_world import SimWorld

    ep = load_episodes(wide)[0]
    world = SimWorld(ep, render_size=(16, 16))
    r = run_episode(ep, world, [np.zeros((16, 16, 3), np.uint8)] * ep.num_nodes,
                    Condition("oracle", "oracle", "position"), LoopConfig(max_steps=60), seed=0)
    cache = getattr(world.grid, "_expert_cost_cache", None)
    assert cache is not None and cache[0][0] == 0.25  # the expert's cost map: cells where a 0.25 m disc fits
    assert not r.collided and r.fraction > 0.0


@pytest.mark.parametrize("episode, why", [
    ({"robot_radius_m": 0.0}, "episode.robot_radius_m"),
    ({"robot_radius_m": "wide"}, "episode.robot_radius_m"),
    ({"robot_radius_m": float("nan")}, "episode.robot_radius_m"),
    ({"robot_radius_m": True}, "episode.robot_radius_m"),
    ({"robot_radius_m": 0.3, "nav": {"robot_radius_m": 0.17}}, "which robot"),
    ({"nav": {"robot_radius_m": 50.0}}, "nav.robot_radius_m"),
])
def test_a_crafted_radius_is_refused_by_name(episode, why):
    from metricnet_data.evaluation.sim_world import episode_robot_radius

    with pytest.raises(ValueError, match=why.replace(".", r"\.")):
        episode_robot_radius({"episode": episode})


def test_an_episode_without_a_recorded_radius_runs_at_the_default():
    from metricnet_data.core.robot import ROBOT_RADIUS_M
    from metricnet_data.evaluation.sim_world import episode_robot_radius

    assert episode_robot_radius({}) == ROBOT_RADIUS_M
    assert episode_robot_radius({"episode": {"nav": {"margin_m": 0.0}}}) == ROBOT_RADIUS_M
    assert episode_robot_radius({"episode": {"nav": {"robot_radius_m": 0.2}}}) == 0.2
