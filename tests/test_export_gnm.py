"""`export gnm`: what the ViNT/NoMaD and MetricNet loaders read from it (through our own reader of their layout,
``gnm_reader``), --out / --name / the positional DEST, several datasets in one DEST, --force, links, and the
data_config.yaml fragment appended to their files."""

from __future__ import annotations

import hashlib
import os

import numpy as np
import pandas as pd
import pytest
import yaml
from typer.testing import CliRunner

import gnm_reader as gr
from dataset_factory import make_dataset
from metricnet_data.cli.main import app
from metricnet_data.core.labels import local_waypoints
from metricnet_data.store.shard_reader import open_shard, read_poses

runner = CliRunner()


def _export(*args):
    return runner.invoke(app, ["export", "gnm", *map(str, args)])


def _tree(folder) -> dict:
    """{relative path: sha256} of every file under ``folder`` (links by their target text)."""
    out = {}
    for dirpath, dirs, files in os.walk(folder):
        for f in dirs + files:
            p = os.path.join(dirpath, f)
            rel = os.path.relpath(p, folder)
            if os.path.islink(p):
                out[rel] = "link:" + os.readlink(p)
            elif os.path.isfile(p):
                out[rel] = hashlib.sha256(open(p, "rb").read()).hexdigest()
    return out


def _entries(stdout: str) -> dict:
    """The printed blocks: {"data_config": {...}, "vint": {...}, "metricnet": {...}} parsed as YAML."""
    blocks, key, lines = {}, None, []
    for ln in stdout.splitlines() + ["# end"]:
        if ln.startswith("# "):
            if key is not None:
                blocks[key] = yaml.safe_load("\n".join(lines))
            key = ("data_config" if "data_config.yaml entry" in ln else "vint" if ln.startswith("# ViNT")
                   else "metricnet" if ln.startswith("# MetricNet") else None)
            lines = []
        elif key is not None:
            lines.append(ln)
    return blocks


@pytest.fixture(scope="module")
def two(tmp_path_factory):
    """Two datasets with the same manifest name and the same trajectory names (fixture_000...): what two synth
    runs with one default name used to give."""
    base = tmp_path_factory.mktemp("exp")
    a = make_dataset(base / "a", n_traj=4, frames=[40, 33, 36, 30], strides=(1, 2, 3),
                     splits=["train", "test", "train", "train"])
    b = make_dataset(base / "b", n_traj=2, frames=24, seed=1, strides=(1, 2))
    return a, b


