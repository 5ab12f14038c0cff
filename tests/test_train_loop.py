"""The training loop: learning on small data, the run folder, exact resume, weight files."""

import json

import numpy as np
import pandas as pd
import pytest
import torch
import yaml
from safetensors.torch import load_file

from metricnet_data.models.io.weights import WeightsError
from metricnet_data.models.io import checkpoint as ckpt
from metricnet_data.training.run_data import epoch_batches
from metricnet_data.training.distributed import Dist
from metricnet_data.training.model_setup import lr_lambda_factory
from metricnet_data.training.recipe import resolve_config
from metricnet_data.training.loop import train
from toy_data import ToyPolicyDataset, ToyScaleDataset

QUIET = dict(say=lambda m: None)
SCALE_MODEL = {"image_size": 32, "use_depth": True, "depth": {"pretrain_image_size": 32, "allow_random_frozen": True}}
POLICY_MODEL = {"num_layers": 1, "encoding": 32, "depth_image_size": 32}


def test_metricnet_learns_phi_and_beats_the_baselines(tmp_path):
    cfg = resolve_config("scalenet", "scalenet-tiny",
                         {"model": SCALE_MODEL, "train": {"epochs": 4, "batch_size": 16, "lr": 3e-3}})
    data = (ToyScaleDataset(192, 32, seed=0), ToyScaleDataset(64, 32, seed=1))
    res = train("scalenet", [], tmp_path / "run", cfg, datasets=data, **QUIET)
    last = res.metrics[-1]
    assert last["test_samples"] == 64
    assert last["mae_m"] < 0.6 * last["baseline_mean_mae_m"]  # clearly below the mean-phi baseline
    assert last["mae_m"] < last["baseline_constant_mae_m"]
    assert abs(last["baseline_train_mean_phi"] - data[0].phis.mean()) < 1e-9
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == [1, 2, 3, 4]
    pred = pd.read_csv(tmp_path / "run" / "predictions.csv")  # the last epoch's test predictions (run report)
    assert len(pred) == 64 and list(pred.columns[:2]) == ["phi_true", "phi_pred"]
    assert np.abs(pred.phi_true - pred.phi_pred).mean() == pytest.approx(last["mae_m"], abs=1e-5)


@pytest.mark.parametrize("kind", ["nomad", "flownav"])
def test_policy_losses_fall(tmp_path, kind):
    cfg = resolve_config(kind, f"{kind}-tiny", {"model": POLICY_MODEL, "train": {"epochs": 3, "batch_size": 16}})
    data = (ToyPolicyDataset(96, 32, seed=0), ToyPolicyDataset(32, 32, seed=1))
    res = train(kind, [], tmp_path / "run", cfg, datasets=data, **QUIET)
    m = res.metrics
    assert m[-1]["train_loss"] < m[0]["train_loss"]
    assert m[-1]["test_action_loss"] < m[0]["test_action_loss"]
    assert m[-1]["test_dist_loss"] < m[0]["test_dist_loss"]
    # the accuracy is over the 32 test samples (no goal is masked at test time): a whole number of them
    assert m[-1]["test_dist_accuracy"] * 32 == pytest.approx(round(m[-1]["test_dist_accuracy"] * 32), abs=1e-9)


def test_distance_accuracy_counts_rounded_clamped_predictions():
    from torch.utils.data import default_collate

    from metricnet_data.training.model_setup import build_model
    from metricnet_data.training.metrics import evaluate_policy

    cfg = resolve_config("nomad", "nomad-tiny", {"model": POLICY_MODEL})
    model = build_model("nomad", cfg)
    ds = ToyPolicyDataset(6, 32, seed=0)
    batch = default_collate([ds[i] for i in range(6)])
    batch["distance"] = torch.tensor([0, 3, 5, 20, 7, 1])
    # rounded, clamped to [0, max_goal_dist = 20]: 0 ok, 3 ok, 6 != 5, 20 ok, 7 ok, 2 (half to even) != 1
    preds = torch.tensor([-2.0, 3.4, 5.6, 25.0, 7.0, 1.5])
    model.predict_distance = lambda ctx: preds
    out = model.losses(batch, train=False)
    assert float(out["dist_correct"]) == 4 and float(out["dist_count"]) == 6
    # over batches: correct / count summed, not a mean of per-batch ratios (5 of 8 here, not (4/6 + 1/2) / 2)
    two = {k: v[:2] if torch.is_tensor(v) else v for k, v in batch.items()}
    two["distance"] = torch.tensor([0, 4])
    batches = [batch, two]
    preds_of = iter([preds, torch.tensor([0.2, 9.0])])
    model.predict_distance = lambda ctx: next(preds_of)
    res = evaluate_policy(model, batches, torch.device("cpu"), 0, lambda: torch.autocast("cpu", enabled=False))
    assert res["test_samples"] == 8 and res["test_dist_accuracy"] == pytest.approx(5 / 8)


