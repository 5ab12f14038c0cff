"""Depth-Anything-V2 against the real files' layouts: original checkpoints (keys and shapes from a manifest read off the
upstream code), both transformers attention naming schemes, the metric-head check, the original's preprocessing and
position-embedding interpolation."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from metricnet_data.models.encoders.depth import (
    DepthModel,
    build_from_original,
    check_metric_head,
    input_size_for,
    metric_config,
    preprocess,
)
from metricnet_data.models.encoders.backbones import (
    DepthEncoderConfig,
    build_dinov2,
    dav2_position_embeddings,
)
from metricnet_data.models.io.weights import (
    WeightsError,
    load_depth_weights,
    map_depth_anything_keys,
    to_naming_of,
    uses_legacy_attention_names,
)

DATA = Path(__file__).parent / "data"
MANIFEST = json.loads((DATA / "depth_anything_v2_keys.json").read_text())
NAMES = json.loads((DATA / "transformers_dinov2_names.json").read_text())
VITS = "depth_anything_v2_vits.pth"
VITB_METRIC = "depth_anything_v2_metric_hypersim_vitb.pth"


def _manifest_state(name, device="meta", seed=0):
    g = torch.Generator().manual_seed(seed)
    out = {}
    for k, shape in MANIFEST["files"][name]["keys"].items():
        if device == "meta":
            out[k] = torch.empty(shape, device="meta")
        elif k.endswith("gamma"):
            out[k] = torch.ones(shape)
        elif "norm" in k and k.endswith("weight") and len(shape) == 1:
            out[k] = torch.ones(shape)
        else:
            out[k] = torch.randn(shape, generator=g) * 0.02
    return out


def _legacy(keys):
    """The transformers 4.x names of a 5.x state dict's keys (per the recorded naming manifest)."""
    pairs = [(NAMES["current_5x"][p].split("{i}.")[1].split("{")[0], NAMES["legacy_4x"][p].split("{i}.")[1].split("{")[0])
             for p in ("query", "key", "value", "output")]
    out = []
    for k in keys:
        for new, old in pairs:
            k = k.replace("." + new, "." + old)
        out.append(k)
    return out


def _layout(sd):
    return {k: tuple(v.shape) for k, v in sd.items()}


def test_manifest_records_its_source():
    assert MANIFEST["source"]["repo"] == "DepthAnything/Depth-Anything-V2" and len(MANIFEST["source"]["commit"]) == 40
    assert len(MANIFEST["files"][VITS]["keys"]) == len(MANIFEST["files"][VITB_METRIC]["keys"]) == 239


def test_original_vits_file_fills_the_depth_encoder_exactly_in_both_naming_schemes():
    with torch.device("meta"):
        enc = build_dinov2(DepthEncoderConfig())  # ViT-S/14 at 518, the paper's
    target = _layout(enc.state_dict())
    mapped = map_depth_anything_keys(_manifest_state(VITS), Path(VITS))
    assert _layout(to_naming_of(mapped, target)) == target  # names and shapes: 0 missing, 0 unexpected
    legacy_target = dict(zip(_legacy(target), target.values()))
    assert uses_legacy_attention_names(legacy_target) and not uses_legacy_attention_names(target)
    assert _layout(to_naming_of(mapped, legacy_target)) == legacy_target
    assert "encoder.layer.0.attention.attention.query.weight" in legacy_target  # what 4.x names it