def test_their_loaders_read_our_export(two, tmp_path):
    """Their documented reading steps on our export give our frames, our waypoints and our phi_gt."""
    a, _ = two
    dest = tmp_path / "gnm"
    r = _export(a, "--out", dest, "--split-folders", "vint,metricnet")
    assert r.exit_code == 0, r.output
    printed = _entries(r.stdout)
    spacing = printed["data_config"]["fixture"]["metric_waypoint_spacing"]
    assert yaml.safe_load((dest / "data_config.yaml").read_text())["fixture"]["metric_waypoint_spacing"] == spacing
    vint, mnet = printed["vint"]["fixture"], printed["metricnet"]["fixture"]
    assert set(vint) == {"data_folder", "train", "test", "end_slack", "goals_per_obs", "negative_mining",
                         "waypoint_spacing"} and set(mnet) == {"data_folder", "train", "test", "waypoint_spacing"}
    assert vint["data_folder"] == mnet["data_folder"] == str(dest.resolve() / "fixture")
    assert vint["train"] != mnet["train"]  # one split folder (and so one dataset_fixture.lmdb) per loader
    assert mnet["waypoint_spacing"] == [1, 2, 3] and vint["end_slack"] == 0

    poses = {tp.traj_id: tp for sh in sorted((a / "shards").glob("*.h5")) for tp in read_poses(sh)}
    segs = pd.read_parquet(a / "segments.parquet")
    split = dict(zip(*pd.read_parquet(a / "trajectories.parquet")[["traj_id", "split"]].values.T))
    horizon, context = 8, 4
    steps = []
    for s in ("train", "test"):
        assert gr.traj_names(vint[s]) == gr.traj_names(mnet[s]) == sorted(t for t in poses if split[t] == s)
        for name in gr.traj_names(vint[s]):
            data, tp = gr.traj_data(vint["data_folder"], name), poses[name]
            n = len(data["position"])
            np.testing.assert_array_equal(data["position"], tp.position[:, :2])
            np.testing.assert_array_equal(data["yaw"], tp.yaw)
            with open_shard(a / "shards" / tp.shard) as f:
                images = f["trajectories"][name]["images"]
                for t in range(n):
                    assert gr.frame_path(vint["data_folder"], name, t).read_bytes() == images[t].tobytes()
            assert not gr.frame_path(vint["data_folder"], name, n).exists()
            steps.append(np.linalg.norm(np.diff(data["position"], axis=0), axis=1))
            mine = segs[(segs.traj_id == name)]
            # ViNT / NoMaD: every one of our segments at their frame stride is one of their samples, same waypoints
            for ws in (1, 2):
                samples = dict(gr.vint_samples(n, context - 1, ws, horizon, vint["end_slack"], max_dist_cat=20))
                ours = mine[mine.stride == ws]
                assert len(ours) and set(ours.t) <= set(samples)
                for t in ours.t:
                    wp = gr.vint_waypoints(data, int(t), ws, horizon)
                    np.testing.assert_allclose(wp, local_waypoints(tp.position, tp.yaw, int(t), ws, horizon), atol=1e-12)
                    assert all(0 <= c < n for c in gr.vint_context(int(t), context - 1, ws))
                    if ws != vint["waypoint_spacing"]:
                        continue  # their goal offsets are bounded in frames, not strides: only ws 1 stays inside
                    for off in range(1, samples[int(t)] + 1):
                        g, gpos = gr.vint_goal(data, int(t), off, ws)
                        assert g < n
                        np.testing.assert_allclose(gpos, local_waypoints(tp.position, tp.yaw, int(t), g - int(t), 1)[0],
                                                   atol=1e-12)
            # MetricNet: every one of our segments is a sample it can draw, with our phi_gt
            samples = dict(gr.metricnet_samples(n, horizon, mnet["waypoint_spacing"]))
            for t, stride, phi in mine[["t", "stride", "phi_gt"]].itertuples(index=False):
                assert int(t) in samples and int(stride) in gr.metricnet_strides(mnet["waypoint_spacing"], samples[int(t)])
                assert abs(gr.metricnet_phi(data, int(t), int(stride), horizon) - phi) < 1e-9
    assert spacing == pytest.approx(float(np.mean(np.concatenate(steps))), rel=1e-5)


def test_out_name_and_the_positional_dest(two, tmp_path):
    a, _ = two
    dest = tmp_path / "g"
    r = _export(a, dest)
    assert r.exit_code == 0, r.output
    assert "deprecated" in r.stderr and "--out" in r.stderr and (dest / "fixture" / "fixture_000" / "0.jpg").exists()
    r = _export(a, dest, "--out", dest, "--force")  # both, the same folder: fine
    assert r.exit_code == 0, r.output
    r = _export(a, dest, "--out", tmp_path / "other")
    assert r.exit_code == 2 and "different folders" in r.output and not (tmp_path / "other").exists()
    r = _export(a)
    assert r.exit_code == 2 and "--out" in r.output
    for bad in ("../up", "a/b", "1.5", "true", "null"):
        r = _export(a, "--out", tmp_path / "n", "--name", bad)
        assert r.exit_code == 2 and ("not allowed" in r.output or "YAML" in r.output), (bad, r.output)
    assert not (tmp_path / "n").exists() and not (tmp_path / "up").exists()
    r = _export(a, "--out", tmp_path / "n", "--split-folders", "vint,habitat")
    assert r.exit_code == 2 and "--split-folders" in r.output
    r = _export(a, "--out", tmp_path / "n", "--name", "recon_sim.v2")
    assert r.exit_code == 0, r.output
    assert (tmp_path / "n" / "recon_sim.v2" / "fixture_000" / "traj_data.pkl").is_file()
    assert yaml.safe_load((tmp_path / "n" / "data_config.yaml").read_text()) == {
        "recon_sim.v2": {"metric_waypoint_spacing": _entries(r.stdout)["data_config"]["recon_sim.v2"]["metric_waypoint_spacing"]}}


