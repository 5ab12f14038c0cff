"""Training under ``torchrun --nproc_per_node 2`` on CPU (gloo): a real 2-rank job through the training loop.

The job (``tests/ddp_job.py``) trains every recipe for a few steps; the ranks must read disjoint halves of each
global batch and end with identical parameters; one step on 2 ranks with batch B each must equal one process
with batch 2B; and a run stopped and resumed under torchrun must end where an uninterrupted one does.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ddp_job import B, config, datasets
from metricnet_data.training import loop
from metricnet_data.training.model_setup import build_model
from metricnet_data.training.run_data import action_stats_of

HERE = Path(__file__).parent


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    out = tmp_path_factory.mktemp("ddp")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(HERE.parent), str(HERE), os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(HERE / "ddp_job.py"), str(out)]
    r = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    return out


def _load(out, tag):
    return [torch.load(out / f"{tag}-rank{r}.pt", weights_only=True) for r in (0, 1)]


@pytest.mark.parametrize("kind", ["scalenet", "nomad", "flownav", "scalenet-features", "nomad-features",
                                  "flownav-features"])
def test_ranks_stay_identical_and_read_their_own_share(job, kind):
    r0, r1 = _load(job, f"few-{kind}")
    assert r0["world"] == r1["world"] == 2
    assert r0["seen"] and r1["seen"] and not set(r0["seen"]) & set(r1["seen"])  # each rank its own samples
    assert len(set(r0["seen"]) | set(r1["seen"])) == 6 * B  # together: the whole epoch (3 steps of 2B)
    assert r0["state"].keys() == r1["state"].keys()
    for k, v in r0["state"].items():
        assert torch.equal(v, r1["state"][k]), k
    # and they did train: the weights moved away from the initial ones
    torch.manual_seed(0)
    mk = kind.split("-")[0]
    init = build_model(mk, config(kind), None if mk == "scalenet" else
                            action_stats_of(datasets(kind, 6 * B)[0])).state_dict()
    assert any(not torch.equal(init[k], v) for k, v in r0["state"].items() if v.is_floating_point())


def test_two_ranks_batch_b_equal_one_process_batch_2b(job, tmp_path):
    r0, r1 = _load(job, "step-scalenet")
    assert not set(r0["seen"]) & set(r1["seen"]) and set(r0["seen"]) | set(r1["seen"]) == set(range(2 * B))
    one = {}
    build = loop.build_model

    def capture(*a, **k):
        one["model"] = build(*a, **k)
        return one["model"]

    loop.build_model = capture
    try:
        loop.train("scalenet", [], tmp_path / "run", config("scalenet"), datasets=datasets("scalenet", 2 * B),
                   say=lambda m: None)
    finally:
        loop.build_model = build
    model = one["model"]
    grads = {k: p.grad for k, p in model.named_parameters() if p.grad is not None}  # the step's gradient
    assert grads.keys() == r0["grads"].keys()
    gmax = max(float(g.abs().max()) for g in grads.values())
    num = sum(float(((g - r0["grads"][k]) ** 2).sum()) for k, g in grads.items())
    den = sum(float((g**2).sum()) for g in grads.values())
    assert (num / den) ** 0.5 < 1e-4  # the averaged 2-rank gradient is the batch-2B gradient
    for k, g in grads.items():
        torch.testing.assert_close(r0["grads"][k], g, rtol=1e-3, atol=1e-5 * gmax, msg=k)
    # the update: AdamW's first step is about lr * sign(g), so compare where the gradient is above round-off
    ref = model.state_dict()
    for k, v in r0["state"].items():
        if not v.is_floating_point():
            assert torch.equal(v, ref[k]), k
            continue
        mask = grads[k].abs() > 1e-7 if k in grads else torch.ones_like(v, dtype=torch.bool)
        torch.testing.assert_close(v[mask], ref[k][mask], rtol=1e-5, atol=1e-5, msg=k)  # buffers too: BN stats


def test_resume_under_torchrun_ends_where_an_uninterrupted_run_ends(job):
    whole, cut = _load(job, "whole-nomad"), _load(job, "cut-nomad")
    for r in (0, 1):
        for k, v in whole[r]["state"].items():
            assert torch.equal(v, cut[r]["state"][k]), (r, k)
