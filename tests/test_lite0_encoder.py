"""`model.encoder: lite0`: EfficientNet-Lite0 as the trainable image encoder of the paper recipes (NoMaD, FlowNav,
MetricNet), initialised from the ImageNet weights installed with the package."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from metricnet_data.models.io import checkpoint as ckpt
from metricnet_data.models.encoders.lite0 import Lite0Encoder, lite0_weights_path, normalise_lite0, read_lite0_state
from metricnet_data.models.io.weights import sha256_of
from metricnet_data.training.recipe import resolve_config
from metricnet_data.training.loop import train
from metricnet_data.training.model_setup import build_model, load_pretrained
from toy_data import ToyPolicyDataset, ToyScaleDataset

QUIET = dict(say=lambda m: None)
RUN = {"epochs": 1, "batch_size": 4, "amp": False, "compile": False, "workers": 0, "warmup_epochs": 0,
       "checkpoint_every_steps": 0}
SMALL_POLICY = {"encoder": "lite0", "image_size": 32, "encoding": 32, "num_layers": 1, "down_dims": [16, 32],
                "time_embed_dim": 32}
SMALL_SCALE = {"encoder": "lite0", "image_size": 32, "d_model": 32, "num_layers": 1, "num_heads": 2, "ff_dim": 64,
               "use_depth": False}


def _cfg(kind: str, extra: dict | None = None) -> dict:
    model = dict(SMALL_SCALE if kind == "scalenet" else SMALL_POLICY, **(extra or {}))
    if kind == "flownav":
        model["use_depth"] = False
    return resolve_config(kind, kind, {"model": model, "train": RUN})


def test_initial_weights_are_the_wheels():
    wheel, _, _ = read_lite0_state()
    pol = build_model("nomad", _cfg("nomad"))
    load_pretrained(pol, "nomad", None, None, **QUIET)
    obs = pol.encoder.obs_encoder.net.state_dict()
    assert isinstance(pol.encoder.obs_encoder.net._bn0, torch.nn.GroupNorm)  # NoMaD's rule: BatchNorm -> GroupNorm
    assert obs and all(torch.equal(v, wheel[k]) for k, v in obs.items())  # affine weights of the norms included
    assert not any(k.endswith("running_mean") for k in obs)
    goal = pol.encoder.goal_encoder.net.state_dict()
    stem = wheel["_conv_stem.weight"]
    assert torch.equal(goal["_conv_stem.weight"], torch.cat([stem, stem], dim=1) / 2)  # current + goal frames
    assert all(torch.equal(v, wheel[k]) for k, v in goal.items() if k != "_conv_stem.weight")

    net = build_model("scalenet", _cfg("scalenet"))
    load_pretrained(net, "scalenet", None, None, **QUIET)
    img = net.image_encoder.net.state_dict()
    assert isinstance(net.image_encoder.net._bn0, torch.nn.BatchNorm2d)  # MetricNet keeps BatchNorm
    assert sorted(img) == sorted(wheel) and all(torch.equal(v, wheel[k]) for k, v in img.items())


def test_imagenet_inputs_reach_lite0_in_its_own_normalisation():
    from metricnet_data.models.encoders.backbones import IMAGENET_MEAN, IMAGENET_STD

    rgb = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (2, 3, 32, 32), dtype=np.uint8))
    imagenet = (rgb.float() / 255 - torch.tensor(IMAGENET_MEAN)[:, None, None]) / torch.tensor(IMAGENET_STD)[:, None, None]
    enc = Lite0Encoder(32)
    seen = {}
    enc.net._conv_stem.register_forward_pre_hook(lambda m, a: seen.setdefault("x", a[0]))
    enc.extract_features(imagenet)
    assert torch.allclose(seen["x"], normalise_lite0(rgb), atol=1e-5)


@pytest.mark.parametrize("kind", ["nomad", "flownav", "scalenet"])
def test_a_training_step_trains_lite0_and_the_run_loads_back(tmp_path, kind):
    from metricnet_data.models import load_metricnet, load_policy

    data = ToyScaleDataset(4, 32, seed=0) if kind == "scalenet" else ToyPolicyDataset(4, 32, seed=0)
    train(kind, [], tmp_path / "run", _cfg(kind), datasets=(data, None), **QUIET)
    folder = ckpt.latest_checkpoint(tmp_path / "run")
    meta = ckpt.read_meta(folder)
    assert meta.model["encoder"] == "lite0"
    lite = meta.weights["lite0"]
    assert lite["sha256"] == sha256_of(lite0_weights_path()) and lite["trained"] is True
    w = ckpt.read_weights(folder)
    wheel, _, _ = read_lite0_state()
    pre = "image_encoder.net." if kind == "scalenet" else "encoder.obs_encoder.net."
    trained = {k[len(pre):]: v for k, v in w.items() if k.startswith(pre)}
    assert len(trained) >= 100
    changed = [k for k, v in trained.items() if v.is_floating_point() and not torch.equal(v, wheel[k])]
    assert "_conv_stem.weight" in changed and any(k.startswith("_blocks.15.") for k in changed)
    handle = load_metricnet(tmp_path / "run") if kind == "scalenet" else load_policy(tmp_path / "run")
    enc = handle.model.image_encoder if kind == "scalenet" else handle.model.encoder.obs_encoder
    assert isinstance(enc, Lite0Encoder)
    ref = w if kind == "scalenet" else ckpt.read_weights(folder, ema=True)
    got = handle.model.state_dict()
    assert all(torch.equal(got[k], ref[k]) for k in ref)


def test_lite0_settings_that_do_not_fit_are_refused(tmp_path):
    with pytest.raises(ValueError, match="--weights-effnet"):
        train("nomad", [], tmp_path / "r", _cfg("nomad"), weights_effnet=str(tmp_path / "b0.pth"),
              datasets=(ToyPolicyDataset(4, 32), None), **QUIET)
    with pytest.raises(ValueError, match="model.encoder 'lite1'"):
        build_model("nomad", _cfg("nomad", {"encoder": "lite1"}))
    both = _cfg("scalenet")  # a config that names the image encoder and cached features (a recipe file could)
    both["model"]["features"] = dict(both["model"].get("features") or {}, encoder="lite0", input_size=[128, 96])
    with pytest.raises(ValueError, match="set one of them"):
        build_model("scalenet", both)