def test_run_folder_layout_and_checkpoint_contents(tmp_path):
    cfg = resolve_config("nomad", "nomad-tiny", {"model": POLICY_MODEL, "train": {"epochs": 1, "batch_size": 16}})
    run = tmp_path / "run"
    train("nomad", ["/data/x"], run, cfg, datasets=(ToyPolicyDataset(32, 32), ToyPolicyDataset(16, 32, seed=1)),
          **QUIET)
    assert yaml.safe_load((run / "config.yaml").read_text())["model"]["encoding"] == 32
    assert any((run / "tb").iterdir())
    folder = ckpt.latest_checkpoint(run)
    assert (run / "last").read_text().strip() == f"checkpoints/{folder.name}"
    assert {p.name for p in folder.iterdir()} == {"model.safetensors", "ema.safetensors", "state.pt", "meta.json"}
    state = torch.load(folder / "state.pt", weights_only=True)
    assert {"optimizer", "scheduler", "rng", "step", "epoch", "data_seed"} <= set(state)
    meta = ckpt.read_meta(folder)
    assert meta.kind == "nomad" and meta.preprocessing["image_size"] == 32
    assert meta.preprocess_function == "metricnet_data.models.preprocess.preprocess_policy"
    assert meta.action_normalisation["delta_min"] == pytest.approx(list(ToyPolicyDataset(32, 32).action_stats.min))
    assert "phi_definition" in meta.labels
    assert json.loads((folder / "meta.json").read_text()) == meta.to_dict()  # the typed meta is the whole file
    assert "normaliser.dmin" in load_file(str(folder / "ema.safetensors"))
    with pytest.raises(ValueError, match="--resume"):
        train("nomad", [], run, cfg, datasets=(ToyPolicyDataset(32, 32), None), **QUIET)


def _weights(run):
    return load_file(str(ckpt.latest_checkpoint(run) / "model.safetensors"))


