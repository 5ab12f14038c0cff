"""Lockstep closed loop: runs advance together, one batched policy call a step, each run with its own noise."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from test_eval_closed_loop import make_benchmark


@pytest.fixture(scope="module")
def bench(tmp_path_factory) -> Path:
    return make_benchmark(tmp_path_factory.mktemp("lockstep") / "bench", episodes=2, size=32)


@pytest.fixture(scope="module")
def nomad(tmp_path_factory) -> Path:
    from untrained_runs import make_untrained_run

    return make_untrained_run("nomad", tmp_path_factory.mktemp("runs") / "nomad")


@pytest.fixture(scope="module")
def scalenet(tmp_path_factory) -> Path:
    from untrained_runs import make_untrained_run

    return make_untrained_run("scalenet", tmp_path_factory.mktemp("runs") / "scalenet")


class _Batching:
    """A batching policy whose samples depend on the frames, the goal and the generator: misrouted requests or a
    shared noise stream change the results."""

    privileged = False
    kind = "fake"

    def __init__(self):
        self.batches: list[int] = []

    def sample(self, context, goal, k, guidance=None, generator=None):
        import torch

        m = float(np.mean(context[-1])) / 255.0 + (0.0 if goal is None else float(np.mean(goal)) / 512.0)
        noise = torch.randn((k, 8, 2), generator=generator).numpy()
        wp = np.zeros((k, 8, 2), np.float32)
        wp[..., 0] = np.arange(1, 9)
        wp[..., 1] = np.cumsum(0.3 * (m - 0.4) + 0.2 * noise[..., 1], axis=1)
        return wp

    def sample_batch(self, requests):
        self.batches.append(len(requests))
        return [self.sample(r.context, r.goal, r.num_samples, r.guidance, r.generator) for r in requests]


def _jobs(bench, cond, cfg) -> list[tuple]:
    """(episode, world, topomap, condition, config, seed, camera) for every benchmark episode x seeds 0 and 1."""
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.sim_world import SimWorld

    jobs = []
    for ep in load_episodes(bench):
        world = SimWorld(ep, render_size=32)
        topo = ep.images(size=(world.camera.width, world.camera.height))
        for seed in (0, 1):
            jobs.append((ep, world, topo, cond, cfg, seed, world.camera))
    return jobs


def _key(r) -> tuple:
    return (r.episode_id, r.seed, r.steps, r.fraction, r.distance, r.collided, r.path.tobytes())


def test_lockstep_runs_each_episode_as_it_runs_alone(bench):
    from metricnet_data.evaluation.closed_loop import run_episode, run_lockstep
    from metricnet_data.evaluation.conditions import Condition, LoopConfig

    cfg = LoopConfig(max_steps=12)
    cond = Condition("fake", "constant", "velocity")
    jobs = _jobs(bench, cond, cfg)
    pol = _Batching()
    together = run_lockstep([(*j, pol) for j in jobs])
    assert max(pol.batches) == len(jobs)  # one call served every live run
    alone = [run_episode(*j[:6], camera=j[6], policy=_Batching()) for j in jobs]
    assert [_key(r) for r in together] == [_key(r) for r in alone]
    assert len({r.path.tobytes() for r in together}) == len(jobs)  # the runs differ: the check can fail
    assert all(r.seconds > 0 for r in together)


def test_sample_batch_keeps_each_runs_noise(nomad, monkeypatch):
    import torch

    monkeypatch.setenv("METRICNET_TRACE", "0")  # eager: the same numbers as the traced U-Net, no tracing cost
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the closed loop's setting
    try:
        _check_sample_batch(nomad)
    finally:
        torch.set_num_threads(threads)


def _check_sample_batch(nomad):
    import torch

    from metricnet_data.models import load_policy
    from metricnet_data.models.io.handles import SampleRequest

    h = load_policy(nomad)
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(6)]

    def gen(s):
        g = torch.Generator()
        g.manual_seed(s)
        return g

    reqs = [SampleRequest(frames[:4], frames[4], 3, None, gen(1)), SampleRequest(frames[1:5], None, 5, None, gen(2)),
            SampleRequest(frames[2:6], frames[0], 2, None, gen(3))]
    batched = h.sample_batch(reqs)
    one = h.sample(frames[:4], frames[4], 3, None, gen(1))
    assert np.array_equal(h.sample_batch([SampleRequest(frames[:4], frames[4], 3, None, gen(1))])[0], one)
    for r, b, s in zip(reqs, batched, (1, 2, 3)):
        alone = h.sample(r.context, r.goal, r.num_samples, None, gen(s))
        assert b.shape == alone.shape == (r.num_samples, 8, 2)
        np.testing.assert_allclose(b, alone, atol=1e-4)  # the batched matmuls' rounding at most
    assert not np.allclose(batched[0][:2], batched[2])  # another generator, other samples


@pytest.mark.slow  # two spawned workers
def test_lockstep_report_does_not_depend_on_workers(bench, nomad, scalenet, tmp_path, monkeypatch):
    from metricnet_data.evaluation.benchmark import EvalSimSpec, run_eval_sim

    monkeypatch.setenv("METRICNET_TRACE", "0")  # the workers inherit it: no tracing cost
    out = {}
    for w in (1, 2):
        spec = EvalSimSpec(episodes=str(bench), policy=[str(nomad)], scale=["constant", f"scalenet:{scalenet}"],
                           control=["velocity"], seeds=2, max_steps=5, render_size=32, plots=0, workers=w, batch_runs=3)
        assert run_eval_sim(spec, tmp_path / f"w{w}") == 0
        out[w] = (tmp_path / f"w{w}" / "results.json").read_bytes()
    assert out[1] == out[2]
    doc = json.loads(out[1])
    assert doc["settings"]["loop"]["batch_runs"] == 3 and len(doc["results"]) == 8


class _Scaling:
    """A MetricNet handle whose phi depends on the frame and each trajectory: a misrouted frame or trajectory
    changes the results. It records the requests of each batched call."""

    def __init__(self):
        self.batches: list[int] = []

    def predict(self, frame, waypoints_norm):
        wp = np.asarray(waypoints_norm, dtype=np.float64)
        return (0.05 + 0.1 * float(np.mean(frame)) / 255.0 + 0.01 * np.abs(wp[:, -1, 1])).astype(np.float32)

    def predict_batch(self, requests):
        self.batches.append(len(requests))
        return [self.predict(r.frame, r.waypoints_norm) for r in requests]


@pytest.mark.parametrize("guidance", ["none", "metricnav"])
def test_lockstep_batches_metricnet_over_the_runs(bench, guidance):
    from metricnet_data.evaluation.closed_loop import run_episode, run_lockstep
    from metricnet_data.evaluation.conditions import Condition, LoopConfig
    from metricnet_data.evaluation.controllers import NetworkScale

    cfg = LoopConfig(max_steps=6)
    cond = Condition("fake", "scalenet:fake", "position", guidance, depth="sim")
    jobs = _jobs(bench, cond, cfg)
    h = _Scaling()
    together = run_lockstep([(*j, _Batching(), NetworkScale(h)) for j in jobs])
    assert max(h.batches) == len(jobs)  # one predict_batch call served every live run
    alone = [run_episode(*j[:6], camera=j[6], policy=_Batching(), scale=NetworkScale(_Scaling())) for j in jobs]
    assert [_key(r) for r in together] == [_key(r) for r in alone]
    assert len({r.path.tobytes() for r in together}) == len(jobs)


def test_predict_batch_matches_predict(tmp_path):
    import torch

    from metricnet_data.models import load_metricnet
    from metricnet_data.models.io.handles import PredictRequest
    from untrained_runs import make_untrained_run

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the closed loop's setting
    try:
        h = load_metricnet(make_untrained_run("scalenet", tmp_path / "scalenet"))
        rng = np.random.default_rng(0)
        frames = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
        wps = [np.cumsum(rng.normal(0.5, 0.4, (k, 8, 2)), axis=1).astype(np.float32) for k in (5, 1, 7, 3)]
        reqs = [PredictRequest(frames[0], wps[0]), PredictRequest(frames[1], wps[1]),
                PredictRequest(frames[2], wps[2]), PredictRequest(frames[0], wps[3])]  # a frame asked twice
        batched = h.predict_batch(reqs)
        for r, b in zip(reqs, batched):
            alone = h.predict(r.frame, r.waypoints_norm)
            assert b.shape == alone.shape == (len(r.waypoints_norm),) and b.dtype == np.float32
            np.testing.assert_allclose(b, alone, rtol=1e-4)  # the batched matmuls' rounding at most
        assert np.array_equal(h.predict_batch(reqs[:1])[0], h.predict(frames[0], wps[0]))
        other = h.predict_batch([PredictRequest(frames[1], wps[0])])[0]
        assert not np.allclose(other, batched[0], rtol=1e-3)  # another frame, another phi: the check can fail
    finally:
        torch.set_num_threads(threads)
