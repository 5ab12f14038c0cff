"""MetricNet's auxiliary depth target (`model.aux_depth`): the renderer's depth per image cell, a training-only
loss; the checkpoint still predicts from RGB + waypoints alone."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from metricnet_data.cli.main import app
from metricnet_data.models.preprocess import crop_box
from metricnet_data.store.layout import DatasetError
from store_fixtures import relist_shards
from metricnet_data.training.datasets import MetricNetDataset


def _ok(res):
    assert res.exit_code == 0, res.output
    return res


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    data = tmp_path_factory.mktemp("auxd") / "sim"
    _ok(CliRunner().invoke(app, [
        "synth", "--scenes", "procedural", "--purpose", "scalenet", "--trajectories", "4", "--per-scene", "2",
        "--image-size", "64x48", "--set", "labels.strides=1-2", "--set", "nav.max_geodesic_m=6",
        "--set", "labels.test_fraction=0.5", "--seed", "0", "--workers", "1", "--out", str(data)]))
    return data


def test_depth_cells_are_the_mean_log_range_of_each_cell(synth):
    ds = MetricNetDataset([synth], "all", depth_cells=(3, 4))
    for i in (0, len(ds) // 2, len(ds) - 1):
        k, t, _, _ = ds.segment(i)
        grp = ds._reader(int(ds._traj_root[k])).group(ds._shards[ds._traj_shard[k]], ds.traj_id(k))
        d = grp["depth"][t].astype(np.float64)
        x0, y0, w, h = crop_box(d.shape[1], d.shape[0])
        d = d[y0:y0 + h, x0:x0 + w]
        target, mask = ds.depth_target(k, t)
        mt, mm = ds.depth_target(k, t, mirror=True)
        for r in range(3):
            for c in range(4):
                cell = d[round(r * h / 3):round((r + 1) * h / 3), round(c * w / 4):round((c + 1) * w / 4)]
                ok = cell[cell > 0]
                assert mask[r * 4 + c] == float(ok.size > 0)
                if ok.size:
                    assert target[r * 4 + c] == pytest.approx(np.log(ok).mean(), abs=1e-4)
        # the mirrored frame's cells are the plain cells' columns reversed (the 4-column grid is symmetric here)
        np.testing.assert_allclose(mt.reshape(3, 4), target.reshape(3, 4)[:, ::-1], atol=1e-5)
        assert np.array_equal(mm.reshape(3, 4), mask.reshape(3, 4)[:, ::-1])
        assert mask.sum() > 0 and np.isfinite(target).all()
        s = ds[i]
        assert s["depth_cells"].shape == (12,) and torch.equal(s["depth_mask"], torch.from_numpy(mask))


def _craft(src, dst, make):
    import shutil

    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("features"))
    ds = MetricNetDataset([dst], "all", depth_cells=(3, 4))
    k, t, _, _ = ds.segment(0)
    n = int(ds._traj_len[k])
    with h5py.File(dst / "shards" / ds._shards[ds._traj_shard[k]], "r+") as f:
        g = f["trajectories"][ds.traj_id(k)]
        del g["depth"]
        make(g, n)
    relist_shards(dst)
    return MetricNetDataset([dst], "all", depth_cells=(3, 4)), k, t


@pytest.mark.parametrize("make, reason", [
    (lambda g, n: g.create_dataset("depth", shape=(1, 48, 64), dtype="float16"), "a frame per pose"),
    (lambda g, n: g.create_dataset("depth", shape=(n, 1, 1), dtype="float16"), "smaller than the 4x3 grid"),
    (lambda g, n: g.create_dataset("depth", shape=(n, 48, 0), dtype="float16"), "smaller than the 4x3 grid"),
    (lambda g, n: g.create_group("depth"), "not a dataset"),
    (lambda g, n: g.create_dataset("depth", shape=(n, 48, 64), dtype="int8"), "dtype int8"),
    (lambda g, n: g.create_dataset("depth", shape=(n, 4096, 4096), dtype="float16", chunks=(1, 64, 64)),
     "at most"),
    (lambda g, n: g.create_dataset("depth", shape=(n, 2048, 2048), dtype="float32", chunks=(8, 2048, 2048)),
     "chunks"),  # 128 MB chunks: one frame's read would inflate 8
])
def test_a_crafted_depth_dataset_is_refused_naming_the_file(synth, tmp_path, make, reason):
    ds, k, t = _craft(synth, tmp_path / "bad", make)
    with pytest.raises(DatasetError, match=rf"{ds.traj_id(k)}.*unreadable depth.*{reason}"):
        ds.depth_target(k, t)


def test_a_depth_dataset_declaring_millions_of_frames_reads_only_the_trajectory(synth, tmp_path):
    """10^7 declared frames in a file of a few KB: only the trajectory's own frames are read, a few at a time."""
    ds, k, t = _craft(synth, tmp_path / "big", lambda g, n: g.create_dataset(
        "depth", shape=(10 ** 7, 48, 64), dtype="float32", chunks=(8, 48, 64), fillvalue=2.0))
    target, mask = ds.depth_target(k, t)
    assert mask.all() and np.allclose(target, np.log(2.0))
    assert ds._depth_memo[k][0][0].shape == (int(ds._traj_len[k]), 12)


def test_depth_less_trajectories_are_looked_up_once(synth, tmp_path, monkeypatch):
    ds, k, t = _craft(synth, tmp_path / "none", lambda g, n: None)
    calls = []
    orig = MetricNetDataset._depth_cells_of
    monkeypatch.setattr(MetricNetDataset, "_depth_cells_of", lambda self, k, **kw: calls.append(k) or orig(self, k, **kw))
    for _ in range(3):
        target, mask = ds.depth_target(k, t)
        assert not mask.any()
    assert calls == [k]


def test_training_with_the_depth_target_and_inference_without(synth, tmp_path):
    from metricnet_data.models import load_metricnet

    _ok(CliRunner().invoke(app, ["features", str(synth)]))
    run = tmp_path / "run"
    res = _ok(CliRunner().invoke(app, [
        "train", "scalenet", "--config", "scalenet-cpu", "--data", str(synth), "--out", str(run),
        "--set", "train.epochs=1", "--set", "model.aux_depth=0.5"]))
    assert "depth aux" in res.output
    last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
    assert np.isfinite(last["train_depth_loss"]) and last["train_depth_loss"] > 0
    h = load_metricnet(run)  # strict: the depth head is part of the weights
    assert h.model.depth_head is not None and h.meta["model"]["aux_depth"] == 0.5
    ds = MetricNetDataset([synth], "all", features=None)
    wp = torch.from_numpy(ds.normalised_waypoints(0)[None].astype(np.float32))
    feat = torch.zeros(1, 320, 3, 4)
    phi = h.model(feat, wp)  # RGB features + waypoints only
    assert phi.shape == (1,) and torch.isfinite(phi).all()
    phi2, depth = h.model(feat, wp, return_depth=True)
    assert depth.shape == (1, 12) and torch.equal(phi, phi2)
