"""MetricNav pieces: ground plane, cost map signs, costs and gradients, spherical k-means, selection."""

import math

import numpy as np
import torch

from metricnet_data.evaluation.metricnav import (
    MetricNavConfig,
    collision_cost,
    cost_map_from_obstacles,
    cost_map_from_points,
    fit_ground_plane,
    goal_direction,
    make_guidance,
    points_from_depth,
    select,
    spherical_kmeans,
)

CFG = MetricNavConfig()


def _box_scene_points(rng):
    """Floor points over x 0..6, y -2..2 plus a box obstacle at x 3..3.5, y -0.5..0.5 up to 1 m."""
    floor = np.c_[rng.uniform(0, 6, 3000), rng.uniform(-2, 2, 3000), rng.normal(0, 0.01, 3000)]
    box = np.c_[rng.uniform(3.0, 3.5, 800), rng.uniform(-0.5, 0.5, 800), rng.uniform(0.0, 1.0, 800)]
    high = np.c_[rng.uniform(0, 6, 200), rng.uniform(-2, 2, 200), np.full(200, 3.5)]  # ceiling: ignored
    return np.concatenate([floor, box, high])


def test_ground_plane_ransac_finds_floor():
    pts = _box_scene_points(np.random.default_rng(0))
    plane, inl = fit_ground_plane(pts, 0.2, 100, seed=0)
    assert plane is not None and plane.normal[2] > 0.99 and abs(plane.offset) < 0.02
    assert inl[:3000].mean() > 0.99


def test_cost_map_negative_inside_positive_outside():
    pts = _box_scene_points(np.random.default_rng(1))
    cmap = cost_map_from_points(pts, CFG)
    assert cmap.shape == (201, 151)
    inside = cmap.sdf[cmap.cell(3.25, 0.0)]
    assert inside < 0
    for x, y in [(1.0, 0.0), (3.25, 1.5), (5.0, 0.0), (3.25, -1.2), (0.0, -3.0)]:
        assert cmap.sdf[cmap.cell(x, y)] > 0, (x, y)
    # grows with distance from the obstacle (up to the truncation)
    assert cmap.sdf[cmap.cell(2.0, 0.0)] > cmap.sdf[cmap.cell(2.8, 0.0)] > 0
    # every occupied cell negative, every free cell positive
    occ = cmap.sdf < 0
    assert occ.sum() > 100
    s = cmap.sample(torch.tensor([[3.25, 0.0], [1.0, 0.0]]))
    assert s[0] < 0 < s[1]


def test_collision_gradient_pushes_away_from_obstacle():
    obst = np.stack(np.meshgrid(np.arange(2.0, 2.6, 0.04), np.arange(-0.3, 0.3, 0.04)), -1).reshape(-1, 2)
    cmap = cost_map_from_obstacles(obst, CFG)
    # a straight trajectory passing just left of the obstacle
    wp = torch.tensor(np.stack([np.linspace(0.4, 3.2, 8), np.full(8, 0.45)], 1)[None], dtype=torch.float32)
    guid = make_guidance(cmap, None, 1.0, MetricNavConfig(variant="navidiffusor"))
    assert guid(wp, 0, 10) is None  # only the last steps are guided
    corr = guid(wp, 9, 10)
    assert corr.shape == wp.shape
    near = (wp[0, :, 0] > 1.9) & (wp[0, :, 0] < 2.7)
    assert ((wp - corr)[0, near, 1] > wp[0, near, 1]).all()  # A - correction: further left, away from the box
    # a path through the box costs more than one beside it
    through = wp.clone()
    through[..., 1] = 0.0
    assert collision_cost(through, cmap, CFG)[0] > collision_cost(wp, cmap, CFG)[0]


def test_goal_guidance_turns_towards_goal():
    cmap = cost_map_from_obstacles(np.zeros((0, 2)), CFG)
    wp = torch.tensor(np.stack([np.arange(1, 9) * 0.25, np.zeros(8)], 1)[None], dtype=torch.float32)
    corr = make_guidance(cmap, np.array([0.0, 1.0]), 1.0, CFG)(wp, 9, 10)
    assert (wp - corr)[0, CFG.goal_waypoint, 1] > 0


def test_spherical_kmeans_picks_majority_direction():
    rng = np.random.default_rng(3)
    ang = np.concatenate([rng.normal(0.0, 0.05, 22), rng.normal(1.2, 0.05, 10), rng.normal(-1.3, 0.05, 8)])
    rng.shuffle(ang)
    d = np.stack([np.cos(ang), np.sin(ang)], 1)
    c, labels = spherical_kmeans(d, 3, seed=0)
    assert sorted(np.bincount(labels, minlength=3).tolist()) == [8, 10, 22]
    wp = np.zeros((40, 8, 2))
    wp[:, 4] = d * 2.0
    g = goal_direction(wp, CFG)
    assert abs(math.atan2(g[1], g[0])) < 0.1
    assert np.isclose(np.linalg.norm(g), 1.0)


