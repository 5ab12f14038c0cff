"""Guidance over several runs at once: each run's correction is the one its own call gives, bit for bit; the
vectorised ground plane and back projection give the points and planes of the per-candidate, per-pixel way."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from metricnet_data.evaluation import metricnav as mn

CFG = mn.MetricNavConfig(num_samples=4)
NCFG = mn.NaviDiffusorConfig()


def _scene(rng, box_x: float, box_y: float) -> np.ndarray:
    """Floor points plus one box obstacle at (box_x, box_y), robot frame."""
    floor = np.c_[rng.uniform(0, 6, 2000), rng.uniform(-2.5, 2.5, 2000), rng.normal(0, 0.01, 2000)]
    box = np.c_[rng.uniform(box_x, box_x + 0.5, 500), rng.uniform(box_y - 0.4, box_y + 0.4, 500),
                rng.uniform(0.0, 1.0, 500)]
    return np.concatenate([floor, box])


def _paths(rng, k: int) -> torch.Tensor:
    """k normalised paths (k, 8, 2) heading roughly forward."""
    steps = np.c_[rng.uniform(0.6, 1.2, (k, 8)), rng.normal(0.0, 0.4, (k, 8))]
    return torch.tensor(np.stack([steps[:, :8], steps[:, 8:]], -1).cumsum(1), dtype=torch.float32)


def _runs():
    """Guidances of five runs (MetricNav with goals, MetricNav without, NaviDiffusor, two sample counts) and
    their waypoints."""
    rng = np.random.default_rng(0)
    maps = [mn.cost_map_from_points(_scene(rng, 1.0 + 0.4 * r, 0.3 * r - 0.4), CFG, seed=r) for r in range(5)]
    no_goal = replace(CFG, variant="metricnav-no-goal")
    guides = [
        mn.make_guidance(maps[0], np.array([0.9, 0.3]), 0.31, CFG),
        mn.make_guidance(maps[1], np.array([0.6, -0.8]), 0.47, CFG),
        mn.make_guidance(maps[2], None, 0.25, no_goal),
        mn.make_navidiffusor_guidance(mn.navidiffusor_cost_map(_scene(rng, 1.5, 0.0), NCFG, seed=3), NCFG),
        mn.make_guidance(maps[4], np.array([1.0, 0.0]), 0.52, CFG),
    ]
    wps = [_paths(rng, k) for k in (4, 4, 4, 1, 6)]
    return guides, wps


def test_guide_batch_gives_each_run_its_own_correction_bit_for_bit():
    guides, wps = _runs()
    for step in range(10):
        alone = [g(w, step, 10) for g, w in zip(guides, wps)]
        batched = mn.BatchGuidance.guide_batch(guides, wps, step, 10)
        for a, b, g, w in zip(alone, batched, guides, wps):
            assert (a is None) == (b is None) == (not g.active(step, 10))
            if a is not None:
                assert a.shape == w.shape and torch.equal(a, b)
    last = mn.BatchGuidance.guide_batch(guides, wps, 9, 10)
    assert not torch.equal(last[0], last[1])  # each run its own map, goal and scale
    # one graph for the runs that share settings and sample count: runs 0 and 1 together
    assert guides[0].group_key(wps[0]) == guides[1].group_key(wps[1]) != guides[4].group_key(wps[4])


def test_metricnav_guidance_matches_the_papers_gradient_step():
    """mu * grad_A(alpha F_goal + beta F_coll) / phi at A = phi * A~, by autograd on the single-run costs."""
    guides, wps = _runs()
    g, w = guides[1], wps[1]
    a = (w * g.phi).clone().requires_grad_(True)
    total = CFG.beta * mn.collision_cost(a, g.cmap, CFG).sum() + CFG.alpha * mn.goal_cost(a, g.goal, CFG).sum()
    (grad,) = torch.autograd.grad(total, a)
    torch.testing.assert_close(g(w, 9, 10), CFG.mu * grad / g.phi, rtol=1e-5, atol=1e-7)


def test_policy_calls_each_batched_form_once_a_step(monkeypatch):
    """NoMaD's batched sampling: guided runs' corrections in one call per form a step, unguided runs untouched,
    and each run's result the one it gets alone (up to the batched U-Net's rounding)."""
    from metricnet_data.models.encoders.backbones import EfficientNetConfig
    from metricnet_data.models.nomad.model import NoMaD, PolicyConfig

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the closed loop's setting (tiny convolutions: threads only add contention)
    try:
        _check_policy_batches_guidance(monkeypatch, NoMaD, PolicyConfig, EfficientNetConfig)
    finally:
        torch.set_num_threads(threads)


def _check_policy_batches_guidance(monkeypatch, NoMaD, PolicyConfig, EfficientNetConfig):
    torch.manual_seed(0)
    model = NoMaD(PolicyConfig(down_dims=(16, 32), encoding=32, time_embed_dim=32, num_layers=1, num_heads=2,
                               image_size=32, effnet=EfficientNetConfig(width_coefficient=0.25,
                                                                        depth_coefficient=0.25))).eval()
    guides, _ = _runs()
    calls = []
    real = mn.MetricNavGuidance._guide_group.__func__

    def counted(cls, gs, wp):
        calls.append(len(gs))
        return real(cls, gs, wp)

    monkeypatch.setattr(mn.MetricNavGuidance, "_guide_group", classmethod(counted))
    ctx = torch.randn(4, model.cfg.encoding, generator=torch.Generator().manual_seed(0))
    counts = [4, 3, 4, 5]
    runs = [guides[0], None, guides[1], guides[3]]

    def gen(s):
        return torch.Generator().manual_seed(s)

    batched = model.sample_actions_batch(ctx, counts, runs, [gen(s) for s in range(4)])
    assert calls == [2, 2]  # MetricNav's last two steps, both MetricNav runs in one graph
    for r in range(4):
        alone = model.sample_actions(ctx[r:r + 1], counts[r], runs[r], gen(r))
        torch.testing.assert_close(batched[r], alone, atol=1e-4, rtol=0)
    free = model.sample_actions_batch(ctx, counts, [None] * 4, [gen(s) for s in range(4)])
    torch.testing.assert_close(free[1], batched[1], atol=1e-4, rtol=0)  # the unguided run: no correction
    for r in (0, 2, 3):
        assert (free[r] - batched[r]).abs().max() > 1e-4  # the guided ones moved


def _plane_per_candidate(pts, threshold, iterations, seed, max_tilt_deg=30.0):
    """The RANSAC of ``fit_ground_plane`` one candidate at a time (no refinement): the plane it keeps."""
    rng = np.random.default_rng(seed)
    cos_tilt = math.cos(math.radians(max_tilt_deg))
    best, best_count = None, 0
    for i, j, k in rng.integers(0, len(pts), size=(iterations, 3)):
        nrm = np.cross(pts[j] - pts[i], pts[k] - pts[i])
        ln = float(np.linalg.norm(nrm))
        if ln < 1e-9:
            continue
        nrm = nrm / ln
        nrm = -nrm if nrm[2] < 0 else nrm
        if nrm[2] < cos_tilt:
            continue
        off = -float(nrm @ pts[i])
        count = int((np.abs(pts @ nrm + off) < threshold).sum())
        if count > best_count:
            best, best_count = (nrm, off), count
    return best


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ground_plane_candidates_counted_at_once_pick_the_per_candidate_plane(seed, monkeypatch):
    pts = _scene(np.random.default_rng(seed), 2.0, 0.0)
    nrm, off = _plane_per_candidate(pts, 0.2, 50, seed)
    monkeypatch.setattr(mn, "_SUPPORT_CELLS", 7 * 50)  # blocks of 7 points: the block boundaries are exercised
    plane, inl = mn.fit_ground_plane(pts, 0.2, 50, seed)
    # the refinement starts from the chosen candidate's inliers
    assert np.array_equal(inl, np.abs(pts @ plane.normal + plane.offset) < 0.2)
    start = np.abs(pts @ nrm + off) < 0.2
    A = np.c_[pts[start, 0], pts[start, 1], np.ones(int(start.sum()))]
    coef = np.linalg.lstsq(A, pts[start, 2], rcond=None)[0]
    ref = np.array([-coef[0], -coef[1], 1.0])
    np.testing.assert_allclose(plane.normal, ref / np.linalg.norm(ref), rtol=0, atol=1e-12)
    wall = pts[:2000][:, [0, 2, 1]]  # the floor turned into a wall: no horizontal plane
    wall[:, 1] = 0.0
    assert mn.fit_ground_plane(wall, 0.2, 50, seed)[0] is None


@pytest.mark.parametrize("kind", ["range", "z"])
def test_points_from_depth_per_camera(kind):
    """Cached rays: each camera's points are those of ``Camera.unproject`` on its own pixels."""
    from metricnet_data.sim.camera import Camera

    rng = np.random.default_rng(4)
    depth = rng.uniform(0.2, 12.0, (24, 32))
    depth[3, 4], depth[5, 6], depth[7, 8] = 0.0, np.inf, 25.0  # no measurement, not finite, beyond max_depth
    cams = [Camera(width=32, height=24, fx=20.0, fy=20.0, cx=15.5, cy=11.5, xi=0.6, alpha=0.5, pitch=0.1),
            Camera(width=32, height=24, fx=14.0, fy=14.0, cx=15.5, cy=11.5, xi=0.6, alpha=0.5, pitch=0.1),
            Camera.pinhole_fov(32, 24, 90.0)]
    for _ in range(2):
        for cam in cams:
            for stride in (1, 3):
                vs, us = np.mgrid[0:24:stride, 0:32:stride]
                dd = depth[vs, us].reshape(-1)
                ok = np.isfinite(dd) & (dd > 0) & (dd < 20.0)
                pix = np.stack([us.reshape(-1), vs.reshape(-1)], 1).astype(np.float64)[ok]
                pc = cam.unproject(pix, dd[ok], kind=kind)
                want = cam.camera_to_robot(pc[np.isfinite(pc).all(axis=1)])
                got = mn.points_from_depth(depth, cam, stride=stride, max_depth=20.0, kind=kind)
                assert got.shape == want.shape and np.array_equal(got, want)
    with pytest.raises(ValueError, match="depth kind"):
        mn.points_from_depth(depth, cams[0], kind="disparity")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("flow", [False, True])
