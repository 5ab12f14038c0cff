"""RECON ingest: exact poses, byte-for-byte frames, collision targets, splits, resume, determinism."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from metricnet_data.cli.main import app
from metricnet_data.core.jpeg import jpeg_size
from metricnet_data.sources.jpeg import strip_padding
from metricnet_data.sources.ingest import ingest
from metricnet_data.store.verify import verify_dataset

from fixtures_raw import jpeg, read_dataset, shard_hashes, straight_path, write_recon

runner = CliRunner()


def _segments_expected(n: int, strides, horizon=8, context=4, valid_until: int | None = None) -> dict:
    out = {}
    for s in strides:
        ts = [t for t in range((context - 1) * s, n - horizon * s) if valid_until is None or t + horizon * s < valid_until]
        out[s] = len(ts)
    return out


def test_strip_padding_and_size():
    b = jpeg(3)
    assert strip_padding(b + b"\x00" * 11) == b
    assert strip_padding(b) == b
    assert strip_padding(b"\xff\xd8abc" + b"\x00" * 4) is None
    assert jpeg_size(b) == (64, 48)


def test_recon_exact(tmp_path):
    src = tmp_path / "raw"
    a = write_recon(src / "recon_release" / "jackal_2019-12-19-14-24-48_0_r00.hdf5", n=30, step=0.25, heading=0.3,
                    collision_at=24)
    b = write_recon(src / "jackal_2019-12-20-10-00-00_1_r01.hdf5", n=26, step=0.2, heading=-2.5)
    out = tmp_path / "ds"
    r = runner.invoke(app, ["ingest", "recon", str(src), "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "measured spacing" in r.output and "0.25" in r.output
    rep = verify_dataset(out)
    assert rep.ok, rep.problems
    d = read_dataset(out)
    assert set(d["trajs"]) == {"recon_release__jackal_2019-12-19-14-24-48_0_r00", "jackal_2019-12-20-10-00-00_1_r01"}
    for tid, truth, step, coll in (("recon_release__jackal_2019-12-19-14-24-48_0_r00", a, 0.25, 24),
                                   ("jackal_2019-12-20-10-00-00_1_r01", b, 0.2, None)):
        t = d["trajs"][tid]
        np.testing.assert_array_equal(t["position"], truth["position"])
        np.testing.assert_array_equal(t["yaw"], truth["yaw"])
        assert t["images"] == truth["jpegs"]  # byte for byte
        assert t["attrs"]["dataset"] == "recon" and t["attrs"]["robot"] == "clearpath_jackal"
        assert t["attrs"]["metric_waypoint_spacing_hand"] == 0.25
        assert t["attrs"]["measured_spacing_m"] == pytest.approx(step, abs=1e-9)
        cam = json.loads(t["attrs"]["camera"])
        assert (cam["width"], cam["height"]) == (64, 48)
        assert "jackal_linear_velocity" in t and "collision_any" in t
        n = len(truth["jpegs"])
        ok = t["target_ok"].astype(bool)
        if coll is None:
            assert ok.all()
        else:
            assert ok[:coll].all() and not ok[coll:].any()
        segs = d["segments"][d["segments"]["traj_id"] == tid]
        for s, count in _segments_expected(n, (1, 2), valid_until=coll).items():
            part = segs[segs["stride"] == s]
            assert len(part) == count
            np.testing.assert_allclose(part["phi_gt"].to_numpy(), step * s, rtol=0, atol=1e-12)
    assert d["manifest"]["totals"]["excluded_after_collision"] > 0


def test_recon_splits_nonfinite_and_jumps(tmp_path):
    pos, yaw = straight_path(40, 0.25, 0.0)
    pos[10] = np.nan  # dropped, splits
    pos[25:] += np.array([30.0, 0.0])  # jump between 24 and 25: splits
    write_recon(tmp_path / "raw" / "x.hdf5", position=pos, yaw=yaw)
    res = ingest("recon", tmp_path / "raw", tmp_path / "ds")
    assert res.exit_code == 0
    d = read_dataset(tmp_path / "ds")
    lens = {tid: len(t["position"]) for tid, t in d["trajs"].items()}
    assert lens == {"x_p000": 10, "x_p001": 14, "x_p002": 15}
    np.testing.assert_array_equal(d["trajs"]["x_p002"]["position"], pos[25:])
    assert d["trajs"]["x_p001"]["images"][-1] == jpeg(24)  # the last frame before a split is kept
    notes = json.loads(d["trajs"]["x_p000"]["attrs"]["cleaning"])
    assert notes["dropped_nonfinite_frames"] == 1 and notes["splits_pose_jump"] == 1
    assert verify_dataset(tmp_path / "ds").ok


def test_recon_resume_workers_and_determinism(tmp_path):
    src = tmp_path / "raw"
    for i in range(5):
        write_recon(src / f"t{i}.hdf5", n=20 + i, heading=0.1 * i)
    sets = {"store": {"sources_per_shard": 2}}
    r1 = ingest("recon", src, tmp_path / "a", overrides=sets)
    r2 = ingest("recon", src, tmp_path / "b", overrides=sets, workers=2)
    assert r1.build.units_total == 3 and r1.exit_code == 0 and r2.exit_code == 0
    assert shard_hashes(tmp_path / "a") == shard_hashes(tmp_path / "b")
    assert (tmp_path / "a" / "segments.parquet").read_bytes() == (tmp_path / "b" / "segments.parquet").read_bytes()
    # rerun: nothing to do
    again = ingest("recon", src, tmp_path / "a", overrides=sets)
    assert again.build.units_run == 0 and again.build.complete
    # interrupted run: a unit's record and shard are gone -> only that unit is converted again
    (tmp_path / "a" / "shards" / "part-00001.json").unlink()
    (tmp_path / "a" / "shards" / "part-00001.h5").unlink()
    (tmp_path / "a" / "manifest.json").unlink()
    resumed = ingest("recon", src, tmp_path / "a", overrides=sets)
    assert resumed.build.units_run == 1 and resumed.build.complete
    assert shard_hashes(tmp_path / "a") == shard_hashes(tmp_path / "b")
    assert verify_dataset(tmp_path / "a").ok
    # slices: two shard indices combine into the same dataset
    for i in range(2):
        ingest("recon", src, tmp_path / "c", overrides=sets, num_shards=2, shard_index=i)
    assert shard_hashes(tmp_path / "c") == shard_hashes(tmp_path / "b")


def test_recon_crop_ratio_from_the_command_line_is_a_ratio(tmp_path):
    """YAML 1.1 reads an unquoted 1:1 as the base-60 number 61: `--set images.crop=1:1` must still crop square."""
    write_recon(tmp_path / "raw" / "x.hdf5", n=14)
    out = tmp_path / "ds"
    r = runner.invoke(app, ["ingest", "recon", str(tmp_path / "raw"), "--out", str(out), "--set", "images.crop=1:1"])
    assert r.exit_code == 0, r.output
    t = read_dataset(out)["trajs"]["x"]
    assert all(jpeg_size(b) == (48, 48) for b in t["images"])  # the centre square of the 64x48 frames


def test_recon_crop_resize_reencodes_once(tmp_path):
    write_recon(tmp_path / "raw" / "x.hdf5", n=14)
    out = tmp_path / "ds"
    r = runner.invoke(app, ["ingest", "recon", str(tmp_path / "raw"), "--out", str(out),
                            "--set", "images.crop=1:1", "--set", "images.resize=[24,24]"])
    assert r.exit_code == 0, r.output
    t = read_dataset(out)["trajs"]["x"]
    assert all(jpeg_size(b) == (24, 24) for b in t["images"])
    cam = json.loads(t["attrs"]["camera"])
    assert (cam["width"], cam["height"], cam["source_width"]) == (24, 24, 64)
