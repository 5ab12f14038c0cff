"""Controllers' kinematics with exact numbers, and the scale variants."""

import math

import numpy as np
import pytest

from metricnet_data.evaluation.controllers import (
    ConstantScale,
    ControlConfig,
    OracleScale,
    ScaleContext,
    execute_position,
    execute_velocity,
    metric_waypoints,
    unicycle_step,
    velocity_command,
)

CFG = ControlConfig(rate_hz=4.0, v_max=0.2, w_max=0.4)


def _wps(target):
    wp = np.zeros((8, 2))
    wp[3] = target
    wp[:3] = np.linspace(0, 1, 5)[1:4, None] * np.asarray(target)
    return wp


def test_constant_phi_is_vmax_over_rate():
    assert CFG.constant_phi == pytest.approx(0.05)
    assert CFG.dt == 0.25


def test_velocity_command_formula_and_clipping():
    # small target: no clipping, v = |a| / dt, w = atan2(y, x) / dt
    v, w = velocity_command(np.array([0.04, 0.0]), CFG)
    assert v == pytest.approx(0.16) and w == 0.0
    v, w = velocity_command(np.array([0.02, 0.02 * math.tan(0.05)]), CFG)
    assert w == pytest.approx(0.2)
    assert v == pytest.approx(math.hypot(0.02, 0.02 * math.tan(0.05)) / 0.25)
    # large target: both clipped
    v, w = velocity_command(np.array([1.0, 1.0]), CFG)
    assert v == pytest.approx(0.2) and w == pytest.approx(0.4)
    v, w = velocity_command(np.array([1.0, -1.0]), CFG)
    assert w == pytest.approx(-0.4)


def test_unicycle_arc_exact():
    p = unicycle_step(np.array([0.0, 0.0, 0.0]), 0.2, 0.4, 0.25)
    r = 0.2 / 0.4
    assert p[0] == pytest.approx(r * math.sin(0.1))
    assert p[1] == pytest.approx(r * (1 - math.cos(0.1)))
    assert p[2] == pytest.approx(0.1)
    q = unicycle_step(np.array([1.0, 2.0, math.pi / 2]), 0.2, 0.0, 0.5)
    assert q[0] == pytest.approx(1.0) and q[1] == pytest.approx(2.1)


def test_velocity_control_integrates_one_period():
    m = execute_velocity(np.array([0.0, 0.0, 0.0]), _wps([1.0, 1.0]), CFG)
    r = 0.5
    assert not m.collided
    assert m.final[0] == pytest.approx(r * math.sin(0.1))
    assert m.final[1] == pytest.approx(r * (1 - math.cos(0.1)))
    assert m.final[2] == pytest.approx(0.1)
    assert m.distance == pytest.approx(0.05)
    # substeps: the path is sampled at least every check_step metres
    assert len(m.path) >= 3


def test_velocity_control_uses_waypoint_tw_only():
    wp = _wps([1.0, 0.0])
    wp[4:] = [[0.0, 5.0]] * 4  # later waypoints must not matter
    m = execute_velocity(np.array([2.0, 3.0, math.pi]), wp, CFG)
    assert m.final[0] == pytest.approx(2.0 - 0.05)
    assert m.final[1] == pytest.approx(3.0)


def test_position_control_visits_waypoints_rotate_then_translate():
    wp = np.array([[0.5, 0.0], [0.5, 0.5], [1.0, 0.5], [1.0, 1.0], [9, 9], [9, 9], [9, 9], [9, 9]])
    m = execute_position(np.array([1.0, 1.0, math.pi / 2]), wp, CFG)
    # robot at (1, 1) facing +y: local x -> world +y, local y -> world -x
    assert m.final[0] == pytest.approx(0.0)
    assert m.final[1] == pytest.approx(2.0)
    assert abs(m.final[2]) == pytest.approx(math.pi)  # last leg heads along world -x
    assert m.distance == pytest.approx(2.0)
    assert not m.collided
    # the path passes through every executed waypoint (rotation first: same position, new heading)
    for corner in ([1.0, 1.5], [0.5, 1.5], [0.5, 2.0]):
        assert np.min(np.linalg.norm(m.path[:, :2] - corner, axis=1)) < 1e-9


