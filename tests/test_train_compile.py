"""``train.cpu_compile``: a checked recipe setting; where torch.compile cannot run, or fails, the run says so in one
line and trains eagerly, to the eager run's bytes; a compiled run repeats exactly (slow: it compiles)."""

import pytest
import torch
from safetensors.torch import load_file

from dataset_factory import small_cached_run
from metricnet_data.models.io import checkpoint as ckpt
from metricnet_data.training import compile as compile_mod
from metricnet_data.training import kinds as kinds_mod
from metricnet_data.training.loop import train
from metricnet_data.training.recipe import resolve_config

SIZE = (128, 96)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A few dozen segments: a training run of a few steps."""
    return small_cached_run(tmp_path_factory.mktemp("compile-run") / "ds", SIZE)


def _run(root, out, kind: str, cpu_compile: str, say=lambda m: None) -> dict:
    """The trained weights (the checkpoint's bytes also hold the recipe, which names cpu_compile)."""
    over = {"train": {"epochs": 1, "batch_size": 8, "cpu_compile": cpu_compile, "deterministic": True,
                      "eval_max_batches": 1},
            "model": {"encoding": 32, "down_dims": [16, 32], "unet_groups": 4} if kind != "scalenet"
            else {"d_model": 32, "ff_dim": 64, "features": {"layer": "stride16"}}}
    train(kind, [str(root)], str(out), resolve_config(kind, f"{kind}-cpu", over), say=say)
    return load_file(str(ckpt.latest_checkpoint(out) / "model.safetensors"))


def _same(a: dict, b: dict) -> bool:
    return sorted(a) == sorted(b) and all(torch.equal(a[k], b[k]) for k in a)


def test_cpu_compile_is_a_checked_recipe_setting():
    assert resolve_config("nomad", "nomad-cpu", {"train": {"cpu_compile": "default"}})["train"]["cpu_compile"] \
        == "default"
    with pytest.raises(ValueError, match="train.cpu_compile must be one of none, default "):
        resolve_config("nomad", "nomad-cpu", {"train": {"cpu_compile": "fast"}})
    with pytest.raises(ValueError, match="train.cpu_compile must be one of"):  # autotuning picks kernels by timing
        resolve_config("nomad", "nomad-cpu", {"train": {"cpu_compile": "max-autotune-no-cudagraphs"}})
    with pytest.raises(ValueError, match="train.cpu_compile must be text"):
        resolve_config("nomad", "nomad-cpu", {"train": {"cpu_compile": True}})
    for kind in ("scalenet", "nomad", "flownav"):  # eager by default: the compile costs more than it saves there
        assert resolve_config(kind, f"{kind}-cpu")["train"]["cpu_compile"] == "none"
        assert resolve_config(kind, kind)["train"]["cpu_compile"] == "none"


@pytest.mark.parametrize("kind", ["scalenet", "nomad"])
def test_without_a_compiler_the_run_is_eager_and_says_so(small, tmp_path, monkeypatch, kind):
    eager = _run(small, tmp_path / "eager", kind, "none")
    monkeypatch.setattr(compile_mod, "cpu_compile_unavailable", lambda: "no C++ compiler was found")
    notes: list[str] = []
    assert _same(_run(small, tmp_path / "c", kind, "default", notes.append), eager)
    assert any("train.cpu_compile is default, but no C++ compiler was found: training eagerly" in n for n in notes)


def test_a_failing_compile_falls_back_to_eager_with_a_note(small, tmp_path, monkeypatch):
    import torch._dynamo.exc as dexc

    eager = _run(small, tmp_path / "eager", "nomad", "none")
    calls = []

    def failing(self, model, options, restore):
        calls.append(options)

        def net(*a, **k):  # fails before any random draw, as a compile does at the first call
            raise dexc.TorchDynamoException("the backend could not build a kernel")
        return net

    monkeypatch.setattr(kinds_mod.PolicyTraining, "compile_for_training", failing)
    notes: list[str] = []
    assert _same(_run(small, tmp_path / "c", "nomad", "default", notes.append), eager)
    assert calls == [{"mode": None, "dynamic": False}]
    assert any("torch.compile failed (TorchDynamoException: the backend could not build a kernel); training "
               "eagerly" in n for n in notes), notes


def test_a_compile_failing_after_the_random_draws_retries_from_the_same_draws(small, tmp_path, monkeypatch):
    """A backward compile fails after the forward drew its noise: the eager retry draws the same again, so the run
    equals an eager run (and a resumed run repeats it)."""
    import torch._dynamo.exc as dexc

    eager = _run(small, tmp_path / "eager", "nomad", "none")

    def failing(self, model, options, restore):
        def net(batch, gen=None, train=True):
            model(batch, gen=gen, train=train)  # the forward's draws, from the run's generator
            torch.rand(16)  # and torch's global one (dropout)
            raise dexc.TorchDynamoException("the backward graph could not be compiled")
        return net

    monkeypatch.setattr(kinds_mod.PolicyTraining, "compile_for_training", failing)
    notes: list[str] = []
    assert _same(_run(small, tmp_path / "c", "nomad", "default", notes.append), eager)
    assert any("torch.compile failed (TorchDynamoException" in n for n in notes), notes


def test_the_policy_compiles_in_place_and_keeps_its_state_dict_keys():
    from metricnet_data.models.kinds import kind_of

    cfg = resolve_config("nomad", "nomad-cpu", {"model": {"encoding": 32, "down_dims": [16, 32], "unet_groups": 4}})
    model = kind_of("nomad").build(cfg["model"])
    keys = list(model.state_dict())
    restore: list = []
    net = kinds_mod.training_of("nomad").compile_for_training(model, {"dynamic": False}, restore)
    assert net is model and list(model.state_dict()) == keys
    assert model.encoder._compiled_call_impl is not None and model.noise_net._compiled_call_impl is not None
    for f in restore:
        f()
    assert model.encoder._compiled_call_impl is None and model.noise_net._compiled_call_impl is None


@pytest.mark.slow
@pytest.mark.skipif(compile_mod.cpu_compile_unavailable() is not None, reason="torch.compile cannot run here")
def test_a_compiled_run_repeats_exactly(small, tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path / "inductor"))
    notes: list[str] = []
    a = _run(small, tmp_path / "a", "nomad", "default", notes.append)
    assert any("compiling the training network, took" in n for n in notes), notes
    _run(small, tmp_path / "b", "nomad", "default")
    assert (ckpt.latest_checkpoint(tmp_path / "a") / "model.safetensors").read_bytes() == \
        (ckpt.latest_checkpoint(tmp_path / "b") / "model.safetensors").read_bytes()  # the same bytes
    assert not _same(a, _run(small, tmp_path / "c", "nomad", "none"))  # the compiled kernels ran (other rounding)
