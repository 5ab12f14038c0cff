"""`metricnet-data import`: checkpoints shaped exactly like the authors' released files (tests/data/release_*.json).

The real files cannot be downloaded here; their layout (names, shapes, dtypes) is recorded from the original code
(tests/data/record_layouts.py says from which commits). Each test writes a checkpoint with that layout and seeded
values, in the container the original saves (a plain state dict in a .pth; ``_orig_mod.`` keys for MetricNet).
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from metricnet_data.cli.main import app
from release_fixtures import manifest, seeded_state, write_released


def _import(kind, file, out):
    return CliRunner().invoke(app, ["import", kind, str(file), "--out", str(out)])


@pytest.fixture(scope="module")
def nomad_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("nomad")
    f = write_released("nomad", d / "nomad.pth", seed=1)
    r = _import("nomad", f, d / "run")
    assert r.exit_code == 0, r.output
    return f, d / "run", r.output


@pytest.fixture(scope="module")
def metricnet_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("metricnet")
    f = write_released("metricnet", d / "latest.pth", seed=2)
    r = _import("scalenet", f, d / "run")
    assert r.exit_code == 0, r.output
    return f, d / "run"


def test_manifests_name_their_source():
    for name in ("nomad", "metricnet", "flownav"):
        m = manifest(name)
        assert m["source"]["repository"] and len(m["source"]["commit"]) == 40
        assert all(isinstance(s, list) and d in ("float32", "int64") for s, d in m["tensors"].values())
    assert all(k.startswith("_orig_mod.") for k in manifest("metricnet")["tensors"])
    n = manifest("nomad")["tensors"]
    assert n["vision_encoder.positional_encoding.pos_enc"][0] == [1, 5, 256]  # context_size 3 + current + goal
    assert n["noise_pred_net.down_modules.0.0.cond_encoder.1.weight"][0] == [64, 512]  # FiLM without scale


def test_paper_nomad_recipe_is_the_official_one():
    """Issue 11 item 9: train/nomad.yaml builds the official architecture and trains 100 epochs."""
    from metricnet_data.models.nomad.model import NoMaD
    from metricnet_data.training.recipe import resolve_config

    cfg = resolve_config("nomad")
    assert cfg["train"]["epochs"] == 100
    m = cfg["model"]
    assert m["dropout"] == 0.1 and m["cond_predict_scale"] is False and m["unet_kernel"] == 3
    model = NoMaD(m)
    assert model.encoder.transformer.layers[0].dropout.p == 0.1
    assert model.noise_net.down[0][0].film[1].out_features == 64  # shift only, no scale
    assert model.noise_net.down[0][0].block1.conv.kernel_size == (3,)
    # same parameter count as the released file, less the template layer it never calls and the position table
    rel = manifest("nomad")["tensors"]
    n_rel = sum(int(np.prod(s)) for k, (s, _) in rel.items()
                if not k.startswith("vision_encoder.sa_layer.") and not k.endswith("pos_enc"))
    n_ours = sum(p.numel() for p in model.parameters())
    assert n_ours == n_rel


def test_film_without_scale_is_a_shift():
    from metricnet_data.models.nomad.unet1d import FiLMResBlock

    torch.manual_seed(0)
    b = FiLMResBlock(4, 8, 6, 3, 2, predict_scale=False)
    x, c = torch.randn(2, 4, 8), torch.randn(2, 6)
    h = b.block1(x) + b.film(c)[:, :, None]
    assert torch.allclose(b(x, c), b.block2(h) + b.skip(x))


def test_import_nomad_tensors_land_where_they_should(nomad_files):
    from metricnet_data.models import load_policy

    f, run, output = nomad_files
    src = torch.load(str(f), weights_only=True)
    pol = load_policy(run)
    ours = pol.model.state_dict()
    pairs = {
        "vision_encoder.obs_encoder._conv_stem.weight": "encoder.obs_encoder._conv_stem.weight",
        "vision_encoder.goal_encoder._blocks.15._bn2.bias": "encoder.goal_encoder._blocks.15._bn2.bias",
        "vision_encoder.compress_goal_enc.weight": "encoder.goal_proj.weight",
        "vision_encoder.sa_encoder.layers.3.self_attn.in_proj_weight": "encoder.transformer.layers.3.self_attn.in_proj_weight",
        "noise_pred_net.diffusion_step_encoder.3.bias": "noise_net.time_mlp.2.bias",
        "noise_pred_net.down_modules.1.0.cond_encoder.1.weight": "noise_net.down.1.0.film.1.weight",
        "noise_pred_net.down_modules.0.0.residual_conv.weight": "noise_net.down.0.0.skip.weight",
        "noise_pred_net.down_modules.1.2.conv.weight": "noise_net.down.1.2.weight",
        "noise_pred_net.mid_modules.1.blocks.1.block.1.weight": "noise_net.mid.1.block2.norm.weight",
        "noise_pred_net.up_modules.0.0.blocks.0.block.0.weight": "noise_net.up.0.0.block1.conv.weight",
        "noise_pred_net.up_modules.1.2.conv.bias": "noise_net.up.1.2.bias",
        "noise_pred_net.final_conv.1.weight": "noise_net.final.1.weight",
        "dist_pred_net.network.4.bias": "dist_head.4.bias",
    }
    for theirs, mine in pairs.items():
        assert torch.equal(src[theirs], ours[mine]), (theirs, mine)
    assert pol.model.normaliser.dmin.tolist() == [-2.5, -4.0] and pol.model.normaliser.dmax.tolist() == [5.0, 4.0]
    assert pol.context_size == 4 and pol.model.cfg.image_size == 96 and pol.model.cfg.cond_predict_scale is False
    meta = json.loads((pol.checkpoint / "meta.json").read_text())
    imp = meta["weights"]["import"]
    assert imp["sha256"] == hashlib.sha256(f.read_bytes()).hexdigest()
    assert imp["source"]["commit"] == manifest("nomad")["source"]["commit"]
    assert "vision_encoder.sa_layer.*" in imp["dropped"] and "dropped vision_encoder.sa_layer" in output
    assert imp["mapped"] + 1 + 12 == len(src)  # + pos_enc (checked) + the 12 template-layer tensors
    assert meta["action_normalisation"]["delta_min"] == [-2.5, -4.0]
    assert meta["preprocessing"]["image_size"] == 96 and "distance" in meta["labels"]
    # EMA and model weights are the imported ones
    assert (pol.checkpoint / "ema.safetensors").is_file()


def test_import_metricnet_tensors_land_where_they_should(metricnet_files):
    from metricnet_data.models import load_metricnet
    from metricnet_data.models.metricnet.released_arch import ReleasedMetricNet

    f, run = metricnet_files
    src = torch.load(str(f), weights_only=True)
    h = load_metricnet(run)
    assert isinstance(h.model, ReleasedMetricNet)
    ours = h.model.state_dict()
    for k in ("img_proj.0.dw.weight", "depth_project.2.in2.1.bn.running_var", "waypoint_encoder.7.weight",
              "image_encoder._fc.weight", "scale_pred_net.5.bias", "transformer_encoder.layers.2.linear1.weight",
              "cls_token", "depth_encoder.layernorm.weight"):
        theirs = "_orig_mod." + k.replace("depth_encoder.layernorm.", "depth_encoder.norm.")
        assert torch.equal(src[theirs], ours[k]), k
    qkv = src["_orig_mod.depth_encoder.blocks.7.attn.qkv.weight"]
    att = "depth_encoder.encoder.layer.7.attention."
    got = torch.cat([ours[att + n] for n in ("q_proj.weight", "k_proj.weight", "v_proj.weight")]) if (
        att + "q_proj.weight") in ours else None
    if got is None:  # older transformers names
        att += "attention."
        got = torch.cat([ours[att + n] for n in ("query.weight", "key.weight", "value.weight")])
    assert torch.equal(got, qkv)
    phi = h.predict(np.full((120, 160, 3), 100, np.uint8), np.cumsum(np.ones((3, 8, 2), np.float32), axis=1))
    assert phi.shape == (3,) and np.isfinite(phi).all()
    assert json.loads((h.checkpoint / "meta.json").read_text())["weights"]["import"]["prefix"] == "_orig_mod."


def test_imported_checkpoints_in_one_closed_loop_episode(nomad_files, metricnet_files, tmp_path):
    import pandas as pd

    from test_eval_closed_loop import make_benchmark

    bench = make_benchmark(tmp_path / "bench", episodes=1)
    out = tmp_path / "rep"
    r = CliRunner().invoke(app, [
        "eval", "sim", "--episodes", str(bench), "--policy", str(nomad_files[1]),
        "--scale", f"scalenet:{metricnet_files[1]}", "--control", "position", "--guidance", "none",
        "--samples", "2", "--seeds", "1", "--max-steps", "2", "--limit", "1", "--render-size", "48",
        "--trajectory-plots", "0", "--out", str(out)])
    assert r.exit_code == 0, r.output
    df = pd.read_csv(out / "results.csv")
    assert len(df) == 1 and df["steps"].iloc[0] >= 1


def _expect_refused(kind, tmp_path, edit, *names):
    name = {"scalenet": "metricnet"}.get(kind, kind)
    tmp_path.mkdir(parents=True, exist_ok=True)
    f = write_released(name, tmp_path / "x.pth", edit=edit)
    r = _import(kind, f, tmp_path / "run")
    assert r.exit_code == 2, r.output
    text = " ".join(r.output.split())
    for n in names:
        assert n in text, (n, r.output)
    assert not (tmp_path / "run" / "last").exists()
    return text


def test_renamed_or_reshaped_nomad_tensor_is_refused_naming_it(tmp_path):
    def rename(s):
        s["noise_pred_net.mid_modules.0.cond_encoder.2.weight"] = s.pop("noise_pred_net.mid_modules.0.cond_encoder.1.weight")

    _expect_refused("nomad", tmp_path / "a", rename, "noise_pred_net.mid_modules.0.cond_encoder.2.weight")

    def reshape(s):
        s["vision_encoder.compress_obs_enc.weight"] = torch.zeros(128, 1280)

    _expect_refused("nomad", tmp_path / "b", reshape, "vision_encoder.compress_obs_enc.weight", "(128, 1280)")

    def drop(s):
        del s["dist_pred_net.network.2.bias"]

    _expect_refused("nomad", tmp_path / "c", drop, "dist_pred_net.network.2.bias")

    def with_scale(s):  # a FiLM-with-scale U-Net under the released names
        s["noise_pred_net.up_modules.1.1.cond_encoder.1.weight"] = torch.zeros(128, 512)

    _expect_refused("nomad", tmp_path / "d", with_scale, "noise_pred_net.up_modules.1.1.cond_encoder.1.weight")


def test_renamed_or_reshaped_metricnet_tensor_is_refused_naming_it(tmp_path):
    def rename(s):
        s["_orig_mod.img_proj.0.se.2.weight"] = s.pop("_orig_mod.img_proj.0.se.1.weight")

    _expect_refused("scalenet", tmp_path / "a", rename, "_orig_mod.img_proj.0.se.2.weight")

    def reshape(s):
        s["_orig_mod.scale_pred_net.1.weight"] = torch.zeros(64, 384)

    _expect_refused("scalenet", tmp_path / "b", reshape, "_orig_mod.scale_pred_net.1.weight", "(64, 384)")

    def unprefixed(s):
        s["cls_token"] = s.pop("_orig_mod.cls_token")

    _expect_refused("scalenet", tmp_path / "c", unprefixed, "cls_token")


def test_a_file_that_needs_more_than_tensors_is_refused(tmp_path):
    f = tmp_path / "pickled.pth"
    torch.save({"model": torch.nn.Linear(2, 2), "epoch": 3}, str(f))
    r = _import("nomad", f, tmp_path / "run")
    assert r.exit_code == 2 and "weights_only=True" in " ".join(r.output.split())
    f2 = tmp_path / "ckpt.pth"
    torch.save({"epoch": 3, "w": torch.zeros(2)}, str(f2))
    r = _import("nomad", f2, tmp_path / "run2")
    assert r.exit_code == 2 and "not a plain state dict" in " ".join(r.output.split())


def test_a_nomad_file_is_not_a_flownav_and_back(tmp_path):
    keep = ("vision_encoder.compress_depth_enc.", "vision_encoder.depth_encoder.cls_token", "dist_pred_net.")
    state = {k: v for k, v in seeded_state("flownav").items() if k.startswith(keep)}
    f = tmp_path / "flownav.pth"
    torch.save(state, str(f))
    r = _import("nomad", f, tmp_path / "run")
    assert r.exit_code == 2 and "import flownav" in " ".join(r.output.split())
    f2 = write_released("nomad", tmp_path / "nomad.pth")
    r = _import("flownav", f2, tmp_path / "run2")
    assert r.exit_code == 2 and "import nomad" in " ".join(r.output.split()) and str(f2) in r.output.replace("\n", "")


def test_fine_tune_an_imported_nomad_on_our_data(nomad_files, tmp_path):
    from dataset_factory import make_dataset
    from metricnet_data.models import load_policy

    data = make_dataset(tmp_path / "ds", n_traj=2, frames=24, test_fraction=0.0, splits=["train", "test"])
    run = tmp_path / "ft"
    r = CliRunner().invoke(app, ["train", "nomad", "--config", "nomad-finetune", "--data", str(data), "--out",
                                 str(run), "--set", f"train.init_from={nomad_files[1]}", "--set", "train.epochs=1",
                                 "--set", "train.batch_size=64", "--set", "train.warmup_epochs=0",
                                 "--set", "model.image_size=32", "--workers", "0"])  # the weights do not depend on the frame size
    assert r.exit_code == 0, r.output
    meta = json.loads((load_policy(run).checkpoint / "meta.json").read_text())
    assert meta["model"]["cond_predict_scale"] is False and meta["model"]["unet_kernel"] == 3
    assert meta["action_normalisation"]["delta_min"] == [-2.5, -4.0]  # the imported space, not the dataset's
    assert meta["weights"]["init_from"]["weights"]["import"]["sha256"]
    # the imported run itself cannot be resumed (no training state): the message says how to fine-tune
    r = CliRunner().invoke(app, ["train", "nomad", "--data", str(data), "--out", str(nomad_files[1]), "--resume"])
    assert r.exit_code == 2 and "nomad-finetune" in " ".join(r.output.split())
    r = CliRunner().invoke(app, ["train", "nomad", "--config", "nomad-finetune", "--data", str(data), "--out",
                                 str(tmp_path / "x")])
    assert r.exit_code == 2 and "train.init_from" in r.output


def test_original_config_that_disagrees_with_the_file_is_refused(tmp_path):
    cfg = tmp_path / "nomad.yaml"
    cfg.write_text("model_type: nomad\ncontext_size: 5\n")
    f = write_released("nomad", tmp_path / "nomad.pth")
    r = CliRunner().invoke(app, ["import", "nomad", str(f), "--out", str(tmp_path / "run"), "--original-config",
                                 str(cfg)])
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and "vision_encoder.positional_encoding.pos_enc" in text and "context_size" in text
