"""The README's Python example runs as written, on tiny MetricNet and NoMaD runs trained here."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from metricnet_data.training.recipe import resolve_config
from metricnet_data.training.loop import train
from toy_data import ToyPolicyDataset, ToyScaleDataset
from test_models_policies import TINY_POLICY, TINY_TRAIN

README = Path(__file__).resolve().parents[1] / "README.md"


def _python_blocks() -> list[str]:
    return re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), flags=re.S)


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """runs/nomad and runs/scalenet (tiny, trained for one epoch), obs/0..3.jpg and goal.jpg, as the example reads."""
    root = tmp_path_factory.mktemp("readme")
    cfg = resolve_config("nomad", "nomad-tiny", {"model": TINY_POLICY, "train": TINY_TRAIN})
    train("nomad", [], root / "runs" / "nomad", cfg, datasets=(ToyPolicyDataset(16, 32), ToyPolicyDataset(8, 32, seed=1)),
          say=lambda m: None)
    cfg = resolve_config("scalenet", "scalenet-tiny", {"model": {"image_size": 32, "depth": {"pretrain_image_size": 32}},
                                                      "train": TINY_TRAIN})
    train("scalenet", [], root / "runs" / "scalenet", cfg,
          datasets=(ToyScaleDataset(16, 32), ToyScaleDataset(8, 32, seed=1)), say=lambda m: None)
    rng = np.random.default_rng(0)
    (root / "obs").mkdir()
    for i in range(4):
        cv2.imwrite(str(root / "obs" / f"{i}.jpg"), rng.integers(0, 256, (120, 160, 3), dtype=np.uint8))
    cv2.imwrite(str(root / "goal.jpg"), rng.integers(0, 256, (120, 160, 3), dtype=np.uint8))
    return root


def test_the_readme_has_one_python_example():
    assert len(_python_blocks()) == 1


def test_the_readme_python_example_runs_and_gives_metric_waypoints(workdir, monkeypatch, capsys):
    monkeypatch.chdir(workdir)
    scope: dict = {}
    exec(compile(_python_blocks()[0], str(README), "exec"), scope)  # noqa: S102 - the project's own README
    normalised, phi, waypoints = scope["normalised"], scope["phi"], scope["waypoints"]
    assert normalised.shape == (8, 8, 2) and phi.shape == (8,) and waypoints.shape == (8, 8, 2)
    assert np.all(np.isfinite(waypoints)) and np.all(phi > 0)
    # metric waypoints are the normalised ones at mean step 1, times phi
    path = np.concatenate([np.zeros((8, 1, 2)), waypoints], axis=1)
    mean_step = np.linalg.norm(np.diff(path, axis=1), axis=2).mean(axis=1)
    np.testing.assert_allclose(mean_step, phi, rtol=1e-4)
    assert "phi" in capsys.readouterr().out
