"""`metricnet-data export nomad | scalenet`: run folders written back in the authors' checkpoint layout.

Round trips both ways (export after import gives the authors' file back; import after export gives the run's
weights back), bit for bit, and a strict load of every exported file into a module with exactly the recorded
layout of their model (tests/data/release_*.json: the names and shapes their code registers).
"""

from __future__ import annotations

import hashlib

import pytest
import torch
import yaml
from safetensors.torch import load_file
from typer.testing import CliRunner

from metricnet_data.cli.main import app
from metricnet_data.models.io import checkpoint as ckpt
from release_fixtures import layout_module, layout_of, manifest, write_released

# the paper recipe (train/nomad.yaml) at 32 px: EfficientNet's tensors do not depend on the input size
NOMAD_RUN = {"model": {"image_size": 32}, "train": {"epochs": 1, "batch_size": 4, "amp": False, "compile": False,
                                                    "workers": 0, "warmup_epochs": 0, "checkpoint_every_steps": 0}}


def _cli(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _load(f):
    return torch.load(str(f), map_location="cpu", weights_only=True)


def _same(a: dict, b: dict) -> None:
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert torch.equal(a[k], b[k]), k


def _strict_load_their_layout(state: dict, name: str) -> None:
    rec = manifest(name)["tensors"]
    assert layout_of(state) == rec  # every name, shape and dtype; nothing missing, nothing extra
    layout_module(rec).load_state_dict(state, strict=True)


@pytest.fixture(scope="module")
def trained_nomad(tmp_path_factory):
    """Two training steps of the paper NoMaD recipe (EMA and raw weights differ after the second)."""
    from metricnet_data.training.recipe import resolve_config
    from metricnet_data.training.loop import train
    from toy_data import ToyPolicyDataset

    d = tmp_path_factory.mktemp("trained")
    cfg = resolve_config("nomad", "nomad", NOMAD_RUN)
    train("nomad", [], d / "run", cfg, datasets=(ToyPolicyDataset(8, 32, seed=0), None), say=lambda m: None)
    return d / "run"


def test_export_after_import_gives_the_released_nomad_back(tmp_path):
    f = write_released("nomad", tmp_path / "nomad.pth", seed=3)
    assert _cli("import", "nomad", f, "--out", tmp_path / "run").exit_code == 0
    r = _cli("export", "nomad", tmp_path / "run", "--out", tmp_path / "back.pth")
    assert r.exit_code == 0, r.output
    back = _load(tmp_path / "back.pth")
    _same(_load(f), back)  # the template layer and position table included (kept at import)
    _strict_load_their_layout(back, "nomad")
    assert type(back) is dict and all(isinstance(v, torch.Tensor) for v in back.values())  # a plain state dict
    # the config their deployment reads, and our import reads back
    conf = yaml.safe_load((tmp_path / "back.yaml").read_text())
    assert conf["model_type"] == "nomad" and conf["vision_encoder"] == "nomad_vint"
    assert conf["context_size"] == 3 and conf["image_size"] == [96, 96] and conf["cond_predict_scale"] is False
    assert conf["action_stats"] == {"min": [-2.5, -4.0], "max": [5.0, 4.0]}


def test_export_after_import_gives_the_released_metricnet_back(tmp_path):
    f = write_released("metricnet", tmp_path / "latest.pth", seed=4)
    assert _cli("import", "scalenet", f, "--out", tmp_path / "run").exit_code == 0
    r = _cli("export", "scalenet", tmp_path / "run", "--out", tmp_path / "back.pth")
    assert r.exit_code == 0, r.output
    back = _load(tmp_path / "back.pth")
    _same(_load(f), back)  # _orig_mod. keys, qkv joined again, BatchNorm counters int64
    _strict_load_their_layout(back, "metricnet")
    # their benchmark strips the compile prefix, then loads strictly
    plain = {k[len("_orig_mod."):]: v for k, v in back.items()}
    layout_module({k[len("_orig_mod."):]: v for k, v in manifest("metricnet")["tensors"].items()}).load_state_dict(
        plain, strict=True)
    scale = yaml.safe_load((tmp_path / "back.yaml").read_text())["scale"]
    assert scale["d_model"] == 384 and scale["n_conv_res_blocks"] == 1 and scale["n_lin_res_blocks"] == 3


def test_trained_nomad_exports_to_their_layout_and_imports_back(trained_nomad, tmp_path):
    out = tmp_path / "nomad.pth"
    r = _cli("export", "nomad", trained_nomad, "--out", out)
    assert r.exit_code == 0, r.output
    assert "ema weights" in " ".join(r.output.split()) and "freshly initialised" in " ".join(r.output.split())
    exported = _load(out)
    _strict_load_their_layout(exported, "nomad")
    folder = ckpt.latest_checkpoint(trained_nomad)
    ema, raw = ckpt.read_weights(folder, ema=True), ckpt.read_weights(folder, ema=False)
    assert not torch.equal(ema["dist_head.4.weight"], raw["dist_head.4.weight"])
    assert torch.equal(exported["dist_pred_net.network.4.weight"], ema["dist_head.4.weight"])  # the EMA weights
    # import after export: the run's EMA weights, bit for bit, under our names (the YAML gives the settings)
    r = _cli("import", "nomad", out, "--out", tmp_path / "again", "--original-config", tmp_path / "nomad.yaml")
    assert r.exit_code == 0, r.output
    _same(ema, ckpt.read_weights(ckpt.latest_checkpoint(tmp_path / "again"), ema=True))
    # --weights model: the raw weights
    assert _cli("export", "nomad", trained_nomad, "--out", tmp_path / "raw.pth", "--weights", "model").exit_code == 0
    assert torch.equal(_load(tmp_path / "raw.pth")["dist_pred_net.network.4.weight"], raw["dist_head.4.weight"])


def test_export_is_deterministic_atomic_and_needs_force(trained_nomad, tmp_path):
    out = tmp_path / "a" / "nomad.pth"
    out.parent.mkdir()
    assert _cli("export", "nomad", trained_nomad, "--out", out).exit_code == 0
    first = hashlib.sha256(out.read_bytes()).hexdigest(), (out.parent / "nomad.yaml").read_bytes()
    r = _cli("export", "nomad", trained_nomad, "--out", out)
    assert r.exit_code == 2 and "exists" in r.output and "--force" in " ".join(r.output.split())
    (out.parent / "nomad.yaml").unlink()
    r = _cli("export", "nomad", trained_nomad, "--out", out)  # the .pth alone blocks it too
    assert r.exit_code == 2 and "exists" in r.output
    assert _cli("export", "nomad", trained_nomad, "--out", out, "--force").exit_code == 0
    assert (hashlib.sha256(out.read_bytes()).hexdigest(), (out.parent / "nomad.yaml").read_bytes()) == first
    assert sorted(p.name for p in out.parent.iterdir()) == ["nomad.pth", "nomad.yaml"]  # no temporary left


def test_released_architecture_metricnet_exports_and_imports_back(tmp_path):
    """A released-architecture MetricNet whose weights come from no file (seeded init, BatchNorm updated)."""
    from metricnet_data.models.metricnet.released_arch import RELEASED_METRICNET, ReleasedMetricNet

    torch.manual_seed(0)
    model = ReleasedMetricNet()
    model.train()
    with torch.no_grad():  # running statistics and counters that are not the initial ones
        model(torch.randn(2, 3, 224, 224), torch.cumsum(torch.rand(2, 8, 2), dim=1))
    weights = model.state_dict()
    meta = {"format": 1, "kind": "scalenet", "architecture": RELEASED_METRICNET, "model": model.cfg.to_dict()}
    ckpt.save_checkpoint(tmp_path / "run", 7, weights, meta, {})
    assert _cli("export", "scalenet", tmp_path / "run", "--out", tmp_path / "m.pth").exit_code == 0
    _strict_load_their_layout(_load(tmp_path / "m.pth"), "metricnet")
    assert _cli("import", "scalenet", tmp_path / "m.pth", "--out", tmp_path / "again").exit_code == 0
    _same({k: v for k, v in weights.items()}, ckpt.read_weights(ckpt.latest_checkpoint(tmp_path / "again")))


def _fake_run(path, meta):
    ckpt.save_checkpoint(path, 0, {"x": torch.zeros(1)}, meta, {})
    return path


@pytest.mark.parametrize("model, needle", [
    ({"features": {"encoder": "lite0", "input_size": [128, 96]}}, "cached-feature policy"),
    ({"effnet": {"name": "efficientnet-b0", "width_coefficient": 0.25}}, "scaled B0"),
    ({"encoder": "lite0"}, "'lite0'"),
    ({"cond_predict_scale": True}, "cond_predict_scale"),
    ({"unet_kernel": 5}, "unet_kernel"),
    ({"groupnorm_eps": None}, "groupnorm_eps"),
])
def test_runs_that_are_not_their_nomad_are_refused(tmp_path, model, needle):
    from metricnet_data.training.recipe import resolve_config

    m = dict(resolve_config("nomad")["model"], **model)
    run = _fake_run(tmp_path / "run", {"kind": "nomad", "model": m})
    r = _cli("export", "nomad", run, "--out", tmp_path / "x.pth")
    text = " ".join(r.output.split())  # the console wraps long lines
    assert r.exit_code == 2 and needle in text and "not the original architecture" in text
    assert not (tmp_path / "x.pth").exists()


def test_other_kinds_are_refused_with_the_reason(tmp_path):
    from metricnet_data.training.recipe import resolve_config

    ours = _fake_run(tmp_path / "ours", {"kind": "scalenet", "model": resolve_config("scalenet")["model"]})
    r = _cli("export", "scalenet", ours, "--out", tmp_path / "x.pth")
    text = " ".join(r.output.split())
    assert r.exit_code == 2 and "not the released architecture" in text and "img_proj" in text
    fn = _fake_run(tmp_path / "fn", {"kind": "flownav", "model": resolve_config("flownav")["model"]})
    r = _cli("export", "nomad", fn, "--out", tmp_path / "x.pth")
    assert r.exit_code == 2 and "'flownav' run" in r.output
    r = _cli("export", "scalenet", fn, "--out", tmp_path / "x.pth")
    assert r.exit_code == 2 and "'flownav' run" in r.output
    r = _cli("export", "nomad", tmp_path / "nowhere", "--out", tmp_path / "x.pth")
    assert r.exit_code == 2 and "no checkpoint" in r.output
    assert not (tmp_path / "x.pth").exists()


@pytest.mark.parametrize("edit, needle", [
    ({"image_size": "big"}, "meta.json"),
    ({"context": 10 ** 9}, "meta.json"),
    ({"down_dims": None}, "meta.json"),
])
def test_a_crafted_meta_json_is_a_clear_error(trained_nomad, tmp_path, edit, needle):
    import json
    import shutil

    run = tmp_path / "run"
    shutil.copytree(trained_nomad, run)
    f = ckpt.latest_checkpoint(run) / "meta.json"
    meta = json.loads(f.read_text())
    meta["model"].update(edit)
    f.write_text(json.dumps(meta))
    r = _cli("export", "nomad", run, "--out", tmp_path / "x.pth")
    assert r.exit_code == 2 and needle in " ".join(r.output.split()) and "Traceback" not in r.output
    assert not (tmp_path / "x.pth").exists()
