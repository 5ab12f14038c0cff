"""`metricnet-data import flownav`: a checkpoint shaped exactly like the benchmark's FlowNav (tests/data/
release_flownav.json, utn-air/metricnet NoMaD_ViNT with a DINOv2 depth encoder), with seeded values.

The numerical check re-computes the original's vision encoder from the file's own tensors, independently of our
modules: DINOv2 written out with torch functions (Depth-Anything-V2's layout: qkv, layer scale, position grid
resized with the 0.1 offset), EfficientNet-B0 from efficientnet-pytorch with BatchNorm -> GroupNorm(C/16), the
depth token, the token order [obs, depth, goal] and NoMaD_ViNT's goal-masked average.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import zipfile

import pytest
import torch
import torch.nn.functional as F
from torch import nn
from typer.testing import CliRunner

from metricnet_data.cli.main import app
from release_fixtures import manifest, seeded_state, write_released

DEPTH = "vision_encoder.depth_encoder."


def _import(file, out):
    return CliRunner().invoke(app, ["import", "flownav", str(file), "--out", str(out)])


@pytest.fixture(scope="module")
def flownav_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("flownav")
    f = write_released("flownav", d / "flownav.pth", seed=4)
    r = _import(f, d / "run")
    assert r.exit_code == 0, r.output
    return f, d / "run", r.output


@pytest.fixture(scope="module")
def flownav_src(flownav_files):
    return torch.load(str(flownav_files[0]), weights_only=True)


@pytest.fixture(scope="module")
def flownav_policy(flownav_files):
    from metricnet_data.models import load_policy

    return load_policy(flownav_files[1], fast=False)


# ------------------------------------------------------------------------------------ the original, by hand
def _dav2_patch_tokens(sd: dict, x: torch.Tensor, last_block: int, heads: int = 6) -> torch.Tensor:
    """DINOv2 (Depth-Anything-V2 names, prefix stripped) up to ``last_block``, final LayerNorm, patch tokens."""
    B = x.shape[0]
    t = F.conv2d(x, sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=14).flatten(2).transpose(1, 2)
    C = t.shape[-1]
    t = torch.cat([sd["cls_token"].expand(B, -1, -1), t], dim=1)
    pos = sd["pos_embed"]
    M = int(math.sqrt(pos.shape[1] - 1))
    w0 = x.shape[-1] // 14
    grid = pos[:, 1:].reshape(1, M, M, C).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, scale_factor=((w0 + 0.1) / M, (w0 + 0.1) / M), mode="bicubic", antialias=False)
    t = t + torch.cat([pos[:, :1], grid.permute(0, 2, 3, 1).reshape(1, -1, C)], dim=1)
    T = t.shape[1]
    for i in range(last_block + 1):
        b = f"blocks.{i}."
        h = F.layer_norm(t, (C,), sd[b + "norm1.weight"], sd[b + "norm1.bias"], eps=1e-6)
        q, k, v = F.linear(h, sd[b + "attn.qkv.weight"], sd[b + "attn.qkv.bias"]).reshape(
            B, T, 3, heads, C // heads).permute(2, 0, 3, 1, 4)
        a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(C // heads), dim=-1) @ v
        a = F.linear(a.transpose(1, 2).reshape(B, T, C), sd[b + "attn.proj.weight"], sd[b + "attn.proj.bias"])
        t = t + sd[b + "ls1.gamma"] * a
        h = F.layer_norm(t, (C,), sd[b + "norm2.weight"], sd[b + "norm2.bias"], eps=1e-6)
        m = F.linear(F.gelu(F.linear(h, sd[b + "mlp.fc1.weight"], sd[b + "mlp.fc1.bias"])),
                     sd[b + "mlp.fc2.weight"], sd[b + "mlp.fc2.bias"])
        t = t + sd[b + "ls2.gamma"] * m
    t = F.layer_norm(t, (C,), sd["norm.weight"], sd["norm.bias"], eps=1e-6)
    return t[:, 1:]


def _their_effnet(src: dict, prefix: str, in_channels: int) -> nn.Module:
    from efficientnet_pytorch import EfficientNet

    net = EfficientNet.from_name("efficientnet-b0", in_channels=in_channels)

    def swap(m):
        for name, child in m.named_children():
            if isinstance(child, nn.BatchNorm2d):
                setattr(m, name, nn.GroupNorm(child.num_features // 16, child.num_features))
            else:
                swap(child)

    swap(net)
    net.load_state_dict({k[len(prefix):]: v for k, v in src.items() if k.startswith(prefix)}, strict=True)
    return net.eval()


def _their_context(src: dict, obs: torch.Tensor, goal: torch.Tensor, goal_mask: torch.Tensor) -> torch.Tensor:
    """NoMaD_ViNT.forward with the depth encoder, from the file's tensors (context_size 3, encoding 256)."""
    cs, E = 3, 256
    lin = lambda x, n: F.linear(x, src[f"vision_encoder.{n}.weight"], src[f"vision_encoder.{n}.bias"])  # noqa: E731
    obs_net = _their_effnet(src, "vision_encoder.obs_encoder.", 3)
    goal_net = _their_effnet(src, "vision_encoder.goal_encoder.", 6)
    pooled = lambda net, x: net._avg_pooling(net.extract_features(x)).flatten(1)  # noqa: E731
    goal_tok = lin(pooled(goal_net, torch.cat([obs[:, 3 * cs:], goal], dim=1)), "compress_goal_enc")[:, None]
    depth_in = F.pad(obs[:, 3 * cs:], (1, 1, 1, 1), value=0.0)
    dsd = {k[len(DEPTH):]: v for k, v in src.items() if k.startswith(DEPTH)}
    tokens = _dav2_patch_tokens(dsd, depth_in, last_block=11).permute(0, 2, 1)  # (B, 384, 49)
    depth_tok = lin(F.adaptive_avg_pool1d(tokens, 64).flatten(1), "compress_depth_enc.2")[:, None]
    frames = torch.cat(torch.split(obs, 3, dim=1), dim=0)
    obs_tok = lin(pooled(obs_net, frames), "compress_obs_enc").reshape(cs + 1, -1, E).transpose(0, 1)
    seq = torch.cat([obs_tok, depth_tok, goal_tok], dim=1) + src["vision_encoder.positional_encoding.pos_enc"]
    layer = nn.TransformerEncoderLayer(E, 4, 4 * E, activation="gelu", batch_first=True, norm_first=True)
    enc = nn.TransformerEncoder(layer, 4, enable_nested_tensor=False)  # norm_first: torch turns it off anyway
    enc.load_state_dict({k[len("vision_encoder.sa_encoder."):]: v for k, v in src.items()
                         if k.startswith("vision_encoder.sa_encoder.")}, strict=True)
    enc.eval()
    masks = torch.zeros(2, cs + 3, dtype=torch.bool)
    masks[1, -1] = True
    avg = torch.stack([torch.ones(cs + 3), (1 - masks[1].float()) * ((cs + 2) / (cs + 1))])
    pad = masks[goal_mask.long()]
    out = enc(seq, src_key_padding_mask=pad) * avg[goal_mask.long()][..., None]
    return out.mean(dim=1)