def test_two_datasets_share_dest_and_force_replaces_only_its_own(two, tmp_path):
    a, b = two
    dest = tmp_path / "g"
    assert _export(a, "--out", dest).exit_code == 0
    before = _tree(dest)
    for extra in ([], ["--force"]):  # b has a's name: refused, with or without --force, and a is untouched
        r = _export(b, "--out", dest, *extra)
        assert r.exit_code == 2 and "another dataset" in r.output and "--name" in r.output, r.output
        assert _tree(dest) == before
    r = _export(b, "--out", dest, "--name", "fixture-b")
    assert r.exit_code == 0, r.output
    assert {p.name for p in (dest / "fixture-b").iterdir()} == {"fixture_000", "fixture_001"}
    assert {p.name for p in (dest / "fixture").iterdir()} == {f"fixture_00{i}" for i in range(4)}
    assert {k: v for k, v in _tree(dest).items() if k.startswith(("fixture/", "splits/fixture/"))} == {
        k: v for k, v in before.items() if k.startswith(("fixture/", "splits/fixture/"))}
    cfg = yaml.safe_load((dest / "data_config.yaml").read_text())
    assert set(cfg) == {"fixture", "fixture-b"}
    assert gr.traj_names(dest / "splits" / "fixture-b" / "train") == ["fixture_000", "fixture_001"]
    # leftovers of an earlier export of a, and the loaders' caches in its split folders and in b's
    (dest / "fixture" / "fixture_000" / "99.jpg").write_bytes(b"old")
    (dest / "fixture" / "gone_traj").mkdir()
    (dest / "fixture" / "gone_traj" / "0.jpg").write_bytes(b"old")
    for d, n in ((dest / "splits" / "fixture" / "train", "fixture"), (dest / "splits" / "fixture-b" / "train", "fixture-b")):
        (d / f"dataset_{n}.lmdb").mkdir()
        (d / f"dataset_{n}.lmdb" / "data.mdb").write_bytes(b"cache")
        (d / "dataset.pkl").write_bytes(b"index")
    b_before = {k: v for k, v in _tree(dest).items() if "fixture-b" in k}
    r = _export(a, "--out", dest)
    assert r.exit_code == 2 and "--force" in r.output
    r = _export(a, "--out", dest, "--force")
    assert r.exit_code == 0, r.output
    assert not (dest / "fixture" / "fixture_000" / "99.jpg").exists() and not (dest / "fixture" / "gone_traj").exists()
    assert not (dest / "splits" / "fixture" / "train" / "dataset_fixture.lmdb").exists()
    assert not (dest / "splits" / "fixture" / "train" / "dataset.pkl").exists()
    assert {k: v for k, v in _tree(dest).items() if "fixture-b" in k} == b_before
    assert set(yaml.safe_load((dest / "data_config.yaml").read_text())) == {"fixture", "fixture-b"}
    # a re-export with per-loader split folders moves a's split lists; b keeps its shared one
    r = _export(a, "--out", dest, "--force", "--split-folders", "metricnet,vint")
    assert r.exit_code == 0, r.output
    assert not (dest / "splits" / "fixture").exists() and (dest / "splits-vint" / "fixture" / "train" / "traj_names.txt").is_file()
    assert (dest / "splits" / "fixture-b" / "train" / "traj_names.txt").is_file()
    assert "warning" not in r.stderr
    # a folder no export wrote is never taken over
    (dest / "mine").mkdir()
    (dest / "mine" / "notes.txt").write_text("keep")
    r = _export(b, "--out", dest, "--name", "mine", "--force")
    assert r.exit_code == 2 and "no export record" in r.output
    assert [p.name for p in (dest / "mine").iterdir()] == ["notes.txt"]


def test_the_shared_split_folder_warning_names_the_lmdb_cache(two, tmp_path):
    a, _ = two
    r = _export(a, "--out", tmp_path / "g")
    assert r.exit_code == 0
    assert "dataset_fixture.lmdb" in r.stderr and "--split-folders vint,metricnet" in r.stderr
    printed = _entries(r.stdout)
    assert printed["vint"]["fixture"]["train"] == printed["metricnet"]["fixture"]["train"]