def test_guided_sampling_runs_on_cuda_and_matches_the_cpu(flow):
    """A policy on the GPU with guidance: the waypoints are normalised on the policy's device, the cost maps are
    read on the CPU, and the samples equal the CPU's within float rounding."""
    from metricnet_data.models.encoders.backbones import EfficientNetConfig
    from metricnet_data.models.nomad.flownav import FlowNav
    from metricnet_data.models.nomad.model import NoMaD, PolicyConfig

    torch.manual_seed(0)
    cls = FlowNav if flow else NoMaD
    model = cls(PolicyConfig(down_dims=(16, 32), encoding=32, time_embed_dim=32, num_layers=1, num_heads=2,
                             image_size=32, effnet=EfficientNetConfig(width_coefficient=0.25,
                                                                      depth_coefficient=0.25))).eval()
    guides, _ = _runs()
    ctx = torch.randn(2, model.cfg.encoding, generator=torch.Generator().manual_seed(0))
    counts, runs = [4, 3], [guides[0], guides[1]]
    cpu = model.sample_actions_batch(ctx, counts, runs, [torch.Generator().manual_seed(s) for s in range(2)])
    model.cuda()
    gpu = model.sample_actions_batch(ctx.cuda(), counts, runs, [torch.Generator().manual_seed(s) for s in range(2)])
    for a, b in zip(cpu, gpu):
        assert b.device.type == "cuda"
        torch.testing.assert_close(b.cpu(), a, atol=1e-3, rtol=0)