# ------------------------------------------------------------------------------------ tests
def test_import_flownav_tensors_land_where_they_should(flownav_files, flownav_src, flownav_policy):
    f, run, output = flownav_files
    src, pol = flownav_src, flownav_policy
    assert pol.kind == "flownav" and pol.model.cfg.depth_branch == "nomad_vint"
    ours = pol.model.state_dict()
    pairs = {
        "vision_encoder.compress_depth_enc.2.weight": "depth_proj.2.weight",
        "vision_encoder.compress_depth_enc.2.bias": "depth_proj.2.bias",
        DEPTH + "pos_embed": "depth_encoder.embeddings.position_embeddings",
        DEPTH + "blocks.11.ls2.gamma": "depth_encoder.encoder.layer.11.layer_scale2.lambda1",
        DEPTH + "norm.bias": "depth_encoder.layernorm.bias",
        "vision_encoder.sa_encoder.layers.2.linear1.weight": "encoder.transformer.layers.2.linear1.weight",
        "vision_encoder.goal_encoder._conv_stem.weight": "encoder.goal_encoder._conv_stem.weight",
        "noise_pred_net.mid_modules.0.cond_encoder.1.weight": "noise_net.mid.0.film.1.weight",
        "dist_pred_net.network.0.weight": "dist_head.0.weight",
    }
    for theirs, mine in pairs.items():
        assert torch.equal(src[theirs], ours[mine]), (theirs, mine)
    att = "depth_encoder.encoder.layer.4.attention."
    names = ("q_proj", "k_proj", "v_proj") if att + "q_proj.weight" in ours else ("attention.query", "attention.key",
                                                                                  "attention.value")
    assert torch.equal(torch.cat([ours[f"{att}{n}.weight"] for n in names]), src[DEPTH + "blocks.4.attn.qkv.weight"])
    meta = json.loads((pol.checkpoint / "meta.json").read_text())
    imp = meta["weights"]["import"]
    assert imp["sha256"] == hashlib.sha256(f.read_bytes()).hexdigest()
    assert imp["source"]["commit"] == manifest("flownav")["source"]["commit"]
    assert imp["mapped"] + 1 + 12 == len(src)  # + pos_enc (checked) + the 12 template-layer tensors
    assert "dropped vision_encoder.sa_layer" in output and "imported flownav" in output
    assert meta["model"]["num_steps"] == 9 and meta["model"]["flow_time_scale"] == 1.0
    assert meta["preprocessing"]["depth_image_size"] == 98