def test_original_metric_vitb_file_fills_the_whole_depth_anything_model():
    from transformers import DepthAnythingForDepthEstimation

    with torch.device("meta"):
        net = DepthAnythingForDepthEstimation(metric_config(768, 12, 20.0))
    target = _layout(net.state_dict())
    mapped = map_depth_anything_keys(_manifest_state(VITB_METRIC), Path(VITB_METRIC), with_head=True)
    got = _layout(to_naming_of(mapped, target))
    assert set(target) - set(got) == set() and set(got) - set(target) == set()
    assert got == target
    legacy_target = dict(zip(_legacy(target), target.values()))
    assert _layout(to_naming_of(mapped, legacy_target)) == legacy_target
    # the fusion blocks run in reverse: refinenet4 is transformers' fusion layer 0
    m = map_depth_anything_keys({"depth_head.scratch.refinenet4.out_conv.bias": torch.zeros(1),
                                 "depth_head.scratch.refinenet1.resConfUnit2.conv1.weight": torch.zeros(1),
                                 "depth_head.scratch.layer1_rn.weight": torch.zeros(1)}, Path("x"), with_head=True)
    assert set(m) == {"neck.fusion_stage.layers.0.projection.bias",
                      "neck.fusion_stage.layers.3.residual_layer2.convolution1.weight", "neck.convs.0.weight"}


def _as_legacy_module(vit):
    """A Dinov2Model re-registered under transformers 4.x attention names (state-dict names only; the stand-in for
    loading into a 4.x model, whose names we must read from the model itself)."""
    from torch import nn

    for layer in vit.encoder.layer:
        a = layer.attention
        inner, output = nn.Module(), nn.Module()
        inner.query, inner.key, inner.value = a.q_proj, a.k_proj, a.v_proj
        output.dense = a.o_proj
        for n in ("q_proj", "k_proj", "v_proj", "o_proj"):
            delattr(a, n)
        a.attention, a.output = inner, output
    return vit


def test_strict_load_into_a_model_with_the_legacy_names(tmp_path):
    from test_models_weights import TINY_VIT, _to_original_depth_anything

    torch.manual_seed(4)
    src = build_dinov2(TINY_VIT)
    f = tmp_path / "depth_anything_v2_vits.pth"
    torch.save(_to_original_depth_anything(src), f)
    dst = _as_legacy_module(build_dinov2(TINY_VIT))
    assert uses_legacy_attention_names(dst.state_dict())
    load_depth_weights(dst, f)
    assert torch.equal(dst.encoder.layer[1].attention.attention.key.weight, src.encoder.layer[1].attention.k_proj.weight)
    # and a transformers 4.x folder (legacy names on disk) loads into the installed 5.x model
    from safetensors.torch import save_file

    (tmp_path / "hf4").mkdir()
    save_file({k: v.contiguous() for k, v in dst.state_dict().items()}, str(tmp_path / "hf4" / "model.safetensors"))
    fresh = build_dinov2(TINY_VIT)
    load_depth_weights(fresh, tmp_path / "hf4")
    for k, v in src.state_dict().items():
        assert torch.equal(v, fresh.state_dict()[k])


def test_depth_model_takes_the_original_metric_checkpoint(tmp_path):
    state = _manifest_state(VITS, device="cpu", seed=1)  # a ViT-S metric file has the relative one's keys
    f = tmp_path / "depth_anything_v2_metric_hypersim_vits.pth"
    torch.save(state, f)
    dm = DepthModel(f, input_size=28)
    assert dm.max_depth == 20.0 and len(dm.sha256) == 64
    shapes = []
    dm.net.register_forward_pre_hook(lambda mod, args, kw: shapes.append(tuple(kw["pixel_values"].shape)),
                                     with_kwargs=True)
    d = dm.predict(np.full((12, 16, 3), 90, np.uint8))
    assert shapes == [(1, 3, 28, 42)]  # aspect kept: 12x16 -> 28 x 37.3 -> 42 (multiple of 14)
    assert d.shape == (12, 16) and (d >= 0).all() and (d <= 20.0).all()
    with torch.no_grad():  # the head really is Sigmoid x 20
        assert torch.equal(dm.net.backbone.embeddings.position_embeddings, state["pretrained.pos_embed"])
    missing = dict(state)
    del missing["depth_head.scratch.output_conv2.2.bias"]
    with pytest.raises(WeightsError, match=r"cut.pth.*1 missing keys \[head.conv3.bias\]"):
        build_from_original(missing, tmp_path / "cut.pth")
    extra = dict(state, **{"depth_head.scratch.something.weight": torch.zeros(1)})
    with pytest.raises(WeightsError, match="depth_head.scratch.something"):
        build_from_original(extra, tmp_path / "extra.pth")


