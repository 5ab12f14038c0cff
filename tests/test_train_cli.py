"""`metricnet-data train` as a user types it: on a format-v1 dataset, resume without --data, usage errors."""

import json

from typer.testing import CliRunner

from dataset_factory import make_dataset
from metricnet_data.cli.main import app

SMALL = ["--set", "train.epochs=1", "--set", "train.batch_size=16"]


def test_train_scalenet_cli_then_resume_without_data(tmp_path):
    data = make_dataset(tmp_path / "ds", n_traj=3, frames=40, test_fraction=0.0, splits=["train", "train", "test"])
    run = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", "scalenet", "--config", "scalenet-cpu", "--data", str(data), "--out",
                                 str(run), *SMALL])
    assert r.exit_code == 0, r.output
    m = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(m) == 1 and m[0]["test_samples"] > 0 and "mae_m" in m[0]
    assert (run / "predictions.csv").read_text().startswith("phi_true,phi_pred")
    # the run records its datasets: --resume needs no --data, and a finished run stays finished
    r = CliRunner().invoke(app, ["train", "scalenet", "--out", str(run), "--resume"])
    assert r.exit_code == 0, r.output
    assert len((run / "metrics.jsonl").read_text().splitlines()) == 1


def test_train_usage_errors(tmp_path):
    r = CliRunner().invoke(app, ["train", "nomad", "--out", str(tmp_path / "r")])
    assert r.exit_code == 2 and "--data is required" in r.output
    r = CliRunner().invoke(app, ["train", "nomad", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r")])
    assert r.exit_code == 2 and "no such dataset folder" in r.output
    r = CliRunner().invoke(app, ["train", "scalenet", "--out", str(tmp_path / "none"), "--resume"])
    assert r.exit_code == 2 and "nothing to resume" in r.output