def test_select_balances_goal_and_collision():
    obst = np.stack(np.meshgrid(np.arange(1.0, 1.6, 0.04), np.arange(-0.3, 0.3, 0.04)), -1).reshape(-1, 2)
    cmap = cost_map_from_obstacles(obst, CFG)
    straight = np.stack([np.arange(1, 9) * 0.25, np.zeros(8)], 1)
    left = np.stack([np.arange(1, 9) * 0.25, np.arange(1, 9) * 0.12], 1)
    far_left = np.stack([np.zeros(8), np.arange(1, 9) * 0.25], 1)
    i, info = select(np.stack([straight, left, far_left]), cmap, np.array([1.0, 0.0]), CFG)
    assert i == 1  # straight collides, far-left ignores the goal


def test_points_from_depth_flat_floor_pinhole_and_fisheye():
    from metricnet_data.sim.camera import Camera

    for cam in (Camera.pinhole_fov(32, 24, 90.0, height_m=0.5), Camera.fisheye_180(32, 32, height_m=0.5)):
        d, ok = cam.rays()
        rob = d @ cam.robot_from_camera().T
        with np.errstate(divide="ignore", invalid="ignore"):
            rng_ = np.where(ok & (rob[..., 2] < -1e-3), 0.5 / -rob[..., 2], 0.0)
        pts = points_from_depth(rng_, cam)
        assert len(pts) > 50
        assert np.allclose(pts[:, 2], 0.0, atol=1e-6)
        assert (pts[:, 0] > 0).all()


def _tiny_depth_anything(folder):
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    b = Dinov2Config(hidden_size=32, num_hidden_layers=4, num_attention_heads=2, intermediate_size=64, patch_size=14,
                     image_size=56, out_features=["stage1", "stage2", "stage3", "stage4"], out_indices=[1, 2, 3, 4],
                     reshape_hidden_states=False, apply_layernorm=True)
    c = DepthAnythingConfig(backbone_config=b, fusion_hidden_size=16, neck_hidden_sizes=[8, 16, 32, 32],
                            head_hidden_size=8, reassemble_hidden_size=32, depth_estimation_type="metric", max_depth=20)
    torch.manual_seed(0)
    DepthAnythingForDepthEstimation(c).save_pretrained(str(folder))
    return folder


def test_depth_model_from_local_folder_and_bad_files(tmp_path):
    import pytest

    from metricnet_data.models.encoders.depth import DepthModel
    from metricnet_data.models.io.weights import WeightsError
    from metricnet_data.sim.camera import Camera

    dm = DepthModel(_tiny_depth_anything(tmp_path / "da"), input_size=56)
    cam = Camera.fisheye_180(24, 24, height_m=0.5)
    d = dm.predict(np.full((24, 24, 3), 120, np.uint8), cam)
    assert d.shape == (24, 24) and np.isfinite(d).all() and (d >= 0).all()
    pts = points_from_depth(d, cam)
    assert pts.shape[1] == 3
    bad = tmp_path / "bad.safetensors"
    from safetensors.torch import save_file

    save_file({"x": torch.zeros(2)}, str(bad))
    with pytest.raises(WeightsError, match="bad.safetensors"):
        DepthModel(bad)
    with pytest.raises(FileNotFoundError, match="nope"):
        DepthModel(tmp_path / "nope")


def test_guidance_is_the_metric_gradient_step_in_normalised_units():
    obst = np.stack(np.meshgrid(np.arange(2.0, 2.6, 0.04), np.arange(-0.3, 0.3, 0.04)), -1).reshape(-1, 2)
    cmap = cost_map_from_obstacles(obst, CFG)
    phi = 0.3
    wp = torch.tensor(np.stack([np.arange(1, 9) * 1.0, np.linspace(0, 1, 8)], 1)[None], dtype=torch.float32)
    goal = np.array([0.6, 0.8])
    corr = make_guidance(cmap, goal, phi, CFG)(wp, 9, 10)
    a = (wp * phi).clone().requires_grad_(True)
    from metricnet_data.evaluation.metricnav import goal_cost

    f = CFG.alpha * goal_cost(a, torch.tensor(goal, dtype=torch.float32), CFG).sum() + CFG.beta * collision_cost(
        a, cmap, CFG).sum()
    (g,) = torch.autograd.grad(f, a)
    # the metric waypoints move by exactly -mu * grad_A F
    assert torch.allclose(corr * phi, CFG.mu * g, atol=1e-7)
