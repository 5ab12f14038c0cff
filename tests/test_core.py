import math

import numpy as np
import pytest

from metricnet_data.core.geometry import to_local, to_world, wrap_angle, yaw_from_quaternion
from metricnet_data.core.labels import (deltas, integrate_deltas, local_waypoints, normalise_trajectory, phi_from_waypoints,
                                        phi_gt, renormalise_mean_step, segment_phis)
from metricnet_data.core.normalization import MinMax, from_unit_range, to_unit_range
from metricnet_data.core.splits import assign_split


def test_to_local_forward_and_left():
    # robot at (1, 1) facing +y (yaw 90 deg): a point further along +y is straight ahead, -x is to the left
    p = to_local(np.array([[1.0, 3.0], [0.0, 1.0]]), np.array([1.0, 1.0]), math.pi / 2)
    np.testing.assert_allclose(p, [[2.0, 0.0], [0.0, 1.0]], atol=1e-12)


def test_to_world_inverts_to_local():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(10, 2))
    o, yaw = np.array([0.3, -2.0]), 2.1
    np.testing.assert_allclose(to_world(to_local(pts, o, yaw), o, yaw), pts, atol=1e-12)


def test_wrap_and_quaternion():
    assert wrap_angle(3 * math.pi) == pytest.approx(-math.pi)
    half = 0.7 / 2
    assert yaw_from_quaternion(0.0, 0.0, math.sin(half), math.cos(half)) == pytest.approx(0.7)


def test_phi_gt_hand_computed():
    # steps from the current pose (index 0): 1, 1, 2, 2, 1, 1, 3, 1 -> mean 12/8 = 1.5 (T_A = 8 steps, origin included)
    xs = np.cumsum([0, 1, 1, 2, 2, 1, 1, 3, 1]).astype(float)
    pos = np.stack([xs, np.zeros_like(xs)], 1)
    assert phi_gt(pos, 0, 1, 8) == pytest.approx(1.5)
    assert segment_phis(pos, np.array([0]), 1, 8)[0] == pytest.approx(1.5)
    # the paper's formula divides by T_A - 1 (7): that would be 12/7; we follow the released code (mean of 8 steps)
    assert phi_gt(pos, 0, 1, 8) != pytest.approx(12 / 7)


def test_phi_with_stride_and_rotation_invariance():
    pos = np.stack([np.arange(20) * 0.1, np.zeros(20)], 1)
    assert phi_gt(pos, 2, 2, 8) == pytest.approx(0.2)
    R = np.array([[0.6, -0.8], [0.8, 0.6]])
    assert phi_gt(pos @ R.T, 2, 2, 8) == pytest.approx(0.2)


def test_local_waypoints_and_normalisation():
    pos = np.stack([np.zeros(10), np.arange(10) * 0.5], 1)  # moving along +y
    yaw = np.full(10, math.pi / 2)
    wp = local_waypoints(pos, yaw, 0, 1, 8)
    np.testing.assert_allclose(wp[:, 0], 0.5 * np.arange(1, 9), atol=1e-12)
    np.testing.assert_allclose(wp[:, 1], 0.0, atol=1e-12)
    phi = phi_from_waypoints(wp)
    assert phi == pytest.approx(0.5)
    norm = normalise_trajectory(wp, phi)
    assert phi_from_waypoints(norm) == pytest.approx(1.0)
    again, old = renormalise_mean_step(norm * 3.0)
    assert old == pytest.approx(3.0)
    np.testing.assert_allclose(again, norm)


def test_deltas_round_trip():
    wp = np.random.default_rng(1).normal(size=(5, 8, 2))
    d = deltas(wp)
    np.testing.assert_allclose(d[:, 0], wp[:, 0])
    np.testing.assert_allclose(integrate_deltas(d), wp, atol=1e-12)


def test_unit_range_round_trip_and_merge():
    x = np.random.default_rng(2).normal(size=(100, 2)) * [2, 5] + [1, -1]
    a, b = MinMax.of(x[:50]), MinMax.of(x[50:])
    m = a.merge(b)
    assert m == MinMax.of(x)
    y = to_unit_range(x, m)
    assert y.min() == pytest.approx(-1.0) and y.max() == pytest.approx(1.0)
    np.testing.assert_allclose(from_unit_range(y, m), x, atol=1e-12)
    nomad = MinMax.nomad_default()
    np.testing.assert_allclose(to_unit_range(np.array([[-2.5, -4.0], [5.0, 4.0]]), nomad), [[-1, -1], [1, 1]])


def test_split_is_seeded_and_stable():
    ids = [f"t{i}" for i in range(2000)]
    s1 = {i: assign_split(i, "recon", 0, 0.1) for i in ids}
    # removing or adding other trajectories never moves one
    s2 = {i: assign_split(i, "recon", 0, 0.1) for i in ids[::3] + ["new1", "new2"]}
    assert all(s1[i] == s2[i] for i in ids[::3])
    frac = sum(v == "test" for v in s1.values()) / len(ids)
    assert 0.07 < frac < 0.13
    other = {i: assign_split(i, "recon", 1, 0.1) for i in ids}
    assert other != s1


def test_is_real_refuses_what_a_crafted_file_can_smuggle_in():
    """The one check every reader of untrusted numbers uses: bools, strings, NaN, infinities and huge ints fail."""
    import numpy as np

    from metricnet_data.core.checks import is_real

    for good in (0, 1.5, np.float32(2.0), np.int64(3), -7):
        assert is_real(good)
    for bad in (True, np.bool_(False), "1", None, [1.0], float("nan"), float("inf"), -float("inf"), 10 ** 400):
        assert not is_real(bad), bad
    assert is_real(0, 0, 1) and not is_real(0, 0, 1, lo_open=True)
    assert is_real(1, 0, 1) and not is_real(1, 0, 1, hi_open=True)
    assert not is_real(-0.1, 0, 1) and not is_real(1.1, 0, 1)
    assert is_real(4.0, 1, 8, integer=True) and not is_real(4.5, 1, 8, integer=True)


def test_a_numpy_weight_in_a_model_config_is_stored_as_a_plain_float():
    """is_real accepts NumPy scalars; the configs convert them, so the checkpoint's JSON meta reloads."""
    import json

    import numpy as np

    from metricnet_data.models.metricnet.model import MetricNetConfig
    from metricnet_data.models.nomad.model import PolicyConfig

    m = MetricNetConfig.from_dict({"aux_depth": np.float32(0.5)})
    p = PolicyConfig.from_dict({"aux_waypoints": np.int64(1)})
    assert type(m.aux_depth) is float and type(p.aux_waypoints) is float
    assert MetricNetConfig.from_dict(json.loads(json.dumps(m.to_dict()))).aux_depth == 0.5
    assert PolicyConfig.from_dict(json.loads(json.dumps(p.to_dict()))).aux_waypoints == 1.0