@pytest.mark.parametrize("kind", ["nomad", "scalenet"])
def test_resume_after_interrupt_gives_identical_weights(tmp_path, kind):
    over = {"epochs": 2, "batch_size": 8, "checkpoint_every_steps": 2, "deterministic": True, "keep_checkpoints": 5}
    if kind == "scalenet":
        # with waypoint-noise augmentation on: its draws come from the run's generator, so resuming is exact
        cfg = resolve_config(kind, "scalenet-tiny", {"model": dict(SCALE_MODEL, dropout=0.1),
                                                     "train": dict(over, waypoint_noise=0.2)})
        data = lambda: (ToyScaleDataset(40, 32), ToyScaleDataset(8, 32, seed=1))  # noqa: E731
    else:
        cfg = resolve_config(kind, "nomad-tiny", {"model": POLICY_MODEL, "train": over})
        data = lambda: (ToyPolicyDataset(40, 32), ToyPolicyDataset(8, 32, seed=1))  # noqa: E731
    full = train(kind, [], tmp_path / "full", cfg, datasets=data(), **QUIET)
    assert full.step == 10

    def interrupt(step):
        if step == 7:  # after the step-6 checkpoint, mid second epoch
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(kind, [], tmp_path / "cut", cfg, datasets=data(), on_step=interrupt, **QUIET)
    assert ckpt.latest_checkpoint(tmp_path / "cut").name == "step-00000006"
    resumed = train(kind, [], tmp_path / "cut", cfg, resume=True, datasets=data(), **QUIET)
    assert resumed.step == 10
    a, b = _weights(tmp_path / "full"), _weights(tmp_path / "cut")
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    if kind == "nomad":
        ea = load_file(str(ckpt.latest_checkpoint(tmp_path / "full") / "ema.safetensors"))
        eb = load_file(str(ckpt.latest_checkpoint(tmp_path / "cut") / "ema.safetensors"))
        assert all(torch.equal(ea[k], eb[k]) for k in ea)
    la = (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()
    lb = (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()
    assert len(la) == len(lb) == 2


def test_waypoint_noise_changes_training_and_repeats_exactly(tmp_path):
    over = {"epochs": 1, "batch_size": 8, "deterministic": True}
    runs = {}
    for name, sigma in (("a", 0.3), ("b", 0.3), ("off", 0.0)):
        cfg = resolve_config("scalenet", "scalenet-tiny", {"model": SCALE_MODEL,
                                                           "train": dict(over, waypoint_noise=sigma)})
        train("scalenet", [], tmp_path / name, cfg, datasets=(ToyScaleDataset(24, 32), None), **QUIET)
        runs[name] = _weights(tmp_path / name)
    assert all(torch.equal(runs["a"][k], runs["b"][k]) for k in runs["a"])
    assert any(not torch.equal(runs["a"][k], runs["off"][k]) for k in runs["a"])
    # the same inputs and seed give the same bytes: the checkpoint holds no wall-clock time
    a, b = ckpt.latest_checkpoint(tmp_path / "a"), ckpt.latest_checkpoint(tmp_path / "b")
    for f in sorted(p.name for p in a.iterdir()):
        assert (a / f).read_bytes() == (b / f).read_bytes(), f


def test_wrong_weight_files_are_refused(tmp_path):
    cfg = resolve_config("scalenet", "scalenet-tiny", {"model": SCALE_MODEL, "train": {"epochs": 1}})
    bad = tmp_path / "efficientnet-b0.pth"
    torch.save({"features.0.weight": torch.zeros(1)}, bad)
    with pytest.raises(WeightsError, match=str(bad)):
        train("scalenet", [], tmp_path / "r1", cfg, weights_effnet=str(bad),
              datasets=(ToyScaleDataset(16, 32), None), **QUIET)
    with pytest.raises(WeightsError, match="depth_anything_v2_vits"):
        train("scalenet", [], tmp_path / "r2", cfg, weights_depth=str(bad),
              datasets=(ToyScaleDataset(16, 32), None), **QUIET)
    with pytest.raises(FileNotFoundError, match="no-such.pth"):
        train("scalenet", [], tmp_path / "r3", cfg, weights_effnet=str(tmp_path / "no-such.pth"),
              datasets=(ToyScaleDataset(16, 32), None), **QUIET)
    pcfg = resolve_config("nomad", "nomad-tiny", {"model": POLICY_MODEL})
    with pytest.raises(ValueError, match="no depth encoder"):
        train("nomad", [], tmp_path / "r4", pcfg, weights_depth=str(bad),
              datasets=(ToyPolicyDataset(16, 32), None), **QUIET)


def test_schedule_and_data_order():
    f = lr_lambda_factory(total=100, warmup=10, min_ratio=0.0)
    assert f(0) == pytest.approx(0.1) and f(9) == pytest.approx(1.0) and f(10) == pytest.approx(1.0)
    assert f(55) == pytest.approx(0.5) and f(100) == pytest.approx(0.0, abs=1e-12)
    a = epoch_batches(50, 8, seed=3, epoch=1, dist=Dist())
    assert a == epoch_batches(50, 8, seed=3, epoch=1, dist=Dist())
    assert a != epoch_batches(50, 8, seed=3, epoch=2, dist=Dist())
    assert len(a) == 6 and all(len(b) == 8 for b in a)
    r0 = epoch_batches(50, 8, 3, 1, Dist(2, 0, 0))
    r1 = epoch_batches(50, 8, 3, 1, Dist(2, 1, 1))
    assert not set(sum(r0, [])) & set(sum(r1, [])) - set(sum(r0, []))  # ranks split the permutation
    assert all(len(b) == 4 for b in r0 + r1)


class _EpochSpy(ToyPolicyDataset):
    """Records the dataset epoch each training sample is drawn in (its goal, negative and mirror draws)."""

    def __init__(self, *a, **kw):
        super().__init__(*a, **kw)
        self.epoch, self.seen = 0, []

    def set_epoch(self, epoch):
        self.epoch = int(epoch)

    def __getitem__(self, i):
        self.seen.append(self.epoch)
        return super().__getitem__(i)


def test_every_epoch_draws_its_own_goals(tmp_path):
    """The loop calls the training set's set_epoch before each epoch: per-sample draws (a policy's goal distance,
    its negatives, the mirror) are new each epoch, not the first epoch's repeated (and resume redraws exactly)."""
    cfg = resolve_config("nomad", "nomad-tiny", {"model": POLICY_MODEL, "train": {"epochs": 3, "batch_size": 8}})
    tr = _EpochSpy(24, 32)
    train("nomad", [], tmp_path / "run", cfg, datasets=(tr, ToyPolicyDataset(8, 32, seed=1)), **QUIET)
    assert sorted(set(tr.seen)) == [0, 1, 2] and tr.seen == sorted(tr.seen)


def test_policy_goal_draws_change_with_the_epoch(tmp_path):
    from dataset_factory import make_dataset
    from metricnet_data.training.datasets import PolicyDataset

    root = make_dataset(tmp_path / "ds", n_traj=2, frames=40)
    ds = PolicyDataset([root], "train", image_size=32)
    first = [ds.plan(i).distance for i in range(len(ds))]
    ds.set_epoch(1)
    again = [ds.plan(i).distance for i in range(len(ds))]
    assert first != again
    ds.set_epoch(0)
    assert [ds.plan(i).distance for i in range(len(ds))] == first


def test_a_checkpoint_naming_the_former_preprocess_module_still_loads(tmp_path):
    """Run folders record the preprocessing function by its path; the path checkpoints used to write
    (``metricnet_data.training.preprocess.*``) reads as the function's home in ``models.preprocess``."""
    from untrained_runs import make_untrained_run

    from metricnet_data.config import TRAIN_DIR
    from metricnet_data.models import load_policy

    run = make_untrained_run("nomad", tmp_path / "run", recipe=TRAIN_DIR / "nomad-tiny.yaml")
    folder = ckpt.latest_checkpoint(run)
    raw = json.loads((folder / "meta.json").read_text())
    assert raw["preprocessing"]["function"] == "metricnet_data.models.preprocess.preprocess_policy"
    raw["preprocessing"]["function"] = "metricnet_data.training.preprocess.preprocess_policy"
    (folder / "meta.json").write_text(json.dumps(raw))
    h = load_policy(run)
    assert h.meta["preprocessing"]["function"] == "metricnet_data.models.preprocess.preprocess_policy"
    assert ckpt.read_meta(folder).preprocess_function == "metricnet_data.models.preprocess.preprocess_policy"
    import metricnet_data.models.preprocess as pre

    assert callable(getattr(pre, h.meta["preprocessing"]["function"].rsplit(".", 1)[1]))


def test_train_from_python_checks_the_recipe(tmp_path):
    """``train()`` applies the recipe checks the command line applies: a bad value or a setting that does nothing is
    refused before anything is written."""
    cfg = resolve_config("nomad", "nomad-tiny", {"model": POLICY_MODEL})
    data = (ToyPolicyDataset(32, 32), None)
    with pytest.raises(ValueError, match="train.epochs must be a whole number"):
        train("nomad", [], tmp_path / "a", dict(cfg, train=dict(cfg["train"], epochs=0)), datasets=data, **QUIET)
    with pytest.raises(ValueError, match="unknown section"):
        train("nomad", [], tmp_path / "b", dict(cfg, optimiser={}), datasets=data, **QUIET)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_a_setting_that_does_nothing_is_refused():
    """model.image_size does nothing when the model reads cached features: a recipe that sets it is told so."""
    resolve_config("nomad", "nomad-cpu")  # the CPU recipe itself sets none
    with pytest.raises(ValueError, match="model.image_size does nothing"):
        resolve_config("nomad", "nomad-cpu", {"model": {"image_size": 128}})
    with pytest.raises(ValueError, match="model.image_size does nothing"):
        resolve_config("scalenet", "scalenet-cpu", {"model": {"image_size": 64}})
    assert resolve_config("nomad", "nomad-tiny", {"model": {"image_size": 64}})["model"]["image_size"] == 64