def test_a_relative_relu_head_is_refused_even_with_a_metric_config(tmp_path, monkeypatch):
    """transformers 4.40-4.44 build ReLU (and no max_depth) for a metric config; the config check alone passes."""
    from test_eval_metricnav import _tiny_depth_anything
    from transformers.models.depth_anything import modeling_depth_anything as mda

    folder = _tiny_depth_anything(tmp_path / "da")
    check_metric_head(DepthModel(folder, input_size=28).net, folder)  # the installed transformers: fine
    init = mda.DepthAnythingDepthEstimationHead.__init__

    def old_init(self, config):
        init(self, config)
        self.activation2 = torch.nn.ReLU()
        del self.max_depth

    monkeypatch.setattr(mda.DepthAnythingDepthEstimationHead, "__init__", old_init)
    with pytest.raises(WeightsError, match=r"ReLU output.*transformers>=4.45"):
        DepthModel(folder)


def test_input_size_follows_the_original_resize():
    assert input_size_for(480, 640) == (518, 686)  # transformers' conversion check of the COCO image: 518 x 686
    assert input_size_for(224, 224) == (518, 518)
    assert input_size_for(96, 128) == (518, 686)
    assert input_size_for(640, 480) == (686, 518)
    assert input_size_for(518, 539) == (518, 532)  # 38.5 multiples rounds half to even, as numpy does
    x = preprocess(np.zeros((96, 128, 3), np.uint8))
    assert x.shape == (1, 3, 518, 686) and x.dtype == torch.float32
    assert np.allclose(x[0, :, 0, 0].numpy(), -np.array([0.485, 0.456, 0.406]) / np.array([0.229, 0.224, 0.225]),
                       atol=1e-6)


def test_position_embeddings_are_resized_as_depth_anything_does():
    dim = 2
    grid = torch.arange(37, dtype=torch.float32)[:, None].expand(37, 37)  # value = row index, linear in rows
    pos = torch.zeros(1, 1 + 37 * 37, dim)
    pos[0, 1:, 0] = grid.reshape(-1)
    pos[0, 1:, 1] = grid.t().reshape(-1)
    out = dav2_position_embeddings(pos, 224, 448, (14, 14))  # a 16 x 32 patch grid
    assert out.shape == (1, 1 + 16 * 32, dim)
    rows = out[0, 1:, 0].reshape(16, 32)
    cols = out[0, 1:, 1].reshape(16, 32)
    # a ramp sampled at src = (i + 0.5) * 37 / (n + 0.1) - 0.5 (PyTorch bicubic, a = -0.75); transformers' own
    # size=(16, 32) samples at (i + 0.5) * 37 / n - 0.5 and gives 19.2016 and 18.5591 here
    assert rows[8, 5].item() == pytest.approx(19.04954, abs=1e-4)
    assert cols[3, 16].item() == pytest.approx(18.51402, abs=1e-4)
    assert dav2_position_embeddings(pos, 518, 518, (14, 14)) is pos  # the stored grid is used as is
    vit = build_dinov2(DepthEncoderConfig(hidden_size=dim * 4, num_hidden_layers=1, num_attention_heads=2,
                                          patch_size=14, pretrain_image_size=518, mlp_ratio=2))
    e = vit.embeddings
    x = torch.zeros(1, 1 + 16 * 32, dim * 4)
    assert torch.equal(e.interpolate_pos_encoding(x, 224, 448),
                       dav2_position_embeddings(e.position_embeddings, 224, 448, (14, 14)))
