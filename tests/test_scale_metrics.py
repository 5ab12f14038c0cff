"""MetricNet's figures split by turning and straight segments (core.scale_metrics)."""

from __future__ import annotations

import numpy as np
import pytest

from metricnet_data.core.scale_metrics import TURN_DEG, flat_metrics, heading_change_deg, scale_figures


def _arc(total_turn_deg: float, h: int = 8) -> np.ndarray:
    """A path of h unit steps whose heading turns evenly by total_turn_deg (the last step's heading)."""
    yaw = np.radians(np.linspace(0, total_turn_deg, h))
    steps = np.stack([np.cos(yaw), np.sin(yaw)], -1)
    return np.cumsum(steps, 0)


def test_heading_change_is_the_largest_step_heading():
    wp = np.stack([_arc(0), _arc(45), _arc(-90), _arc(170)])
    np.testing.assert_allclose(heading_change_deg(wp), [0, 45, 90, 170], atol=1e-9)
    np.testing.assert_allclose(heading_change_deg(wp * 0.37), [0, 45, 90, 170], atol=1e-9)  # scale-free
    np.testing.assert_allclose(heading_change_deg(np.array([[[0.0, 2.0]]])), [90])  # one waypoint: from the origin
    # a swerve that comes back to the start heading turned on the way
    swerve = np.cumsum([[1, 0], [1, 0], [0.7, 0.7], [0.7, 0.7], [0.7, -0.7], [0.7, -0.7], [1, 0], [1, 0]], 0)
    assert heading_change_deg(swerve[None].astype(float))[0] == pytest.approx(45)
    # a robot that stops: micrometre jitter sideways or backwards has no heading
    stop = np.concatenate([np.cumsum(np.tile([[1.0, 0.0]], (5, 1)), 0), [[5, 1e-6], [5 - 1e-6, 1e-6], [5, 0]]])
    assert heading_change_deg(stop[None])[0] == pytest.approx(0)
    assert heading_change_deg(np.zeros((1, 8, 2)))[0] == 0  # no step at all
    with pytest.raises(ValueError, match=r"\(N, H, 2\)"):
        heading_change_deg(np.zeros((3, 8)))


def test_figures_split_turning_and_straight():
    g = np.array([0.1, 0.2, 0.3, 0.4])
    p = np.array([0.1, 0.28, 0.3, 0.2])
    h = np.array([0.0, 10.0, TURN_DEG + 1, 90.0])
    f = scale_figures(g, p, h, train_mean_phi=0.25, constant_phi=0.05, strides=[1, 2, 3, 4])
    assert f["samples"] == 4 and f["turning"]["samples"] == 2 and f["straight"]["samples"] == 2
    assert f["mae_m"] == pytest.approx((0 + 0.08 + 0 + 0.2) / 4)
    assert f["straight"]["rel_err"] == pytest.approx((0 + 0.4) / 2)
    assert f["turning"]["rel_err"] == pytest.approx((0 + 0.5) / 2)
    assert f["baseline_mean_mae_m"] == pytest.approx((0.15 + 0.05 + 0.05 + 0.15) / 4)
    assert f["mae_over_mean_baseline"] == pytest.approx(f["mae_m"] / f["baseline_mean_mae_m"])
    assert f["share_off_by_1_5x"] == pytest.approx(0.25)  # 0.2 for 0.4 is 2x off; 0.28 for 0.2 is 1.4x
    assert f["by_stride"]["4"]["mae_m"] == pytest.approx(0.2)
    flat = flat_metrics(f)
    assert flat["turning_rel_err"] == f["turning"]["rel_err"] and flat["straight_samples"] == 2
    with pytest.raises(ValueError, match="equal 1-D"):
        scale_figures(g, p[:3], h, 0.25, 0.05)


def test_a_non_finite_prediction_counts_as_off():
    f = scale_figures(np.array([0.1, 0.2]), np.array([np.nan, 0.2]), np.array([0.0, 0.0]), 0.15, 0.05)
    assert f["share_off_by_1_5x"] == 0.5


def test_an_empty_part_has_no_figures():
    f = scale_figures(np.array([0.1, 0.2]), np.array([0.1, 0.2]), np.array([0.0, 5.0]), 0.15, 0.05)
    assert f["turning"] == {"samples": 0}
    assert "turning_rel_err" not in flat_metrics(f)