def test_collision_stops_motion_along_the_way():
    wall = lambda x, y: x > 0.3  # noqa: E731
    wp = np.array([[1.0, 0.0]] * 8) * np.arange(1, 9)[:, None] * 0.25
    m = execute_position(np.array([0.0, 0.0, 0.0]), wp, CFG, wall)
    assert m.collided
    assert m.final[0] <= 0.3 and m.final[0] > 0.25
    assert m.collision_point[0] > 0.3
    # velocity control: 0.05 m per period never reaches the wall from 0.28
    m = execute_velocity(np.array([0.28, 0.0, 0.0]), wp, CFG, wall)
    assert m.collided and m.final[0] <= 0.3


def test_scales():
    wp = np.tile(np.stack([np.arange(1, 9), np.zeros(8)], 1)[None], (3, 1, 1)).astype(float)
    assert np.allclose(ConstantScale(0.05)(wp, ScaleContext()), 0.05)
    truth = np.stack([np.arange(1, 9) * 0.3, np.zeros(8)], 1)
    assert np.allclose(OracleScale()(wp, ScaleContext(true_path_ahead=truth)), 0.3)
    m = metric_waypoints(wp * 2.0, np.array([0.3, 0.3, 0.3]))
    assert np.allclose(m[0, :, 0], np.arange(1, 9) * 0.3)


class _NarrowL:
    """A 0.5 m wide L-shaped corridor (clearance 0.08 m for the 0.17 m robot) and a trivial camera."""

    def render(self, x, y, yaw):
        return np.zeros((8, 8, 3), np.uint8), np.ones((8, 8), np.float32)

    def collides(self, x, y, r=0.17):
        a = (-0.25 + r < x < 4.25 - r) and (-0.25 + r < y < 0.25 - r)
        b = (3.75 + r < x < 4.25 - r) and (-0.25 + r < y < 4.0 - r)
        return not (a or b)


def test_velocity_control_cuts_the_corner_position_control_does_not():
    from metricnet_data.evaluation.closed_loop import run_episode
    from metricnet_data.evaluation.conditions import Condition, LoopConfig
    from metricnet_data.evaluation.episodes import Episode

    pts = np.array([(x, 0.0) for x in np.arange(0, 4.0, 0.25)] + [(4.0, y) for y in np.arange(0.0, 3.8, 0.25)])
    ep = Episode("narrow-l", "-", pts, np.zeros(len(pts)), {}, {"kind": "toy"}, np.array([0.0, 0.0, 0.0]))
    topo = [np.zeros((8, 8, 3), np.uint8)] * len(pts)
    cfg = LoopConfig(max_steps=500)
    pos = run_episode(ep, _NarrowL(), topo, Condition("oracle", "oracle", "position"), cfg, seed=0)
    vel = run_episode(ep, _NarrowL(), topo, Condition("oracle", "constant", "velocity"), cfg, seed=0)
    assert pos.success and not pos.collided
    assert vel.collided and vel.fraction < 0.6


class _Corridor:
    """An open straight corridor whose frames say where they were taken (pixel value = 10 x position in metres)."""

    def render(self, x, y, yaw):
        return np.full((8, 8, 3), int(round(10 * x)), np.uint8), np.ones((8, 8), np.float32)

    def collides(self, x, y, r=0.17):
        return False


class _Straight:
    """A stand-in policy: straight ahead, mean step 1; it records where each context frame was taken."""

    kind = "nomad"

    def __init__(self):
        self.seen = []

    def sample(self, context, goal, num_samples, guidance=None, generator=None):
        self.seen.append([int(f[0, 0, 0]) / 10 for f in context])
        wp = np.stack([np.arange(1, 9, dtype=np.float32), np.zeros(8, np.float32)], 1)
        return np.repeat(wp[None], num_samples, 0)


