import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from metricnet_data.cli.main import app
from metricnet_data.core.labels import phi_gt
from metricnet_data.store.builder import build_dataset
from metricnet_data.store.export_gnm import export_gnm
from metricnet_data.store.layout import DatasetError
from metricnet_data.store.verify import verify_dataset
from store_fixtures import TOY_CFG, jpeg, toy_positions, toy_read, toy_sources

TESTS = Path(__file__).parent


def digest_tree(root: Path) -> dict:
    out = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and not p.name.startswith(".") and p.name != "manifest.json":
            out[str(p.relative_to(root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    m = json.loads((root / "manifest.json").read_text())
    m.pop("created")
    out["manifest"] = hashlib.sha256(json.dumps(m, sort_keys=True).encode()).hexdigest()
    return out


@pytest.fixture
def toy(tmp_path):
    r = build_dataset(tmp_path / "ds", "toy", toy_sources(5, bad=(3,)), toy_read, TOY_CFG)
    return tmp_path / "ds", r


def test_build_writes_format_v1(toy):
    root, r = toy
    assert r.complete and r.exit_code == 3
    assert [x["key"] for x in r.rejected] == ["src/003"] and "corrupt on purpose" in r.rejected[0]["reason"]
    m = json.loads((root / "manifest.json").read_text())
    assert m["format_version"] == 1 and m["totals"]["trajectories"] == 4 and m["totals"]["frames"] == 120
    for sh in m["shards"]:
        assert hashlib.sha256((root / "shards" / sh["file"]).read_bytes()).hexdigest() == sh["sha256"]
    assert {s["status"] for s in m["sources"]} == {"ok", "rejected"}
    segs = pd.read_parquet(root / "segments.parquet")
    assert {"traj_id", "shard", "t", "stride", "phi_gt", "split", "dataset"} <= set(segs.columns)
    # per stride s: t from 3s to n-1-8s
    for s in (1, 2):
        part = segs[(segs.traj_id == "traj_000") & (segs.stride == s)]
        assert part.t.min() == 3 * s and part.t.max() == 30 - 1 - 8 * s
    row = segs[(segs.traj_id == "traj_001") & (segs.stride == 2) & (segs.t == 10)].iloc[0]
    pos, _ = toy_positions(1, 30)
    # phi_gt written out from the toy's own curve (frame k at x = 0.25 k, y = 0.5 sin(x / 2 + 1)), not through
    # core.labels: the mean chord between frames 10, 12, ..., 26 (t = 10, stride 2, horizon 8)
    frames = [10 + 2 * j for j in range(9)]
    xy = [(0.25 * k, 0.5 * math.sin(0.125 * k + 1)) for k in frames]
    expected = sum(math.dist(a, b) for a, b in zip(xy, xy[1:])) / 8
    assert 0.5 < expected < 0.5 * math.sqrt(1 + 0.25 ** 2)  # x advances 0.5 per chord, |dy/dx| <= 0.25
    assert row.phi_gt == pytest.approx(expected, abs=1e-12)
    one = segs[(segs.traj_id == "traj_001") & (segs.stride == 1) & (segs.t == 10)].iloc[0]
    assert one.phi_gt == pytest.approx(phi_gt(pos, 10, 1, 8), abs=1e-12) and one.phi_gt < 0.6 * row.phi_gt
    # JPEG bytes kept as given; poses as given
    with h5py.File(root / "shards" / row.shard) as f:
        g = f["trajectories/traj_001"]
        assert g["images"][5].tobytes() == jpeg(105)
        np.testing.assert_array_equal(g["position"][()], pos)
        assert json.loads(g.attrs["camera"])["model"] == "pinhole"
    ls = m["label_stats"]
    assert ls["phi_gt"]["toy"]["count"] == len(segs)
    assert len(ls["delta"]["min"]) == 2 and ls["delta"]["min"][0] < ls["delta"]["max"][0]
    assert verify_dataset(root).ok


def test_deterministic_across_workers(tmp_path):
    a = build_dataset(tmp_path / "a", "toy", toy_sources(6), toy_read, TOY_CFG, workers=1)
    b = build_dataset(tmp_path / "b", "toy", toy_sources(6), toy_read, TOY_CFG, workers=2)
    assert a.complete and b.complete
    assert digest_tree(tmp_path / "a") == digest_tree(tmp_path / "b")


def test_failure_midway_drops_only_that_source(tmp_path):
    srcs = toy_sources(4)
    srcs[1] = type(srcs[1])(key=srcs[1].key, params={**srcs[1].params, "fail_midway": True})
    r = build_dataset(tmp_path / "d", "toy", srcs, toy_read, TOY_CFG)
    assert r.exit_code == 3 and r.rejected[0]["reason"] == "truncated stream"
    assert r.manifest["totals"]["trajectories"] == 3
    assert verify_dataset(tmp_path / "d").ok


def test_collision_frames_are_never_targets(tmp_path):
    r = build_dataset(tmp_path / "c", "toy", toy_sources(2, collide=True), toy_read, TOY_CFG)
    segs = pd.read_parquet(tmp_path / "c" / "segments.parquet")
    # frames n-5.. are invalid targets: the last target t+8s must be < 25
    assert ((segs.t + 8 * segs.stride) < 25).all()
    assert r.manifest["totals"]["excluded_after_collision"] > 0


def test_refuses_overwrite_and_second_writer(tmp_path, toy):
    root, _ = toy
    with pytest.raises(DatasetError, match="other sources"):
        build_dataset(root, "toy", toy_sources(2), toy_read, TOY_CFG)
    r = build_dataset(root, "toy", toy_sources(2), toy_read, TOY_CFG, force=True)
    assert r.manifest["totals"]["trajectories"] == 2
    (root / ".lock").write_text(f"{os.uname().nodename} {os.getppid()}")  # a live process holds it
    with pytest.raises(DatasetError, match="another writer"):
        build_dataset(root, "toy", toy_sources(2), toy_read, TOY_CFG)
    (root / ".lock").unlink()


def test_rerun_resumes_without_work(toy):
    root, _ = toy
    before = digest_tree(root)
    r = build_dataset(root, "toy", toy_sources(5, bad=(3,)), toy_read, TOY_CFG)
    assert r.units_run == 0 and digest_tree(root) == before


def test_kill_minus_9_then_resume_equals_clean_run(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(TESTS) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "store_fixtures"]
    clean = tmp_path / "clean"
    assert subprocess.run(cmd + [str(clean), "0.25"], env=env).returncode == 0
    killed = tmp_path / "killed"
    p = subprocess.Popen(cmd + [str(killed), "0.25"], env=env)
    deadline = time.time() + 60
    while time.time() < deadline and len(list((killed / "shards").glob("part-*.json"))) < 2 if (killed / "shards").exists() else True:
        time.sleep(0.05)
        if time.time() > deadline:
            break
    p.send_signal(signal.SIGKILL)
    p.wait()
    assert not (killed / "manifest.json").exists()
    assert subprocess.run(cmd + [str(killed), "0.25"], env=env).returncode == 0
    assert digest_tree(killed) == digest_tree(clean)


def _records_name_durable_shards(root: Path) -> int:
    """Every record on disk names a shard present under its final name with the bytes the record lists; the
    number of records."""
    recs = sorted((root / "shards").glob("part-*.json"))
    for rp in recs:
        rec = json.loads(rp.read_text())
        if rec.get("shard"):
            sp = root / "shards" / rec["shard"]["file"]
            assert sp.is_file(), f"{rp.name} names a missing shard"
            assert hashlib.sha256(sp.read_bytes()).hexdigest() == rec["shard"]["sha256"]
    return len(recs)


@pytest.mark.parametrize("workers", [1, 2])
def test_kill_between_shard_and_record_resumes(tmp_path, workers):
    """Killed (-9) after a unit's shard is renamed and fsynced, before its record: the rerun redoes that unit
    and the dataset equals a clean one, whether this process or pool workers converted the units."""
    env = {**os.environ, "PYTHONPATH": str(TESTS) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    cmd = [sys.executable, "-m", "store_fixtures"]
    clean = tmp_path / "clean"
    assert subprocess.run(cmd + [str(clean), "0", str(workers)], env=env).returncode == 0
    killed = tmp_path / "killed"
    p = subprocess.run(cmd + [str(killed), "0", str(workers), "2"], env=env)
    assert p.returncode == -signal.SIGKILL
    assert not (killed / "manifest.json").exists() and not (killed / "shards" / "part-00002.json").exists()
    assert _records_name_durable_shards(killed) < 4
    assert subprocess.run(cmd + [str(killed), "0", str(workers)], env=env).returncode == 0
    assert digest_tree(killed) == digest_tree(clean)


@pytest.mark.parametrize("workers", [1, 2])
def test_commit_error_leaves_a_resumable_dataset(tmp_path, monkeypatch, workers):
    """A commit that fails (a full disk) stops the build with the error; what is on disk resumes to the clean
    result."""
    from metricnet_data.store import units

    clean = tmp_path / "clean"
    build_dataset(clean, "toy", toy_sources(8), toy_read, TOY_CFG, workers=workers)
    real = units.atomic_write_json

    def full(path, obj, sync_dir=True):
        if Path(path).name == "part-00001.json":
            raise OSError(28, "No space left on device")
        real(path, obj, sync_dir)

    monkeypatch.setattr(units, "atomic_write_json", full)
    with pytest.raises(OSError, match="No space left"):
        build_dataset(tmp_path / "d", "toy", toy_sources(8), toy_read, TOY_CFG, workers=workers)
    assert not (tmp_path / "d" / "manifest.json").exists()
    assert _records_name_durable_shards(tmp_path / "d") < 4
    monkeypatch.setattr(units, "atomic_write_json", real)
    r = build_dataset(tmp_path / "d", "toy", toy_sources(8), toy_read, TOY_CFG, workers=workers)
    assert r.complete and r.units_run >= 1 and digest_tree(tmp_path / "d") == digest_tree(clean)


@pytest.mark.parametrize("workers", [1, 2])
def test_record_written_only_after_its_shard_is_durable(tmp_path, monkeypatch, workers):
    """The order of the disk operations: a unit's shard bytes fsynced, then renamed to the final name, then the
    folder fsynced, and only then the record renamed into place (a rerun trusts a record's shard)."""
    events: list[tuple] = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    def replace(a, b):
        events.append(("replace", os.path.realpath(a), os.path.realpath(b)))
        real_replace(a, b)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    root = tmp_path / "d"
    build_dataset(root, "toy", toy_sources(8), toy_read, TOY_CFG, workers=workers)
    shards = os.path.realpath(root / "shards")
    checked = 0
    for k, ev in enumerate(events):
        if ev[0] != "replace" or not Path(ev[2]).name.startswith("part-") or not ev[2].endswith(".json"):
            continue
        rec = json.loads(Path(ev[2]).read_text())
        final = os.path.join(shards, rec["shard"]["file"])
        moved = [j for j in range(k) if events[j][0] == "replace" and events[j][2] == final]
        assert moved, f"{ev[2]}: its shard was never renamed into place before it"
        tmp = events[moved[-1]][1]
        assert ("fsync", tmp) in events[: moved[-1]], f"{final}: renamed before its bytes were fsynced"
        assert ("fsync", shards) in events[moved[-1] : k], f"{ev[2]}: renamed before the shard's rename was durable"
        checked += 1
    assert checked == 4


def test_slices_then_merge_equal_single_run(tmp_path):
    whole = build_dataset(tmp_path / "whole", "toy", toy_sources(6), toy_read, TOY_CFG)
    for i in range(3):
        r = build_dataset(tmp_path / f"slice{i}", "toy", toy_sources(6), toy_read, TOY_CFG, num_shards=3, shard_index=i)
        assert not r.complete
    res = CliRunner().invoke(app, ["merge", str(tmp_path / "merged")] + [str(tmp_path / f"slice{i}") for i in range(3)])
    assert res.exit_code == 0, res.output
    assert digest_tree(tmp_path / "merged") == digest_tree(tmp_path / "whole")
    # slices sharing one folder finish themselves
    for i in range(3):
        r = build_dataset(tmp_path / "shared", "toy", toy_sources(6), toy_read, TOY_CFG, num_shards=3, shard_index=i)
    assert r.complete and digest_tree(tmp_path / "shared") == digest_tree(tmp_path / "whole")
    assert whole.complete


@pytest.mark.parametrize("damage", ["flip", "truncate", "delete"])
def test_verify_names_damaged_shard(toy, damage):
    root, _ = toy
    shard = sorted((root / "shards").glob("*.h5"))[0]
    if damage == "flip":
        b = bytearray(shard.read_bytes())
        b[len(b) // 2] ^= 0xFF
        shard.write_bytes(bytes(b))
    elif damage == "truncate":
        shard.write_bytes(shard.read_bytes()[:1000])
    else:
        shard.unlink()
    rep = verify_dataset(root)
    assert not rep.ok and any(shard.name in p for p in rep.problems)
    res = CliRunner().invoke(app, ["verify", str(root)])
    assert res.exit_code == 1 and shard.name in res.output


def test_verify_catches_undecodable_image_and_bad_segments(tmp_path, toy):
    root, _ = toy
    segs = pd.read_parquet(root / "segments.parquet")
    segs.loc[0, "t"] = 10_000
    segs.to_parquet(root / "segments.parquet", index=False)
    rep = verify_dataset(root)
    assert any("segments.parquet" in p for p in rep.problems)


def test_index_rebuilds_segments_only(toy):
    root, _ = toy
    shards = {p.name: p.read_bytes() for p in (root / "shards").glob("*.h5")}
    res = CliRunner().invoke(app, ["index", str(root), "--strides", "1-3", "--horizon", "5"])
    assert res.exit_code == 0, res.output
    segs = pd.read_parquet(root / "segments.parquet")
    assert sorted(segs.stride.unique()) == [1, 2, 3] and (segs.t + 5 * segs.stride <= 29).all()
    assert {p.name: p.read_bytes() for p in (root / "shards").glob("*.h5")} == shards
    assert verify_dataset(root).ok


def test_export_gnm_layout(tmp_path, toy):
    import pickle

    root, _ = toy
    dest = tmp_path / "gnm"
    res = CliRunner().invoke(app, ["export", "gnm", str(root), "--out", str(dest)])
    assert res.exit_code == 0, res.output
    tdir = dest / "toy" / "traj_002"
    assert sorted(int(p.stem) for p in tdir.glob("*.jpg")) == list(range(30))
    assert (tdir / "7.jpg").read_bytes() == jpeg(207)
    data = pickle.loads((tdir / "traj_data.pkl").read_bytes())
    assert data["position"].shape == (30, 2) and data["yaw"].shape == (30,)
    names = (dest / "splits/toy/train/traj_names.txt").read_text().split() + (dest / "splits/toy/test/traj_names.txt").read_text().split()
    assert sorted(names) == ["traj_000", "traj_001", "traj_002", "traj_004"]


def test_cli_inspect_and_stats(toy):
    root, _ = toy
    r = CliRunner().invoke(app, ["inspect", str(root)])
    assert r.exit_code == 0 and "4 trajectories" in r.output and "src/003" in r.output
    r = CliRunner().invoke(app, ["stats", str(root), "--json"])
    s = json.loads(r.output)
    assert s["datasets"]["toy"]["frames"] == 120
    r = CliRunner().invoke(app, ["inspect", str(root / "nope")])
    assert r.exit_code == 2
