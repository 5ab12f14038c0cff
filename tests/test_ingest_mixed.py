"""A folder with one bad file of each kind: the rest converts, each bad file is named, exit status 3."""

from __future__ import annotations

import os

import numpy as np
from typer.testing import CliRunner

from metricnet_data.cli.main import app
from metricnet_data.store.verify import verify_dataset

from fixtures_raw import (BagSpec, read_dataset, truncate, write_gnm_traj, write_malicious_gnm_traj, write_recon,
                          write_ros1_bag, write_ros2_bag)

runner = CliRunner()


def _rejected(out) -> dict:
    d = read_dataset(out)
    return {s["key"]: s["reason"] for s in d["manifest"]["sources"] if s["status"] != "ok"}, d


def test_recon_mixed(tmp_path):
    src = tmp_path / "recon_release"
    write_recon(src / "good_a.hdf5", n=20)
    write_recon(src / "sub" / "good_b.hdf5", n=22)
    write_recon(src / "truncated.hdf5", n=20)
    truncate(src / "truncated.hdf5", 0.4)
    write_recon(src / "bad_frame.hdf5", n=20, bad_frame=7)
    (src / "not_hdf5.hdf5").write_text("hello")
    write_recon(tmp_path / "elsewhere" / "outside.hdf5", n=20)
    os.symlink(tmp_path / "elsewhere" / "outside.hdf5", src / "link_out.hdf5")
    out = tmp_path / "ds"
    r = runner.invoke(app, ["ingest", "recon", str(src), "--out", str(out)])
    assert r.exit_code == 3, r.output
    for name in ("truncated.hdf5", "bad_frame.hdf5", "not_hdf5.hdf5", "link_out.hdf5"):
        assert f"REJECTED {name}" in r.output
    rej, d = _rejected(out)
    assert set(rej) == {"truncated.hdf5", "bad_frame.hdf5", "not_hdf5.hdf5", "link_out.hdf5"}
    assert "frame 7" in rej["bad_frame.hdf5"] and "outside the input root" in rej["link_out.hdf5"]
    assert "HDF5" in rej["truncated.hdf5"] or "truncated" in rej["truncated.hdf5"]
    assert sorted(d["trajs"]) == ["good_a", "sub__good_b"]
    assert verify_dataset(out).ok
    # a rerun resumes: nothing left to convert, same exit status
    r2 = runner.invoke(app, ["ingest", "recon", str(src), "--out", str(out)])
    assert r2.exit_code == 3 and "0 units converted now" in r2.output


def test_bags_mixed(tmp_path):
    src = tmp_path / "scand"
    write_ros1_bag(src / "good.bag", BagSpec())
    write_ros2_bag(src / "good_ros2", BagSpec())
    write_ros1_bag(src / "truncated.bag", BagSpec())
    truncate(src / "truncated.bag", 0.6)
    write_ros1_bag(src / "no_topics.bag", BagSpec(image_topic="/some/other/camera"))
    write_ros1_bag(src / "bad_odom.bag", BagSpec(nan_at_s=(0.0, 10.0)))
    out = tmp_path / "ds"
    r = runner.invoke(app, ["ingest", "scand", str(src), "--out", str(out), "--workers", "2"])
    assert r.exit_code == 3, r.output
    rej, d = _rejected(out)
    assert set(rej) == {"truncated.bag", "no_topics.bag", "bad_odom.bag"}
    for k in rej:
        assert f"REJECTED {k}" in r.output
    assert "/image_raw/compressed" in rej["no_topics.bag"] and "/some/other/camera" in rej["no_topics.bag"]
    assert "odom" in rej["bad_odom.bag"]
    assert sorted(d["trajs"]) == ["good", "good_ros2"]
    np.testing.assert_allclose(d["trajs"]["good"]["position"], d["trajs"]["good_ros2"]["position"], atol=0)
    assert verify_dataset(out).ok


def test_gnm_mixed(tmp_path):
    src = tmp_path / "gnm"
    marker = tmp_path / "pwned"
    write_gnm_traj(src / "good", n=20)
    write_malicious_gnm_traj(src / "evil", marker)
    write_gnm_traj(src / "corrupt_jpg", n=20, bad_frame=4)
    write_gnm_traj(src / "missing_frame", n=20, missing_frame=11)
    write_gnm_traj(src / "truncated_pkl", n=20)
    truncate(src / "truncated_pkl" / "traj_data.pkl", 0.5)
    write_gnm_traj(src / "no_pkl", n=12)
    (src / "no_pkl" / "traj_data.pkl").unlink()
    out = tmp_path / "ds"
    r = runner.invoke(app, ["ingest", "gnm", str(src), "--out", str(out), "--name", "seattle"])
    assert r.exit_code == 3, r.output
    rej, d = _rejected(out)
    assert set(rej) == {"evil", "corrupt_jpg", "missing_frame", "truncated_pkl", "no_pkl"}
    assert "not plain data" in rej["evil"] and not marker.exists()
    assert "4.jpg" in rej["corrupt_jpg"] and "11.jpg" in rej["missing_frame"]
    assert sorted(d["trajs"]) == ["good"]
    assert verify_dataset(out).ok


def test_bad_usage_exit_2(tmp_path):
    r = runner.invoke(app, ["ingest", "recon", str(tmp_path / "nope"), "--out", str(tmp_path / "ds")])
    assert r.exit_code == 2 and "nope" in r.output
    (tmp_path / "empty").mkdir()
    r = runner.invoke(app, ["ingest", "scand", str(tmp_path / "empty"), "--out", str(tmp_path / "ds")])
    assert r.exit_code == 2 and "no sources" in r.output
    r = runner.invoke(app, ["ingest", "gnm", str(tmp_path / "empty"), "--out", str(tmp_path / "ds"), "--name", "x",
                            "--splits", str(tmp_path / "missing")])
    assert r.exit_code == 2


def test_ray_executor_without_ray_is_a_usage_error(tmp_path):
    import importlib.util

    if importlib.util.find_spec("ray") is not None:
        return  # ray installed: the executor itself is the store's (tested there)
    write_recon(tmp_path / "raw" / "a.hdf5", n=14)
    r = runner.invoke(app, ["ingest", "recon", str(tmp_path / "raw"), "--out", str(tmp_path / "ds"), "--executor", "ray"])
    assert r.exit_code == 2 and "ray" in r.output