@pytest.mark.parametrize("control", ["position", "velocity"])
def test_context_frames_are_spaced_like_the_waypoints_as_in_training(control):
    """Training's context frames are t - c * stride: spaced like the waypoints. The loop keeps that: under position
    control (1 m a step at 0.25 m per waypoint) a frame at every waypoint passed; under velocity control
    (0.05 m a step) frames picked 0.25 m apart from the history. ``context="steps"`` is the ablation."""
    from metricnet_data.evaluation.closed_loop import run_episode
    from metricnet_data.evaluation.conditions import Condition, LoopConfig
    from metricnet_data.evaluation.episodes import Episode

    pts = np.array([(x, 0.0) for x in np.arange(0, 12.0, 0.25)])
    ep = Episode("line", "-", pts, np.zeros(len(pts)), {}, {"kind": "toy"}, np.array([0.0, 0.0, 0.0]))
    topo = [np.zeros((8, 8, 3), np.uint8)] * len(pts)
    cond = Condition("stub", "constant-renorm:0.25", control)
    steps = 6 if control == "position" else 40
    pol = _Straight()
    run_episode(ep, _Corridor(), topo, cond, LoopConfig(max_steps=steps), seed=0, policy=pol)
    last = pol.seen[-1]
    assert np.allclose(np.diff(last), 0.25, atol=0.051), pol.seen  # 0.25 m apart, the newest last
    old = _Straight()
    run_episode(ep, _Corridor(), topo, cond, LoopConfig(max_steps=steps, context="steps"), seed=0, policy=old)
    gap = 1.0 if control == "position" else 0.05  # context="steps": one frame per control step
    assert np.allclose(np.diff(old.seen[-1]), gap, atol=0.051), old.seen


def test_plan_selection_first_medoid_mean():
    from metricnet_data.evaluation.closed_loop import select_plan

    straight = np.stack([np.arange(1, 9), np.zeros(8)], axis=1).astype(float)
    left = straight + np.array([0.0, 0.5])
    right = straight - np.array([0.0, 0.5])
    stray = straight * np.array([0.2, 1.0]) + np.array([0.0, 3.0])
    k = np.stack([stray, left, straight, right, straight + 0.01])
    assert np.array_equal(select_plan(k, "first")[0], stray)  # NoMaD's deployment: whatever came first
    med = select_plan(k, "medoid")[0]
    assert np.array_equal(med, straight)  # the typical plan, never the stray one
    assert select_plan(k, "medoid").shape == (1, 8, 2)
    np.testing.assert_allclose(select_plan(k, "mean")[0], k.mean(axis=0))
    # two modes: the medoid is one of them, the mean lies between them
    two = np.stack([left + [0, 1], left + [0, 1], right - [0, 1], right - [0, 1], right - [0, 1]])
    assert np.array_equal(select_plan(two, "medoid")[0], right - [0, 1])
    assert abs(select_plan(two, "mean")[0][:, 1].mean()) < 0.7
    assert np.array_equal(select_plan(k[:1], "medoid")[0], stray)  # one sample: itself
    bad = k.copy()
    bad[0, 2, 0] = np.inf  # a non-finite sample is never the medoid, nor part of the mean
    bad[4, 1, 1] = np.nan
    assert np.array_equal(select_plan(bad, "medoid")[0], straight)
    np.testing.assert_allclose(select_plan(bad, "mean")[0], k[[1, 2, 3]].mean(axis=0))
    assert np.isinf(select_plan(bad[:1], "medoid")).any()  # nothing finite to choose: the first, as drawn
    with pytest.raises(ValueError, match="at most 256"):
        select_plan(np.zeros((257, 8, 2)), "medoid")
    with pytest.raises(ValueError, match="plan selection"):
        select_plan(k, "best")
    with pytest.raises(ValueError, match="samples"):
        select_plan(np.zeros((3, 8)), "medoid")
