"""The CPU training path's speed-ups keep what is trained: the batched fetch gives the bytes of the per-sample one,
bf16 autocast is a checked recipe setting and a bf16 run repeats exactly."""

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from torch.utils.data import default_collate

from dataset_factory import make_dataset, small_cached_run
from metricnet_data.models.encoders.frame_encoder import FrameEncoder
from metricnet_data.models.io import checkpoint as ckpt
from metricnet_data.training import recipe as recipe_mod
from metricnet_data.training.datasets import MetricNetDataset, PolicyDataset
from metricnet_data.training.features import build_cache
from metricnet_data.training.loop import train
from metricnet_data.training.recipe import resolve_config
from metricnet_data.training.run_data import make_loader

SIZE = (128, 96)


@pytest.fixture(scope="module")
def cached(tmp_path_factory):
    root = make_dataset(tmp_path_factory.mktemp("fast") / "ds", n_traj=4, frames=40, image_size=(64, 48),
                        test_fraction=0.25)
    plain = FrameEncoder("lite0", SIZE, layer="stride16")
    build_cache(root, plain, say=lambda m: None)
    build_cache(root, FrameEncoder.for_spec(plain.spec.mirrored()), say=lambda m: None)
    return root, plain.spec


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A few dozen segments: a training run of a few steps."""
    return small_cached_run(tmp_path_factory.mktemp("fast-run") / "ds", SIZE)


def _same_bytes(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert a[k].contiguous().numpy().tobytes() == b[k].contiguous().numpy().tobytes(), k


@pytest.mark.parametrize("epoch", [0, 3])
def test_the_batched_fetch_equals_the_per_sample_collation(cached, epoch):
    """get_batch (one feature read per trajectory, vectorised labels) returns the bytes that collating the
    samples one by one gives: the same goal, negative and mirror draws, features, waypoints and actions."""
    root, spec = cached
    pol = PolicyDataset([root], "train", features=spec, context=4, horizon=8, mirror=0.5, negative_prob=0.3)
    met = MetricNetDataset([root], "train", features=spec, mirror=0.5)
    for ds in (pol, met):
        ds.set_epoch(epoch)
        idx = np.random.default_rng(epoch).permutation(len(ds))[:48].tolist()
        got = ds.get_batch(idx)
        _same_bytes(got, default_collate([ds[i] for i in idx]))
    plans = [pol.plan(i) for i in idx]
    assert any(p.negative for p in plans) and any(p.mirror for p in plans) and not all(p.mirror for p in plans)
    with pytest.raises(IndexError):
        met.get_batch([0, len(met)])


def test_the_loader_builds_each_batch_at_once(cached):
    root, spec = cached
    ds = PolicyDataset([root], "train", features=spec, context=4, horizon=8)
    batches = [[3, 1, 2, 0], [5, 4, 7, 6]]
    for got, b in zip(make_loader(ds, batches, 0, 0, 0, False), batches):
        _same_bytes(got, default_collate([ds[i] for i in b]))


def test_autocast_is_a_checked_recipe_setting():
    assert resolve_config("nomad", "nomad-cpu", {"train": {"autocast": "none"}})["train"]["autocast"] == "none"
    with pytest.raises(ValueError, match="train.autocast must be one of none, bf16"):
        resolve_config("nomad", "nomad-cpu", {"train": {"autocast": "fp16"}})
    for name in ("scalenet-cpu", "nomad-cpu", "flownav-cpu"):
        kind = name.split("-")[0]
        assert resolve_config(kind, name)["train"]["autocast"] == "bf16"
    assert resolve_config("nomad", "nomad")["train"]["autocast"] == "none"


def _weights(run) -> dict:
    return load_file(str(ckpt.latest_checkpoint(run) / "model.safetensors"))


def _run(root, out, kind: str, autocast: str) -> bytes:
    over = {"train": {"epochs": 1, "batch_size": 8, "autocast": autocast, "deterministic": True,
                      "eval_max_batches": 1},
            "model": {"encoding": 32, "down_dims": [16, 32], "unet_groups": 4} if kind != "scalenet"
            else {"d_model": 32, "ff_dim": 64, "features": {"layer": "stride16"}}}
    cfg = resolve_config(kind, f"{kind}-cpu", over)
    train(kind, [str(root)], str(out), cfg, say=lambda m: None)
    return (ckpt.latest_checkpoint(out) / "model.safetensors").read_bytes()


@pytest.mark.skipif(not recipe_mod.cpu_has_native_bf16(), reason="this CPU has no native bf16")
def test_a_bf16_run_repeats_exactly_and_differs_from_fp32(small, tmp_path):
    root = small
    a = _run(root, tmp_path / "a", "nomad", "bf16")
    assert a == _run(root, tmp_path / "b", "nomad", "bf16")
    _run(root, tmp_path / "c", "nomad", "none")
    w, w32 = _weights(tmp_path / "a"), _weights(tmp_path / "c")
    assert sorted(w) == sorted(w32) and not all(torch.equal(w[k], w32[k]) for k in w)  # the forward ran in bf16
    assert all(v.dtype == torch.float32 for v in w.values() if v.is_floating_point())  # fp32 weights


def test_without_native_bf16_the_run_stays_fp32_and_says_so(small, tmp_path, monkeypatch):
    root = small
    monkeypatch.setattr(recipe_mod, "cpu_has_native_bf16", lambda: False)
    notes = []
    over = {"train": {"epochs": 1, "batch_size": 8, "autocast": "bf16", "deterministic": True, "eval_max_batches": 1},
            "model": {"d_model": 32, "ff_dim": 64, "features": {"layer": "stride16"}}}
    train("scalenet", [str(root)], str(tmp_path / "a"), resolve_config("scalenet", "scalenet-cpu", over),
          say=notes.append)
    assert any("no native bf16" in n for n in notes)
    over["train"]["autocast"] = "none"
    train("scalenet", [str(root)], str(tmp_path / "b"), resolve_config("scalenet", "scalenet-cpu", over),
          say=lambda m: None)
    a, b = _weights(tmp_path / "a"), _weights(tmp_path / "b")
    assert sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)  # fp32: the weights of autocast none