def test_imported_flownav_context_equals_the_original_computation(flownav_src, flownav_policy):
    src, pol = flownav_src, flownav_policy
    g = torch.Generator().manual_seed(0)
    obs, goal = torch.randn(2, 12, 96, 96, generator=g), torch.randn(2, 3, 96, 96, generator=g)
    mask = torch.tensor([0.0, 1.0])  # one goal-conditioned row, one goal-masked row
    with torch.no_grad():
        ours = pol.model.context(obs, goal, mask)
        theirs = _their_context(src, obs, goal, mask)
    assert ours.shape == theirs.shape == (2, 256)
    assert torch.allclose(ours, theirs, atol=1e-5, rtol=1e-4), (ours - theirs).abs().max()
    # the masked average is NoMaD_ViNT's, not the exact mean of the 5 attended tokens
    assert not torch.allclose(ours[1], theirs[1] * 24 / 25, atol=1e-4)


def test_imported_flownav_samples_like_the_benchmark(flownav_src, flownav_policy):
    """diffusion_policy's time embedding of t itself, and Euler over torch.linspace(0, 1, 10)."""
    src, pol = flownav_src, flownav_policy
    net = pol.model.noise_net
    t = torch.tensor([0.0, 0.3, 8 / 9])
    half = 128
    freq = torch.exp(torch.arange(half) * -(math.log(10000) / (half - 1)))
    emb = torch.cat([(t[:, None] * freq).sin(), (t[:, None] * freq).cos()], dim=-1)  # SinusoidalPosEmb(256)
    p = "noise_pred_net.diffusion_step_encoder."
    want = F.linear(F.mish(F.linear(emb, src[p + "1.weight"], src[p + "1.bias"])), src[p + "3.weight"], src[p + "3.bias"])
    from metricnet_data.models.nomad.unet1d import timestep_embedding

    with torch.no_grad():
        got = net.time_mlp(timestep_embedding(t * net.time_scale, net.time_embed_dim))
    assert torch.allclose(got, want, atol=1e-5)
    ctx = torch.randn(1, 256, generator=torch.Generator().manual_seed(1))
    times = []
    hook = net.register_forward_pre_hook(lambda m, args: times.append(float(torch.as_tensor(args[1]).reshape(-1)[0])))
    try:
        out = pol.model.sample_actions(ctx, 3, generator=torch.Generator().manual_seed(2))
    finally:
        hook.remove()
    assert times == pytest.approx(torch.linspace(0, 1, 10)[:-1].tolist(), abs=1e-6)  # the U-Net sees t itself
    x = torch.randn((3, 8, 2), generator=torch.Generator().manual_seed(2))
    grid = torch.linspace(0, 1, 10)
    with torch.no_grad():
        for t0, t1 in zip(grid[:-1], grid[1:]):  # torchdiffeq's fixed-grid Euler
            x = x + (t1 - t0) * net(x, t0, ctx.expand(3, -1))
    assert torch.allclose(out, x.clamp(-1, 1), atol=1e-5)


