"""Bag ingest (SCAND, TartanDrive, SACSoN): ROS1 and ROS2 bags written with rosbags' own writers."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from metricnet_data.cli.main import app
from metricnet_data.sources import bag_io, bag_plan, rosbag
from metricnet_data.sources.ingest import ingest
from metricnet_data.sources.jpeg import FramePolicy
from metricnet_data.core.jpeg import jpeg_size
from metricnet_data.sources.bag_plan import resample
from metricnet_data.store.verify import verify_dataset

from fixtures_raw import (BagSpec, expected_bag_frames, frame_image, image_stamps, jpeg, read_dataset, write_ros1_bag,
                          write_ros2_bag)

runner = CliRunner()
SPEED = float(np.hypot(0.6, 0.2))


def _check_clean(traj: dict, spec: BagSpec, rate: float, copied: bool = True):
    idx, pos, heading = expected_bag_frames(spec, rate)
    assert len(traj["position"]) == len(idx)
    np.testing.assert_allclose(traj["position"], pos, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.angle(np.exp(1j * (traj["yaw"] - heading))), 0.0, atol=1e-9)
    stamps = image_stamps(spec)[idx] + 1_700_000_000
    np.testing.assert_allclose(traj["time"], stamps, rtol=0, atol=1e-6)
    if copied:
        assert traj["images"] == [jpeg(i) for i in idx]
    return idx


def _check_phi(segs, tid: str, n: int, step: float, strides):
    part = segs[segs["traj_id"] == tid]
    for s in strides:
        p = part[part["stride"] == s]
        assert len(p) == max(0, n - 11 * s)
        np.testing.assert_allclose(p["phi_gt"].to_numpy(), step * s, rtol=0, atol=1e-9)


def test_scand_ros1_spot_and_jackal(tmp_path):
    src = tmp_path / "scand"
    spot = write_ros1_bag(src / "A_Spot_Library_Fountain_Tue_Nov_9_35.bag", BagSpec())
    jackal = BagSpec(image_topic="/camera/rgb/image_raw/compressed", odom_topic="/jackal_velocity_controller/odom")
    write_ros1_bag(src / "C_Jackal_Speedway_Fri_Oct_29_12.bag", jackal)
    out = tmp_path / "ds"
    r = runner.invoke(app, ["ingest", "scand", str(src), "--out", str(out), "--workers", "2"])
    assert r.exit_code == 0, r.output
    assert "hand-typed metric_waypoint_spacing: 0.38" in r.output
    assert verify_dataset(out).ok
    d = read_dataset(out)
    for tid, spec in (("A_Spot_Library_Fountain_Tue_Nov_9_35", spot), ("C_Jackal_Speedway_Fri_Oct_29_12", jackal)):
        t = d["trajs"][tid]
        idx = _check_clean(t, spec, 4.0)
        assert t["attrs"]["image_topic"] == spec.image_topic and t["attrs"]["odometry_topic"] == spec.odom_topic
        assert t["attrs"]["rate_hz"] == 4.0
        assert t["attrs"]["robot"] == ("spot" if "Spot" in tid else "clearpath_jackal")
        assert t["attrs"]["measured_spacing_m"] == pytest.approx(SPEED * 0.25, abs=1e-9)
        _check_phi(d["segments"], tid, len(idx), SPEED * 0.25, (1, 2))


@pytest.mark.parametrize("compression", ["lz4", "bz2"])
def test_compressed_ros1_chunks(tmp_path, compression):
    spec = BagSpec(duration_s=4.0)
    write_ros1_bag(tmp_path / "raw" / "c.bag", spec, compression=compression)
    assert ingest("scand", tmp_path / "raw", tmp_path / "ds").exit_code == 0
    _check_clean(read_dataset(tmp_path / "ds")["trajs"]["c"], spec, 4.0)


def test_first_candidate_with_messages_wins(tmp_path):
    """A Spot topic that exists but is empty is skipped for the Jackal topic that has messages."""
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    spec = BagSpec(image_topic="/camera/rgb/image_raw/compressed", odom_topic="/jackal_velocity_controller/odom")
    path = tmp_path / "raw" / "j.bag"
    write_ros1_bag(path, spec)
    # rewrite with an extra empty /image_raw/compressed connection in front
    from rosbags.rosbag1 import Reader

    store = get_typestore(Stores.ROS1_NOETIC)
    path2 = tmp_path / "raw2" / "j.bag"
    path2.parent.mkdir()
    with Reader(path) as rd, Writer(path2) as w:
        w.add_connection("/image_raw/compressed", "sensor_msgs/msg/CompressedImage", typestore=store)
        conns = {c.id: w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest) for c in rd.connections}
        for c, t, raw in rd.messages():
            w.write(conns[c.id], t, raw)
    res = ingest("scand", path2.parent, tmp_path / "ds")
    assert res.exit_code == 0
    t = read_dataset(tmp_path / "ds")["trajs"]["j"]
    assert t["attrs"]["image_topic"] == "/camera/rgb/image_raw/compressed"
    _check_clean(t, spec, 4.0)


@pytest.mark.parametrize("mcap", [False, True])
def test_sacson_ros2(tmp_path, mcap):
    spec = BagSpec(image_topic="/fisheye_image/compressed", odom_topic="/odometry", image_rate=15.0, duration_s=5.0)
    write_ros2_bag(tmp_path / "raw" / "Dec-06-2022-bww8" / "00000001", spec, mcap=mcap)
    res = ingest("sacson", tmp_path / "raw", tmp_path / "ds")
    assert res.exit_code == 0, res.build.rejected
    assert verify_dataset(tmp_path / "ds").ok
    d = read_dataset(tmp_path / "ds")
    t = d["trajs"]["Dec-06-2022-bww8__00000001"]
    idx = _check_clean(t, spec, 3.0)
    _check_phi(d["segments"], "Dec-06-2022-bww8__00000001", len(idx), SPEED / 3.0, (1, 2, 3, 4, 5))
    assert t["attrs"]["environment"] == "indoor"


def test_tartandrive_raw_images_and_yaw_offset(tmp_path):
    spec = BagSpec(image_topic="/multisense/left/image_rect_color", image_type="sensor_msgs/msg/Image",
                   odom_topic="/odometry/filtered_odom", yaw_offset_in_bag=np.pi / 2, encoding="bgr8", step_pad=8)
    write_ros1_bag(tmp_path / "raw" / "20210826_run.bag", spec)
    res = ingest("tartandrive", tmp_path / "raw", tmp_path / "ds")
    assert res.exit_code == 0
    d = read_dataset(tmp_path / "ds")
    t = d["trajs"]["20210826_run"]
    idx = _check_clean(t, spec, 4.0, copied=False)  # yaw checked: the pipeline's pi/2 offset restores the heading
    for b, i in zip(t["images"], idx):  # encoded once from the raw rows (step honoured), at the pipeline's quality
        assert b == cv2.imencode(".jpg", frame_image(i), [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    assert "warning" not in t["attrs"]
    assert t["attrs"]["yaw_offset"] == pytest.approx(np.pi / 2)


def test_wrong_yaw_offset_warns_and_split_policy_rejects_loudly(tmp_path):
    spec = BagSpec(image_topic="/multisense/left/image_rect_color", image_type="sensor_msgs/msg/Image",
                   odom_topic="/odometry/filtered_odom", yaw_offset_in_bag=np.pi / 2, extra_topics=False)
    write_ros1_bag(tmp_path / "raw" / "run.bag", spec)
    res = ingest("tartandrive", tmp_path / "raw", tmp_path / "ds",
                 overrides={"bag": {"yaw_offset": "-pi/2"}, "motion": {"reversals": "keep"}})
    assert res.exit_code == 0
    t = read_dataset(tmp_path / "ds")["trajs"]["run"]
    assert "go backwards" in t["attrs"]["warning"] and "yaw_offset" in t["attrs"]["warning"]
    assert res.warnings and res.warnings[0][0] == "run.bag"
    r = runner.invoke(app, ["ingest", "tartandrive", str(tmp_path / "raw"), "--out", str(tmp_path / "ds2"),
                            "--set", "bag.yaw_offset=-pi/2", "--set", "motion.reversals=split"])
    assert r.exit_code == 3
    assert "REJECTED run.bag" in r.output and "yaw offset" in r.output


@pytest.mark.parametrize("encoding", ["rgb8", "mono8", "bgr8"])
def test_raw_encodings_honour_step(encoding):
    img = frame_image(5)
    if encoding == "rgb8":
        src = img[:, :, ::-1]
    elif encoding == "mono8":
        src = img[:, :, :1]
    else:
        src = img
    ch = src.shape[2]
    step = 64 * ch + 12
    rows = np.full((48, step), 255, np.uint8)
    rows[:, : 64 * ch] = src.reshape(48, -1)

    class Msg:
        height, width, is_bigendian = 48, 64, 0

    m = Msg()
    m.encoding, m.step, m.data = encoding, step, rows.reshape(-1)
    b = rosbag.to_jpeg(m, bag_io.RAW, FramePolicy({"quality": 95}), "frame", "x.bag")
    want = img if encoding != "mono8" else np.ascontiguousarray(img[:, :, 0])
    assert b == cv2.imencode(".jpg", want, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


def test_splits_jump_nan_stamp_reset(tmp_path):
    cases = {
        "jump": BagSpec(duration_s=8.0, jump_at_s=4.0),
        "nan": BagSpec(duration_s=8.0, nan_at_s=(3.5, 4.5)),
        "reset": BagSpec(duration_s=8.0, stamp_reset_at=80),
    }
    for name, spec in cases.items():
        write_ros1_bag(tmp_path / "raw" / f"{name}.bag", spec)
    res = ingest("scand", tmp_path / "raw", tmp_path / "ds")
    assert res.exit_code == 0, res.build.rejected
    d = read_dataset(tmp_path / "ds")
    ids = sorted(d["trajs"])
    for name in cases:
        parts = [i for i in ids if i.startswith(name + "_p")]
        assert len(parts) == 2, (name, ids)
        for tid in parts:
            steps = np.linalg.norm(np.diff(d["trajs"][tid]["position"], axis=0), axis=1)
            np.testing.assert_allclose(steps, SPEED * 0.25, atol=1e-9)  # no jump or gap inside a piece
    assert verify_dataset(tmp_path / "ds").ok


def test_stop_kept_reversal_split_keeps_last_frame(tmp_path):
    stop = write_ros1_bag(tmp_path / "a" / "stop.bag", BagSpec(duration_s=8.0, stop_between=(3.0, 5.0)))
    res = ingest("scand", tmp_path / "a", tmp_path / "ds")
    t = read_dataset(tmp_path / "ds")["trajs"]["stop"]  # stops kept: one trajectory, stationary segments excluded
    idx, pos, _ = expected_bag_frames(stop, 4.0)
    np.testing.assert_allclose(t["position"], pos, atol=1e-9)
    assert len(t["position"]) == len(idx) and res.build.manifest["totals"]["excluded_stationary"] > 0
    spec = BagSpec(duration_s=8.0, reverse_between=(3.05, 5.05))
    write_ros1_bag(tmp_path / "b" / "rev.bag", spec)
    ingest("scand", tmp_path / "b", tmp_path / "ds2", overrides={"motion": {"reversals": "split"}})
    d = read_dataset(tmp_path / "ds2")["trajs"]
    assert sorted(d) == ["rev_p000", "rev_p001"]
    first, second = d["rev_p000"], d["rev_p001"]
    ist = image_stamps(spec)
    # kept images are every 5th (20 Hz -> 4 Hz); the robot reverses from t=3.05 s (image 59) to 5.05 s (image 99).
    # The forward piece ends with the last kept frame before the first backward step (image 60, its last frame
    # is kept) and the next piece starts with the first frame of the first forward step (image 100).
    assert first["images"][-1] == jpeg(60) and abs(first["time"][-1] - 1_700_000_000 - ist[60]) < 1e-6
    assert second["images"][0] == jpeg(100)
    assert len(first["images"]) == 13 and len(second["images"]) == len(range(100, len(ist), 5))
    ingest("scand", tmp_path / "b", tmp_path / "ds3", overrides={"motion": {"reversals": "keep"}})  # one trajectory
    assert sorted(read_dataset(tmp_path / "ds3")["trajs"]) == ["rev"]
    ingest("scand", tmp_path / "b", tmp_path / "ds4")  # split is the bag pipelines' default
    assert sorted(read_dataset(tmp_path / "ds4")["trajs"]) == ["rev_p000", "rev_p001"]


def test_yaw_interpolated_through_pi(tmp_path):
    spec = BagSpec(yaw_rate=1.3, duration_s=5.0)
    write_ros1_bag(tmp_path / "raw" / "turn.bag", spec)  # the fixture turns on the spot: keep its "reversals"
    ingest("scand", tmp_path / "raw", tmp_path / "ds", overrides={"motion": {"reversals": "keep"}})
    t = read_dataset(tmp_path / "ds")["trajs"]["turn"]
    _check_clean(t, spec, 4.0)
    assert np.ptp(t["yaw"]) > 5.0  # it wrapped across +-pi


def test_only_kept_images_deserialised(tmp_path, monkeypatch):
    spec = BagSpec(duration_s=6.0, extra_topics=True)
    write_ros1_bag(tmp_path / "raw" / "a.bag", spec)
    calls = {}
    orig = bag_io.Bag.deserialize

    def counting(self, raw, conn):
        calls[conn.topic] = calls.get(conn.topic, 0) + 1
        return orig(self, raw, conn)

    monkeypatch.setattr(bag_io.Bag, "deserialize", counting)
    ingest("scand", tmp_path / "raw", tmp_path / "ds")
    idx, _, _ = expected_bag_frames(spec, 4.0)
    assert calls[spec.image_topic] == len(idx) + 1  # kept frames, plus the first one read once for its size
    assert len(image_stamps(spec)) > 4 * len(idx)
    assert "/racepak/controls" not in calls and "/cmd" not in calls


def test_receive_time_fallback_and_crop(tmp_path):
    write_ros1_bag(tmp_path / "raw" / "z.bag", BagSpec(zero_stamps=True, extra_topics=False))
    ingest("scand", tmp_path / "raw", tmp_path / "ds",
           overrides={"images": {"crop": "4:3", "resize": [32, 24]}})
    t = read_dataset(tmp_path / "ds")["trajs"]["z"]
    assert t["attrs"]["time_source"].startswith("receive")
    assert all(jpeg_size(b) == (32, 24) for b in t["images"])


@pytest.mark.parametrize("ros2", [False, True])
def test_odometry_fields_match_rosbags(ros2):
    from fixtures_raw import _odom_msg, _store

    st = _store(ros2)
    for frame in ("", "o", "odom", "odom_frame_x"):
        m = _odom_msg(st, 1_700_000_000_123_456_789, np.array([1.5, -2.25]), 0.7, ros2)
        m.header.frame_id, m.child_frame_id = frame, "b" * (7 - len(frame) % 7)
        raw = bytes(st.serialize_cdr(m, m.__msgtype__) if ros2 else st.serialize_ros1(m, m.__msgtype__))
        assert bag_plan.odometry_fields(raw, ros2) == bag_plan.odometry_decoded(
            st.deserialize_cdr(raw, m.__msgtype__) if ros2 else st.deserialize_ros1(raw, m.__msgtype__))


def test_resample_nearest_tick():
    s = np.arange(0, 3.0, 0.05)
    np.testing.assert_array_equal(resample(s, 4.0), np.arange(0, 60, 5))
    s2 = np.array([0.0, 0.5, 1.0])  # slower than the rate: every frame, once
    np.testing.assert_array_equal(resample(s2, 4.0), [0, 1, 2])


def test_plan_pass_inflates_each_compressed_chunk_once(tmp_path, monkeypatch):
    """The index pass reads the odometry and the kept images' stamps together: every bz2 chunk is decompressed once
    (the first kept image, read again for its size, may add one)."""
    from rosbags.rosbag1 import Reader

    from metricnet_data.core import untrusted
    from metricnet_data.sources.bag_io import Bag
    from metricnet_data.sources.bag_plan import BagConfig, plan_bag

    from rosbags.rosbag1 import Writer

    real_init = Writer.__init__

    def small_chunks(self, *a, **k):
        real_init(self, *a, **k)
        self.chunk_threshold = 32 << 10  # many chunks from a short bag

    monkeypatch.setattr(Writer, "__init__", small_chunks)
    spec = BagSpec(duration_s=6.0)
    path = tmp_path / "c.bag"
    write_ros1_bag(path, spec, compression="bz2")
    with Reader(path) as r:
        chunks = len(r.chunks)
    assert chunks >= 3
    seen = []
    real = untrusted.decompress
    monkeypatch.setattr(untrusted, "decompress", lambda data, codec, what, *a, **k:
                        (seen.append(what), real(data, codec, what, *a, **k))[1])
    cfg = {"rate_hz": 4.0, "bag": {"image_topics": [spec.image_topic], "odom_topics": [spec.odom_topic]}}
    with Bag(str(path), "c.bag") as bag:
        plan = plan_bag(bag, cfg, BagConfig.from_cfg(cfg))
    assert len(plan.keep) > 0
    inflated = [w for w in seen if "chunk" in w]
    assert chunks <= len(inflated) <= chunks + 1
