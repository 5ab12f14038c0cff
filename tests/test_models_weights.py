"""Strict loading of EfficientNet and Depth-Anything-V2 / DINOv2 weight files."""

import pickle

import pytest
import torch

from metricnet_data.models.encoders.backbones import DepthEncoderConfig, EfficientNetConfig, build_dinov2, build_efficientnet
from metricnet_data.models.io.weights import (
    WeightsError,
    load_depth_weights,
    load_effnet_weights,
    map_depth_anything_keys,
    sha256_of,
)

TINY_EFF = EfficientNetConfig(width_coefficient=0.25, depth_coefficient=0.25)
TINY_VIT = DepthEncoderConfig(hidden_size=16, num_hidden_layers=2, num_attention_heads=2, patch_size=8,
                              pretrain_image_size=32, mlp_ratio=2)


def test_effnet_round_trip_and_sha(tmp_path):
    torch.manual_seed(1)
    src = build_efficientnet(TINY_EFF, 32)
    f = tmp_path / "effnet.pth"
    torch.save(src.state_dict(), f)
    dst = build_efficientnet(TINY_EFF, 32)
    digest = load_effnet_weights(dst, f)
    assert digest == sha256_of(f) and len(digest) == 64
    for k, v in src.state_dict().items():
        assert torch.equal(v, dst.state_dict()[k])


def test_wrong_effnet_file_is_refused_with_names(tmp_path):
    f = tmp_path / "not-b0.pth"
    torch.save(build_efficientnet(TINY_EFF, 32).state_dict(), f)  # a shrunken net is not B0
    with pytest.raises(WeightsError) as e:
        load_effnet_weights(build_efficientnet(EfficientNetConfig(), 224), f)
    msg = str(e.value)
    assert str(f) in msg and "shape mismatches" in msg and "vs model" in msg and "missing keys" in msg
    g = tmp_path / "other.pth"
    torch.save({"encoder.weight": torch.zeros(3)}, g)
    with pytest.raises(WeightsError, match="unexpected keys.*encoder.weight"):
        load_effnet_weights(build_efficientnet(TINY_EFF, 32), g)


def test_pickled_objects_are_refused(tmp_path):
    f = tmp_path / "evil.pth"
    with open(f, "wb") as fh:
        pickle.dump({"x": object()}, fh)
    with pytest.raises(WeightsError, match="weights_only=True"):
        load_effnet_weights(build_efficientnet(TINY_EFF, 32), f)


def _to_original_depth_anything(vit) -> dict:
    """Write a transformers Dinov2Model's weights under Depth-Anything-V2's original key names (test fixture)."""
    sd = vit.state_dict()
    out = {
        "pretrained.cls_token": sd["embeddings.cls_token"],
        "pretrained.mask_token": sd["embeddings.mask_token"],
        "pretrained.pos_embed": sd["embeddings.position_embeddings"],
        "pretrained.patch_embed.proj.weight": sd["embeddings.patch_embeddings.projection.weight"],
        "pretrained.patch_embed.proj.bias": sd["embeddings.patch_embeddings.projection.bias"],
        "pretrained.norm.weight": sd["layernorm.weight"],
        "pretrained.norm.bias": sd["layernorm.bias"],
        "depth_head.scratch.output_conv.weight": torch.zeros(4, 4),
    }
    for i in range(vit.config.num_hidden_layers):
        a, b = f"encoder.layer.{i}.", f"pretrained.blocks.{i}."
        for kind in ("weight", "bias"):
            out[b + f"attn.qkv.{kind}"] = torch.cat([sd[a + f"attention.{p}_proj.{kind}"] for p in "qkv"], dim=0)
            out[b + f"attn.proj.{kind}"] = sd[a + f"attention.o_proj.{kind}"]
            for n in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
                out[b + f"{n}.{kind}"] = sd[a + f"{n}.{kind}"]
        out[b + "ls1.gamma"] = sd[a + "layer_scale1.lambda1"]
        out[b + "ls2.gamma"] = sd[a + "layer_scale2.lambda1"]
    return out


def test_depth_anything_original_keys_load_exactly(tmp_path):
    torch.manual_seed(2)
    src = build_dinov2(TINY_VIT).eval()
    f = tmp_path / "depth_anything_v2_vits.pth"
    torch.save(_to_original_depth_anything(src), f)
    dst = build_dinov2(TINY_VIT).eval()
    assert load_depth_weights(dst, f) == sha256_of(f)
    x = torch.randn(2, 3, 32, 32)
    with torch.no_grad():
        assert torch.allclose(src(pixel_values=x).last_hidden_state, dst(pixel_values=x).last_hidden_state, atol=1e-6)


def test_depth_anything_unknown_and_mismatched_keys(tmp_path):
    src = build_dinov2(TINY_VIT)
    bad = _to_original_depth_anything(src)
    bad["pretrained.something_else"] = torch.zeros(1)
    with pytest.raises(WeightsError, match="something_else"):
        map_depth_anything_keys(bad, tmp_path / "x.pth")
    f = tmp_path / "vitb.pth"
    wider = build_dinov2(DepthEncoderConfig(hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                                            patch_size=8, pretrain_image_size=32, mlp_ratio=2))
    torch.save(_to_original_depth_anything(wider), f)
    with pytest.raises(WeightsError) as e:
        load_depth_weights(build_dinov2(TINY_VIT), f)
    assert str(f) in str(e.value) and "shape mismatches" in str(e.value)


def test_transformers_folder_loads(tmp_path):
    torch.manual_seed(3)
    src = build_dinov2(TINY_VIT)
    src.save_pretrained(tmp_path / "dinov2")
    dst = build_dinov2(TINY_VIT)
    load_depth_weights(dst, tmp_path / "dinov2")
    for k, v in src.state_dict().items():
        assert torch.equal(v, dst.state_dict()[k])
    with pytest.raises(WeightsError, match="without"):
        (tmp_path / "empty").mkdir()
        load_depth_weights(dst, tmp_path / "empty")