def test_paper_flownav_recipe_builds_the_imported_architecture(flownav_files):
    from metricnet_data.models.io import checkpoint as ckpt
    from metricnet_data.models.nomad.model import PolicyConfig
    from metricnet_data.training.recipe import resolve_config
    from metricnet_data.training.model_setup import build_model

    _, run, _ = flownav_files
    cfg = resolve_config("flownav")
    assert cfg["train"]["epochs"] == 30 and cfg["train"]["batch_size"] == 512 and cfg["train"]["lr"] == 1e-4
    with torch.device("meta"):
        model = build_model("flownav", cfg)
    folder = ckpt.latest_checkpoint(run)
    imported = ckpt.tensor_shapes(ckpt.weights_file(folder, ema=True))
    built = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    assert built == imported
    meta = ckpt.read_meta(folder)
    assert PolicyConfig.from_dict(cfg["model"]).to_dict() == PolicyConfig.from_dict(meta.model).to_dict()


def test_goal_masked_average_rules():
    from metricnet_data.models.nomad.model import goal_masked_context

    E, C = 8, 4
    ident = lambda seq, src_key_padding_mask: seq  # noqa: E731 - the average alone
    obs, goal, extra = torch.randn(2, C, E), torch.randn(2, 1, E), torch.randn(2, 1, E)
    pos = torch.zeros(1, C + 2, E)
    mask = torch.tensor([0.0, 1.0])
    got = goal_masked_context(ident, pos, obs, goal, mask, extra, extra_before_goal=True, average="nomad_vint")
    assert torch.allclose(got[0], torch.cat([obs[0], extra[0], goal[0]]).mean(0))
    assert torch.allclose(got[1], torch.cat([obs[1], extra[1]]).sum(0) * (C + 1) / C / (C + 2))
    exact = goal_masked_context(ident, pos, obs, goal, mask, extra)
    assert torch.allclose(exact[1], torch.cat([obs[1], extra[1]]).mean(0))
    # without an extra token both rules are NoMaD's exact mean
    a = goal_masked_context(ident, pos[:, :C + 1], obs, goal, mask, average="nomad_vint")
    b = goal_masked_context(ident, pos[:, :C + 1], obs, goal, mask)
    assert torch.allclose(a, b)


def test_existing_flownav_settings_keep_their_meaning():
    from metricnet_data.models.nomad.model import PolicyConfig

    c = PolicyConfig.from_dict({})
    assert c.depth_branch == "mean" and c.flow_time_scale == 100.0 and c.depth_layer is None
    for bad in ({"depth_branch": "dpt"}, {"depth_pool": 0}, {"depth_layer": -1}, {"flow_time_scale": "x"}):
        with pytest.raises(ValueError):
            PolicyConfig.from_dict(bad)


# ------------------------------------------------------------------------------------ hostile files
def _refused(tmp_path, state_or_bytes, *names):
    tmp_path.mkdir(parents=True, exist_ok=True)
    f = tmp_path / "x.pth"
    if isinstance(state_or_bytes, bytes):
        f.write_bytes(state_or_bytes)
    else:
        torch.save(state_or_bytes, str(f))
    r = _import(f, tmp_path / "run")
    text = " ".join(r.output.split())
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output
    assert "x.pth" in text
    for n in names:
        assert n in text, (n, r.output)
    assert not (tmp_path / "run").exists()
    return text


@functools.lru_cache(maxsize=1)
def _seeded() -> dict:
    return seeded_state("flownav")


def _part(**extra):
    keep = (DEPTH + "cls_token", DEPTH + "blocks.0.", "vision_encoder.compress_depth_enc.", "dist_pred_net.",
            "vision_encoder.positional_encoding.")
    state = {k: v for k, v in _seeded().items() if k.startswith(keep)}
    state.update(extra)
    return state


def test_wrong_shape_extra_and_unknown_tensors_are_named(tmp_path):
    s = _part()
    s["vision_encoder.compress_depth_enc.2.weight"] = torch.zeros(256, 384)  # our mean-token layout
    _refused(tmp_path / "a", s, "vision_encoder.compress_depth_enc.2.weight", "(256, 384)", "(256, 24576)")
    _refused(tmp_path / "b", _part(**{DEPTH + "register_tokens": torch.zeros(1, 4, 384)}),
             DEPTH + "register_tokens")
    _refused(tmp_path / "c", _part(**{"vision_encoder.compress_depth_enc.3.weight": torch.zeros(2)}),
             "vision_encoder.compress_depth_enc.3.weight")
    _refused(tmp_path / "d", _part(**{"vision_encoder.extra_head.weight": torch.zeros(2)}),
             "vision_encoder.extra_head.weight")
    s = _part()
    s["dist_pred_net.network.2.bias"] = torch.full((16,), float("nan"))
    s["vision_encoder.compress_depth_enc.2.bias"] = torch.zeros(256, dtype=torch.int64)
    _refused(tmp_path / "e", s, "dist_pred_net.network.2.bias", "NaN", "vision_encoder.compress_depth_enc.2.bias",
             "torch.int64")