def test_no_writing_through_links_and_not_into_the_dataset(two, tmp_path):
    a, _ = two
    r = _export(a, "--out", a / "gnm")
    assert r.exit_code == 2 and "inside the dataset" in r.output and not (a / "gnm").exists()
    r = _export(a, "--out", a)
    assert r.exit_code == 2 and "inside the dataset" in r.output
    dest = tmp_path / "g"
    assert _export(a, "--out", dest).exit_code == 0
    victim = tmp_path / "victim.jpg"
    victim.write_bytes(b"precious")
    frame = dest / "fixture" / "fixture_000" / "3.jpg"
    frame.unlink()
    os.link(victim, frame)  # a hard link: writing the frame in place would change the victim
    r = _export(a, "--out", dest, "--force")
    assert r.exit_code == 2 and "hard link" in r.output, r.output
    assert victim.read_bytes() == b"precious"
    frame.unlink()
    frame.symlink_to(victim)
    r = _export(a, "--out", dest, "--force")
    assert r.exit_code == 2 and "symbolic link" in r.output
    assert victim.read_bytes() == b"precious" and frame.is_symlink()
    outside = tmp_path / "outside"
    outside.mkdir()
    (dest / "splits").rename(tmp_path / "old_splits")
    (dest / "splits").symlink_to(outside)  # a linked folder on the way
    r = _export(two[1], "--out", dest, "--name", "other")
    assert r.exit_code == 2 and "symbolic link" in r.output
    assert list(outside.iterdir()) == []


# the ends of their data_config.yaml files: MetricNet's ends without a newline, ViNT's with a comment line
THEIR_TAILS = {
    "metricnet": "action_stats:\n  min: [-2.5, -4]\n  max: [5, 4]\n\nsacson:\n  metric_waypoint_spacing: 0.255",
    "vint": "sacson:\n  metric_waypoint_spacing: 0.255\n\n# add your own dataset params here:\n",
}


def test_data_config_appends_to_their_files(two, tmp_path):
    a, b = two
    dest = tmp_path / "g"
    assert _export(a, "--out", dest).exit_code == 0
    assert _export(b, "--out", dest, "--name", "fixture-b").exit_code == 0
    ours = (dest / "data_config.yaml").read_text()
    assert ours.endswith("\n") and ours.startswith("\n")
    mine = yaml.safe_load(ours)
    for who, tail in THEIR_TAILS.items():
        text = tail + ours + "later_dataset:\n  metric_waypoint_spacing: 1.0\n"  # and theirs may grow after ours
        cfg = yaml.safe_load(text)
        assert cfg["sacson"] == {"metric_waypoint_spacing": 0.255}, who
        assert cfg["later_dataset"] == {"metric_waypoint_spacing": 1.0}
        for n in ("fixture", "fixture-b"):
            assert cfg[n] == mine[n] and set(cfg[n]) == {"metric_waypoint_spacing"}
            assert isinstance(cfg[n]["metric_waypoint_spacing"], float) and cfg[n]["metric_waypoint_spacing"] > 0


def test_an_interrupted_export_is_redone_with_force_and_refusals_leave_nothing(two, tmp_path, monkeypatch):
    from metricnet_data.store import export_gnm as eg

    a, b = two
    dest = tmp_path / "g"
    real, calls = eg._Dest.write, []

    def dies_midway(self, p, data):
        calls.append(p)
        if len(calls) == 50:
            raise KeyboardInterrupt
        real(self, p, data)

    monkeypatch.setattr(eg._Dest, "write", dies_midway)
    with pytest.raises(KeyboardInterrupt):
        eg.export_gnm(a, dest)
    monkeypatch.setattr(eg._Dest, "write", real)
    assert not (dest / "data_config.yaml").exists()
    r = _export(a, "--out", dest)
    assert r.exit_code == 2 and "interrupted" in r.output and "--force" in r.output
    r = _export(b, "--out", dest)  # the interrupted export is a's: b may not take the name
    assert r.exit_code == 2 and "another dataset" in r.output
    r = _export(a, "--out", dest, "--force")
    assert r.exit_code == 0, r.output
    assert len(list((dest / "fixture").glob("*/*.jpg"))) == 40 + 33 + 36 + 30
    # a refused export leaves DEST as it was (no record folder, no lock)
    other = tmp_path / "other"
    (other / "fixture").mkdir(parents=True)
    r = _export(a, "--out", other)
    assert r.exit_code == 2 and "no export record" in r.output
    assert [p.name for p in other.iterdir()] == ["fixture"]
    # the export lock is no way out either
    (dest / ".metricnet-export" / ".lock").symlink_to(tmp_path / "lock_target")
    r = _export(a, "--out", dest, "--force")
    assert r.exit_code == 2 and "symbolic link" in r.output and not (tmp_path / "lock_target").exists()


def test_same_dataset_same_bytes(two, tmp_path):
    a, _ = two
    for d in ("x", "y"):
        assert _export(a, "--out", tmp_path / d, "--split-folders", "vint,metricnet").exit_code == 0
    assert _tree(tmp_path / "x") == _tree(tmp_path / "y")
