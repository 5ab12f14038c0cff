"""MetricNet on scenes it never saw: the CPU recipe, trained through the CLI as a user would, beats the mean-phi
baseline on the held-out scenes' segments (a ranking test; no wall-clock assertion).

The data: procedural scenes from `synth --purpose scalenet` (mixed path shapes, strides 1-5 as the demo), split by
scene; frozen Lite0 features from the wheel; the `scalenet-cpu` recipe for a few epochs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from metricnet_data.cli.main import app

pytestmark = pytest.mark.slow  # trains MetricNet on synthesised scenes: `make test-slow`


def _ok(res):
    assert res.exit_code == 0, res.output
    return res


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("heldout")
    data, run = root / "sim-scalenet", root / "run"
    _ok(CliRunner().invoke(app, [
        "synth", "--scenes", "procedural", "--purpose", "scalenet", "--trajectories", "36", "--per-scene", "2",
        "--image-size", "128x96", "--set", "labels.strides=1-5", "--set", "nav.max_geodesic_m=12",
        "--set", "labels.test_fraction=0.25", "--seed", "0", "--workers", "2", "--out", str(data),
        # the split is drawn per (dataset name, scene): the name fixes which 4 of the 18 scenes are held out
        "--name", "sim-procedural"]))
    _ok(CliRunner().invoke(app, ["features", str(data)]))
    _ok(CliRunner().invoke(app, [
        "train", "scalenet", "--config", "scalenet-cpu", "--data", str(data), "--out", str(run),
        "--set", "train.epochs=3"]))
    return data, run


def test_metricnet_beats_the_mean_phi_baseline_on_held_out_scenes(trained):
    import pandas as pd

    data, run = trained
    trajs = pd.read_parquet(data / "trajectories.parquet")
    by_group = trajs.groupby("group")["split"].agg(set)
    assert all(len(s) == 1 for s in by_group)  # no scene on both sides
    held = [g for g, s in by_group.items() if s == {"test"}]
    assert 2 <= len(held) < len(by_group)  # whole scenes held out, the rest trained on
    last = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()][-1]
    # the ranking: lower error than predicting the training set's mean phi for every held-out segment
    assert last["test_samples"] > 500
    assert last["mae_m"] < last["baseline_mean_mae_m"], last
    assert last["rel_err"] < last["baseline_mean_rel_err"], last
    pred = pd.read_csv(run / "predictions.csv")
    # and it tracks the scale: predictions rise with the true phi (rank correlation on held-out segments)
    rho = pred[["phi_true", "phi_pred"]].corr(method="spearman").iloc[0, 1]
    assert rho > 0.5, rho
    assert np.isfinite(pred["phi_pred"]).all()


def test_eval_scalenet_scores_a_dataset_with_turning_and_straight_figures(trained, tmp_path):
    """`eval scalenet` on the held-out scenes (the test split) gives the training run's own last figures, split
    into turning and straight segments; it warns when the segments include groups the run trained on (the dataset
    itself, or a re-split copy of it), and writes only into --out."""
    import shutil

    data, run = trained
    out = tmp_path / "ev"
    before = sorted(p.relative_to(data) for p in data.rglob("*"))
    res = _ok(CliRunner().invoke(app, ["eval", "scalenet", str(run), "--data", str(data), "--split", "test",
                                       "--out", str(out)]))
    assert "warning" not in res.output
    assert sorted(p.relative_to(data) for p in data.rglob("*")) == before  # nothing written into the dataset
    fig = json.loads((out / "metrics.json").read_text())
    last = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()][-1]
    assert fig["samples"] == last["test_samples"]
    assert fig["mae_m"] == pytest.approx(last["mae_m"], rel=1e-5)
    assert fig["baseline_mean_mae_m"] == pytest.approx(last["baseline_mean_mae_m"], rel=1e-9)
    assert fig["turning"]["samples"] + fig["straight"]["samples"] == fig["samples"]
    assert fig["turning"]["samples"] > 0 and fig["straight"]["samples"] > 0
    assert fig["turning"]["rel_err"] == pytest.approx(last["turning_rel_err"], rel=1e-5)
    assert set(fig["by_stride"]) <= {"1", "2", "3", "4", "5"}
    pred = np.loadtxt(out / "predictions.csv", delimiter=",", skiprows=1)
    assert pred.shape == (fig["samples"], 4)
    assert (out / "index.html").read_text().count("<img") == 2
    # the whole dataset: its training scenes are flagged
    res = _ok(CliRunner().invoke(app, ["eval", "scalenet", str(run), "--data", str(data), "--data", str(data),
                                       "--out", str(tmp_path / "all")]))
    assert "warning" in res.output and "trained on" in res.output
    n_all = json.loads((tmp_path / "all" / "metrics.json").read_text())["samples"]
    assert n_all > fig["samples"]  # and a folder given twice is scored once:
    assert n_all == len(pd_segments(data))
    # a copy re-split with another seed: its test side now holds training scenes, and is flagged by group
    copy = tmp_path / "resplit"
    shutil.copytree(data, copy)
    _ok(CliRunner().invoke(app, ["index", str(copy), "--seed", "2"]))
    res = _ok(CliRunner().invoke(app, ["eval", "scalenet", str(run), "--data", str(copy), "--split", "test",
                                       "--out", str(tmp_path / "rs")]))
    assert "warning" in res.output and "re-split" in res.output
    # --out may not be a run or a dataset folder; a dataset without the run's feature cache names the command
    for bad in (run, data, run / "checkpoints", data / "features", data / "newsub"):
        res = CliRunner().invoke(app, ["eval", "scalenet", str(run), "--data", str(data), "--out", str(bad)])
        assert res.exit_code != 0 and "folder of its own" in res.output and "Traceback" not in res.output
    assert not (data / "newsub").exists()
    # the same folder named two ways is scored once
    res = _ok(CliRunner().invoke(app, ["eval", "scalenet", str(run), "--data", str(data), "--data",
                                       str(data / ".." / data.name), "--split", "test", "--out", str(tmp_path / "two")]))
    assert json.loads((tmp_path / "two" / "metrics.json").read_text())["samples"] == fig["samples"]
    shutil.rmtree(copy / "features")
    res = CliRunner().invoke(app, ["eval", "scalenet", str(run), "--data", str(copy), "--out", str(tmp_path / "nc")])
    # the console wraps long lines (the folder's path may be long): compare the words
    assert res.exit_code != 0 and f"metricnet-data features {copy}" in " ".join(res.output.split()), res.output
    assert not (copy / "features").exists()


def pd_segments(root: Path):
    import pandas as pd

    return pd.read_parquet(root / "segments.parquet", columns=["t"])


@pytest.mark.parametrize("edit, match", [
    ({"train_mean_phi": "abc"}, "train_mean_phi"), ({"train_mean_phi": float("nan")}, "train_mean_phi"),
    ({"train_mean_phi": [1]}, "train_mean_phi"), ({"constant_phi": None}, "constant_phi"),
    ({"train_mean_phi": True}, "train_mean_phi"), ({"datasets": [{"manifest_sha256": [1]}]}, None),
    ({"datasets": 5}, None), ({"weights": "x"}, None), ({"preprocessing": "x"}, None),
    ({"model": {"image_size": 100000}}, "image_size")])
def test_eval_scalenet_refuses_a_hand_edited_checkpoint_naming_it(trained, tmp_path, edit, match):
    import shutil

    from metricnet_data.models.io.checkpoint import latest_checkpoint

    data, run = trained
    bad = tmp_path / "run"
    shutil.copytree(run, bad)
    meta_p = latest_checkpoint(bad) / "meta.json"
    meta = json.loads(meta_p.read_text())
    for k, v in edit.items():  # a section edited in place, a value replaced
        if isinstance(v, dict) and isinstance(meta.get(k), dict):
            meta[k].update(v)
        else:
            meta[k] = v
    meta_p.write_text(json.dumps(meta))
    res = CliRunner().invoke(app, ["eval", "scalenet", str(bad), "--data", str(data), "--split", "test",
                                   "--out", str(tmp_path / "o")])
    assert "Traceback" not in res.output and res.exception is None or isinstance(res.exception, SystemExit)
    if match is None:  # a digest of the wrong type is ignored
        assert res.exit_code == 0, res.output
    else:
        # a NaN written into the file is refused by the strict JSON reader, before any key is read
        named = match in res.output or ("NaN" in res.output and "nan" in json.dumps(edit).lower())
        assert res.exit_code != 0 and named and "meta.json" in res.output, res.output