def test_a_missing_tensor_is_named_as_the_file_spells_it(tmp_path):
    s = dict(_seeded())
    del s[DEPTH + "blocks.5.attn.qkv.weight"]
    del s["vision_encoder.compress_depth_enc.2.bias"]
    _refused(tmp_path, s, DEPTH + "blocks.5.attn.qkv.weight", "vision_encoder.compress_depth_enc.2.bias",
             "tensors the file does not provide")


def test_non_tensor_entries_and_pickled_objects_are_refused(tmp_path):
    _refused(tmp_path / "a", _part(epoch=torch.tensor(3)) | {"optimizer": {"lr": 1e-4}}, "not a plain state dict")
    _refused(tmp_path / "b", {"model": nn.Linear(2, 2)}, "weights_only=True")
    _refused(tmp_path / "c", b"not a torch file at all", "not the zip container torch.save writes")


def test_a_zip_bomb_is_refused_before_loading(tmp_path):
    tmp_path.mkdir(parents=True, exist_ok=True)
    good = tmp_path / "good.pth"
    torch.save({"vision_encoder.depth_encoder.cls_token": torch.zeros(1, 1, 384)}, str(good))
    bomb = tmp_path / "bomb.zip"
    with zipfile.ZipFile(good) as z, zipfile.ZipFile(bomb, "w") as out:
        for n in z.namelist():
            out.writestr(n, z.read(n), compress_type=zipfile.ZIP_STORED)
        out.writestr("archive/data/99999", b"\0" * (64 << 20), compress_type=zipfile.ZIP_DEFLATED)
    assert bomb.stat().st_size < (1 << 20)
    _refused(tmp_path / "a", bomb.read_bytes(), "is compressed", "archive/data/99999")


def test_imported_flownav_in_one_closed_loop_episode(flownav_files, tmp_path):
    import pandas as pd

    from test_eval_closed_loop import make_benchmark

    bench = make_benchmark(tmp_path / "bench", episodes=1)
    out = tmp_path / "rep"
    r = CliRunner().invoke(app, [
        "eval", "sim", "--episodes", str(bench), "--policy", str(flownav_files[1]), "--scale", "constant",
        "--control", "position", "--guidance", "none", "--samples", "2", "--seeds", "1", "--max-steps", "2",
        "--limit", "1", "--render-size", "48", "--trajectory-plots", "0", "--out", str(out)])
    assert r.exit_code == 0, r.output
    df = pd.read_csv(out / "results.csv")
    assert len(df) == 1 and df["steps"].iloc[0] >= 1


def test_fine_tune_an_imported_flownav(flownav_files, tmp_path):
    """The depth encoder's weights come from the imported run: no --weights-depth needed."""
    from dataset_factory import make_dataset
    from metricnet_data.models.io import checkpoint as ckpt

    data = make_dataset(tmp_path / "ds", n_traj=2, frames=24, test_fraction=0.0, splits=["train", "test"])
    run = tmp_path / "ft"
    r = CliRunner().invoke(app, ["train", "flownav", "--config", "flownav-finetune", "--data", str(data), "--out",
                                 str(run), "--set", f"train.init_from={flownav_files[1]}", "--set", "train.epochs=1",
                                 "--set", "train.batch_size=64", "--set", "train.warmup_epochs=0",
                                 "--set", "model.image_size=32", "--set", "model.depth_image_size=42",  # 3 x 3 patches
                                 "--workers", "0"])
    assert r.exit_code == 0, r.output
    meta = ckpt.read_meta(ckpt.latest_checkpoint(run))
    assert meta.model["depth_branch"] == "nomad_vint" and meta.model["flow_time_scale"] == 1.0
    assert meta.weights["init_from"]["weights"]["import"]["sha256"]
    r = CliRunner().invoke(app, ["train", "flownav", "--data", str(data), "--out", str(flownav_files[1]), "--resume"])
    assert r.exit_code == 2 and "flownav-finetune" in " ".join(r.output.split())
