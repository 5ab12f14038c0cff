"""GNM-layout ingest (GoStanford and any GNM dataset): restricted unpickler, traj_names.txt splits."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from typer.testing import CliRunner

from metricnet_data.cli.main import app
from metricnet_data.core.trajectory import SourceError
from metricnet_data.sources.gnm import load_plain_pickle
from metricnet_data.sources.ingest import ingest
from metricnet_data.store.verify import verify_dataset

from fixtures_raw import jpeg, read_dataset, write_gnm_traj, write_malicious_gnm_traj, write_splits

runner = CliRunner()


def test_gostanford_exact_with_splits(tmp_path):
    src = tmp_path / "go_stanford"
    a = write_gnm_traj(src / "no1vc_7_0", n=25, step=0.12, heading=-0.4)
    b = write_gnm_traj(src / "no1vc_7_1", n=21, step=0.1, heading=2.0, yaw_2d=True)
    c = write_gnm_traj(src / "no1vc_8_0", n=15, step=0.12, heading=0.0)
    splits = write_splits(tmp_path / "splits", "gostanford", ["no1vc_7_0", "no1vc_8_0"], ["no1vc_7_1"])
    out = tmp_path / "ds"
    r = runner.invoke(app, ["ingest", "gostanford", str(src), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "hand-typed metric_waypoint_spacing: 0.12" in r.output
    # gnm with --name and --splits
    out2 = tmp_path / "ds2"
    r = runner.invoke(app, ["ingest", "gnm", str(src), "--out", str(out2), "--name", "gostanford",
                            "--splits", str(splits)])
    assert r.exit_code == 0, r.output
    for root in (out, out2):
        assert verify_dataset(root).ok
    d = read_dataset(out2)
    for tid, truth, step in (("no1vc_7_0", a, 0.12), ("no1vc_7_1", b, 0.1), ("no1vc_8_0", c, 0.12)):
        t = d["trajs"][tid]
        np.testing.assert_array_equal(t["position"], truth["position"])
        np.testing.assert_array_equal(t["yaw"], truth["yaw"])
        assert t["images"] == truth["jpegs"]
        segs = d["segments"][d["segments"]["traj_id"] == tid]
        for s in range(1, 6):
            part = segs[segs["stride"] == s]
            assert len(part) == max(0, len(truth["jpegs"]) - 11 * s)
            np.testing.assert_allclose(part["phi_gt"].to_numpy(), step * s, rtol=0, atol=1e-12)
    split_of = d["segments"].groupby("traj_id")["split"].first().to_dict()
    assert split_of == {"no1vc_7_0": "train", "no1vc_7_1": "test", "no1vc_8_0": "train"}
    assert d["trajs"]["no1vc_8_0"]["attrs"]["split"] == "train"
    assert d["manifest"]["config"]["splits"]["listed"] == 3


def test_gnm_name_picks_hand_spacing(tmp_path):
    write_gnm_traj(tmp_path / "cory" / "t0", n=20, step=0.06)
    res = ingest("gnm", tmp_path / "cory", tmp_path / "ds", name="cory_hall")
    assert res.exit_code == 0 and res.hand_spacing_m == 0.06
    assert res.measured_spacing_m == pytest.approx(0.06, abs=1e-12)
    t = read_dataset(tmp_path / "ds")["trajs"]["t0"]
    assert t["attrs"]["dataset"] == "cory_hall" and t["attrs"]["metric_waypoint_spacing_hand"] == 0.06


def test_malicious_pickle_refused_unexecuted(tmp_path):
    marker = tmp_path / "pwned"
    write_malicious_gnm_traj(tmp_path / "raw" / "evil", marker)
    with pytest.raises(SourceError, match="posix.system|os.system|not plain data"):
        load_plain_pickle(tmp_path / "raw" / "evil" / "traj_data.pkl", "evil")
    assert not marker.exists()
    # plain data loads, including NumPy arrays and scalars
    p = tmp_path / "ok.pkl"
    p.write_bytes(pickle.dumps({"position": np.zeros((3, 2)), "yaw": [0.0, 1.0, np.float64(2.0)], "n": 3}))
    assert load_plain_pickle(p, "ok")["n"] == 3
    # an object array is refused too (it would need arbitrary classes)
    p.write_bytes(pickle.dumps({"position": np.array([object()], dtype=object)}))
    with pytest.raises(SourceError):
        load_plain_pickle(p, "obj")


def test_gnm_folder_sources_resume_and_notice_changes(tmp_path):
    src = tmp_path / "gnm"
    for i in range(3):
        write_gnm_traj(src / f"t{i}", n=14)
    sets = {"store": {"sources_per_shard": 1}}
    first = ingest("gnm", src, tmp_path / "ds", name="seattle", overrides=sets)
    assert first.build.units_run == 3
    again = ingest("gnm", src, tmp_path / "ds", name="seattle", overrides=sets)
    assert again.build.units_run == 0 and again.build.complete
    # a changed frame inside one trajectory folder: only that folder's unit is converted again
    (src / "t1" / "5.jpg").write_bytes(jpeg(99) + b"\x00\x00")
    changed = ingest("gnm", src, tmp_path / "ds", name="seattle", overrides=sets)
    assert changed.build.units_run == 1 and changed.exit_code == 3  # the padded JPEG no longer ends with FFD9
    assert verify_dataset(tmp_path / "ds").ok
