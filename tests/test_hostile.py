"""Hostile and careless input: every case an adversarial review found, each with a test that fails without its guard."""

from __future__ import annotations

import json
import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

from metricnet_data.cli.main import app
from metricnet_data.store.layout import file_sha256
from metricnet_data.core.trajectory import SourceError
from metricnet_data.sources.gnm import load_plain_pickle
from metricnet_data.sources.ingest import ingest
from metricnet_data.store.source_files import Source
from metricnet_data.store.builder import build_dataset
from metricnet_data.store.export_gnm import export_gnm
from metricnet_data.store.layout import DatasetError, FolderLock
from metricnet_data.store.verify import verify_dataset
from metricnet_data.models.io import checkpoint as ckpt

from fixtures_raw import jpeg, write_gnm_traj, write_recon
from store_fixtures import TOY_CFG, toy_read, toy_sources

runner = CliRunner()
TESTS = Path(__file__).parent


def _rejected(out: Path) -> dict:
    recs = [json.loads(p.read_text()) for p in sorted((out / "shards").glob("part-*.json"))]
    return {s["key"]: s["reason"] for r in recs for s in r["sources"] if s["status"] != "ok"}


# ------------------------------------------------------------------------------------------ security, data loss


def test_hdf5_external_storage_and_links_are_refused(tmp_path):
    secret = tmp_path / "secret.bin"
    secret.write_bytes(np.arange(30, dtype=np.float64).tobytes())
    src = tmp_path / "raw"
    write_recon(src / "ext.hdf5", n=30)
    with h5py.File(src / "ext.hdf5", "a") as f:  # an extras key whose bytes come from another file
        del f["jackal/linear_velocity"]
        f.create_dataset("jackal/linear_velocity", shape=(30,), dtype="f8", external=[(str(secret), 0, 240)])
    write_recon(src / "soft.hdf5", n=30)
    with h5py.File(src / "soft.hdf5", "a") as f:
        f["alias"] = h5py.SoftLink("/jackal/yaw")
    write_recon(src / "extlink.hdf5", n=30)
    with h5py.File(src / "extlink.hdf5", "a") as f:
        f["other"] = h5py.ExternalLink(str(secret), "/x")
    write_recon(src / "good.hdf5", n=30)
    out = tmp_path / "ds"
    r = ingest("recon", src, out)
    assert r.exit_code == 3
    rej = _rejected(out)
    assert set(rej) == {"ext.hdf5", "soft.hdf5", "extlink.hdf5"}
    assert "external files" in rej["ext.hdf5"] and "soft link" in rej["soft.hdf5"]
    assert "external link" in rej["extlink.hdf5"]


def test_export_names_never_leave_dest(tmp_path):
    with pytest.raises(ValueError, match="not allowed"):
        ingest("gnm", tmp_path, tmp_path / "x", name="../evil")
    src = tmp_path / "g"
    write_gnm_traj(src / "t0", n=15)
    out = tmp_path / "ds"
    assert ingest("gnm", src, out, name="good").exit_code == 0
    shard = next((out / "shards").glob("*.h5"))
    os.chmod(shard, 0o644)
    with h5py.File(shard, "a") as f:  # a downloaded dataset whose attributes name an absolute path
        for g in f["trajectories"].values():
            g.attrs["dataset"] = str(tmp_path / "outside")
    dest = tmp_path / "dest"
    r = runner.invoke(app, ["export", "gnm", str(out), "--out", str(dest)])
    assert r.exit_code == 2 and "modified" in r.output  # export checks the bytes it exports
    m = json.loads((out / "manifest.json").read_text())  # crafted consistently: the manifest lists the new bytes
    for sh in m["shards"]:
        sh.update(bytes=(out / "shards" / sh["file"]).stat().st_size, sha256=file_sha256(out / "shards" / sh["file"]))
    os.chmod(out / "manifest.json", 0o644)
    (out / "manifest.json").write_text(json.dumps(m))
    r = runner.invoke(app, ["export", "gnm", str(out), "--out", str(dest)])  # the export is named by the manifest
    assert r.exit_code == 0 and (dest / "good").is_dir() and not (tmp_path / "outside").exists(), r.output
    man = json.loads((out / "manifest.json").read_text())
    for crafted in (str(tmp_path / "outside"), "../outside", "1.5"):  # and a manifest naming a path or a non-key
        (out / "manifest.json").write_text(json.dumps({**man, "name": crafted}))
        r = runner.invoke(app, ["export", "gnm", str(out), "--out", str(tmp_path / "dest2")])
        assert r.exit_code == 2 and ("not allowed" in r.output or "YAML" in r.output), r.output
    assert not (tmp_path / "outside").exists() and not (tmp_path / "dest2").exists()


def test_pickle_bombs_are_refused_fast(tmp_path):
    a: list = []
    for _ in range(18):
        a = [a] * 40  # 40^18 nodes through shared references, 1.5 KB on disk
    p = tmp_path / "nest.pkl"
    p.write_bytes(pickle.dumps({"position": a, "yaw": []}, protocol=4))
    with pytest.raises(SourceError, match="memory bomb"):
        load_plain_pickle(p, "k")

    class Alloc:
        def __reduce__(self):
            return (np.ndarray, ((20_000_000, 2),))

    p2 = tmp_path / "alloc.pkl"
    p2.write_bytes(pickle.dumps({"position": Alloc(), "yaw": Alloc()}, protocol=4))
    assert p2.stat().st_size < 200
    with pytest.raises(SourceError, match="memory bomb"):
        load_plain_pickle(p2, "k")
    ok = tmp_path / "ok.pkl"
    ok.write_bytes(pickle.dumps({"position": np.ones((40, 2)), "yaw": np.zeros(40, np.float32)}, protocol=5))
    assert type(load_plain_pickle(ok, "k")["position"]) is np.ndarray


def test_gnm_more_poses_than_frames_is_cheap(tmp_path):
    src = tmp_path / "g"
    write_gnm_traj(src / "t0", n=12, data={"position": np.zeros((200_000, 2)), "yaw": np.zeros(200_000)})
    out = tmp_path / "ds"
    assert ingest("gnm", src, out, name="g").exit_code == 3
    assert "199988 of 200000 frames missing" in _rejected(out)["t0"]


def test_hdf5_declared_shape_bomb(tmp_path):
    src = tmp_path / "raw"
    src.mkdir()
    with h5py.File(src / "bomb.hdf5", "w") as f:  # chunked, never written: tiny file, 10^9 declared rows
        f.create_dataset("images/rgb_left", shape=(10**9,), dtype="S16", chunks=(1024,))
        f.create_dataset("jackal/position", shape=(10**9, 3), dtype="f8", chunks=(1024, 3))
        f.create_dataset("jackal/yaw", shape=(10**9,), dtype="f8", chunks=(1024,))
    write_recon(src / "good.hdf5", n=20)
    out = tmp_path / "ds"
    r = ingest("recon", src, out)
    assert r.exit_code == 3 and "refused before reading" in _rejected(out)["bomb.hdf5"]


def test_fifo_source_and_fifo_frame_are_skipped_and_named(tmp_path):
    src = tmp_path / "raw"
    write_recon(src / "good.hdf5", n=20)
    os.mkfifo(src / "pipe.hdf5")
    out = tmp_path / "ds"
    r = ingest("recon", src, out)
    assert r.exit_code == 3 and "FIFO" in _rejected(out)["pipe.hdf5"]
    g = tmp_path / "g"
    write_gnm_traj(g / "t0", n=12)
    (g / "t0" / "3.jpg").unlink()
    os.mkfifo(g / "t0" / "3.jpg")
    out2 = tmp_path / "ds2"
    assert ingest("gnm", g, out2, name="g").exit_code == 3
    assert "3.jpg" in _rejected(out2)["t0"]


_HOLDER = """
import os, sys, time
from metricnet_data.store.layout import FolderLock
lock = FolderLock(sys.argv[1]).acquire()
if os.fork() == 0:
    time.sleep(60)  # a worker that outlives its killed parent
    os._exit(0)
print("ready", flush=True)
time.sleep(60)
"""


def test_lock_covers_workers_of_a_killed_writer(tmp_path):
    lock = tmp_path / "ds" / ".lock"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS.parent), os.environ.get("PYTHONPATH", "")])}
    p = subprocess.Popen([sys.executable, "-c", _HOLDER, str(lock)], stdout=subprocess.PIPE, env=env,
                         start_new_session=True)
    try:
        assert p.stdout.readline().strip() == b"ready"
        p.send_signal(signal.SIGKILL)
        p.wait()
        with pytest.raises(DatasetError, match="another writer"):  # the orphaned child still holds it
            FolderLock(lock).acquire()
    finally:
        os.killpg(p.pid, signal.SIGKILL)
    deadline = time.time() + 30
    while True:
        try:
            FolderLock(lock).acquire().release()
            break
        except DatasetError:
            assert time.time() < deadline
            time.sleep(0.05)


def _pid_read(src: Source, cfg: dict):
    Path(src.params["pids"]).joinpath(str(os.getpid())).touch()
    time.sleep(float(src.params.get("sleep", 0)))
    if src.params.get("die"):
        os.kill(os.getpid(), signal.SIGKILL)  # what the OOM killer does
    yield from toy_read(src, cfg)


def test_killed_worker_fails_its_unit_only_and_rerun_retries(tmp_path):
    pids = tmp_path / "pids"
    pids.mkdir()
    srcs = [Source(key=f"src/{i:03d}", params={"i": i, "n": 30, "pids": str(pids), "die": i == 2}) for i in range(4)]
    cfg = {**TOY_CFG, "store": {"sources_per_shard": 1}}
    out = tmp_path / "ds"
    r = build_dataset(out, "toy", srcs, _pid_read, cfg, workers=2)
    assert r.exit_code == 3 and not r.complete and r.units_done == 3
    assert "signal 9" in r.rejected[0]["reason"] and r.rejected[0]["key"] == "src/002"
    ok = [Source(key=s.key, params={**s.params, "die": False}) for s in srcs]
    r = build_dataset(out, "toy", ok, _pid_read, cfg, workers=2)
    assert r.complete and r.exit_code == 0 and r.units_run == 1


_KILLED_MAIN = """
import sys
sys.path.insert(0, sys.argv[3])
from pathlib import Path
from metricnet_data.store.builder import Source, build_dataset
from store_fixtures import TOY_CFG
from test_hostile import _pid_read
srcs = [Source(key=f"s/{i}", params={"i": i, "n": 30, "pids": sys.argv[2], "sleep": 30}) for i in range(4)]
build_dataset(sys.argv[1], "toy", srcs, _pid_read, {**TOY_CFG, "store": {"sources_per_shard": 1}}, workers=2)
"""


def test_workers_die_with_their_parent(tmp_path):
    pids = tmp_path / "pids"
    pids.mkdir()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS.parent), os.environ.get("PYTHONPATH", "")])}
    p = subprocess.Popen([sys.executable, "-c", _KILLED_MAIN, str(tmp_path / "ds"), str(pids), str(TESTS)], env=env)
    deadline = time.time() + 60
    while len(list(pids.iterdir())) < 2:
        assert time.time() < deadline, "workers never started"
        time.sleep(0.05)
    workers = [int(x.name) for x in pids.iterdir()]
    p.send_signal(signal.SIGKILL)
    p.wait()

    def alive(pid):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        # a zombie not yet reaped counts as gone
        try:
            return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
        except OSError:
            return False

    deadline = time.time() + 20
    while any(alive(w) for w in workers):
        if time.time() > deadline:
            for w in workers:
                try:
                    os.kill(w, signal.SIGKILL)
                except ProcessLookupError:
                    pass
            pytest.fail("pool workers outlived their killed parent")
        time.sleep(0.05)


def test_train_refuses_a_second_writer(tmp_path):
    from metricnet_data.training.loop import train

    run = tmp_path / "run"
    run.mkdir()
    (run / ".lock").write_text(f"{os.uname().nodename} {os.getppid()}")  # a live writer holds it
    with pytest.raises(DatasetError, match="another writer"):
        train("scalenet", [str(tmp_path / "nodata")], run, {"train": {}})


def test_out_inside_src_or_equal_to_it_is_refused(tmp_path):
    src = tmp_path / "raw"
    write_recon(src / "a.hdf5", n=20)
    for out in (src / "ds", src):
        for force in (False, True):
            with pytest.raises(ValueError, match="inside the source"):
                ingest("recon", src, out, force=force)
        assert not (src / "ds").exists() and not (src / "manifest.json").exists()
    with pytest.raises(ValueError, match="holds the source"):
        ingest("recon", src, tmp_path, force=True)
    assert (src / "a.hdf5").is_file()


def test_undecodable_frame_is_rejected_at_ingest(tmp_path):
    src = tmp_path / "raw"
    write_recon(src / "a.hdf5", n=20)
    with h5py.File(src / "a.hdf5", "a") as f:
        rows = f["images/rgb_left"][()]
        b = bytearray(rows[5].rstrip(b"\0"))
        b[len(b) // 2: -4] = b"\x55" * (len(b) // 2 - 4)  # markers intact, body garbage
        rows[5] = bytes(b)
        del f["images/rgb_left"]
        f.create_dataset("images/rgb_left", data=rows)
    out = tmp_path / "ds"
    r = ingest("recon", src, out)
    assert r.exit_code == 3 and "frame 5" in _rejected(out)["a.hdf5"]


def test_train_checks_index_hashes(tmp_path):
    from dataset_factory import make_dataset
    from metricnet_data.training.datasets import MetricNetDataset

    ds = make_dataset(tmp_path / "ds", n_traj=2, frames=30)
    segs = pd.read_parquet(ds / "segments.parquet")
    segs["phi_gt"] *= 10
    segs.to_parquet(ds / "segments.parquet", index=False)
    with pytest.raises(DatasetError, match="sha256 differs"):
        MetricNetDataset([str(ds)])


# ----------------------------------------------------------------------------------------- errors, not tracebacks


def test_symlink_loop_is_skipped_and_named(tmp_path):
    src = tmp_path / "raw"
    write_recon(src / "a.hdf5", n=20)
    os.symlink(src / "loop.hdf5", src / "loop.hdf5")
    out = tmp_path / "ds"
    r = ingest("recon", src, out)
    assert r.exit_code == 3 and "loop" in _rejected(out)["loop.hdf5"]


def test_builtin_pipeline_wins_over_a_folder_of_that_name(tmp_path, monkeypatch):
    from metricnet_data.config import load_pipeline

    monkeypatch.chdir(tmp_path)
    (tmp_path / "recon").mkdir()
    assert load_pipeline("recon")["dataset"] == "recon"


def test_verify_lists_damaged_metadata(tmp_path):
    src = tmp_path / "raw"
    write_recon(src / "a.hdf5", n=20)
    out = tmp_path / "ds"
    ingest("recon", src, out)
    shard = next((out / "shards").glob("*.h5"))
    data = bytearray(shard.read_bytes())
    raised = 0
    for k, pos in enumerate(range(0, 4096, 47)):  # bit flips over the metadata at the start of the file
        flipped = bytearray(data)
        flipped[pos] ^= 1 << (k % 8)
        os.chmod(shard, 0o644)
        shard.write_bytes(bytes(flipped))
        rep = verify_dataset(out, decode_images=False)  # must never raise
        raised += not rep.ok
    shard.write_bytes(bytes(data))
    assert raised > 0
    assert "no such folder" in verify_dataset(tmp_path / "nope").problems[0]
    (out / "shards" / "part-00099.h5").write_bytes(b"x")
    assert any("does not list" in p for p in verify_dataset(out, decode_images=False).problems)


@pytest.mark.parametrize("text", [b"[]", b'{"format_version": 1, "shards": [{"sha256": "x"}]}', b"\xff\xfe{}"])
def test_hand_edited_manifest(tmp_path, text):
    src = tmp_path / "raw"
    write_recon(src / "a.hdf5", n=20)
    out = tmp_path / "ds"
    ingest("recon", src, out)
    (out / "manifest.json").write_bytes(text)
    r = runner.invoke(app, ["verify", str(out)])
    assert r.exit_code == 1 and "manifest.json" in r.output and r.exception is None or isinstance(r.exception,
                                                                                                  SystemExit)


def test_out_is_a_file_and_bad_values_are_usage_errors(tmp_path):
    src = tmp_path / "raw"
    write_recon(src / "a.hdf5", n=20)
    f = tmp_path / "file"
    f.write_text("x")
    r = runner.invoke(app, ["ingest", "recon", str(src), "--out", str(f)])
    assert r.exit_code == 2 and "existing file" in r.output
    for bad in ("rate_hz=fast", "images.crop=banana", "images.crop=243", "images.crop=0:3", "images.crop=0",
                "images.crop=1" + "0" * 400, "images.resize=[1,", "motion.max_step_m=-1", "labels.horizon=0"):
        out = tmp_path / bad.split("=")[0]
        r = runner.invoke(app, ["ingest", "recon", str(src), "--out", str(out), "--set", bad])
        assert r.exit_code == 2, (bad, r.output)
        assert bad.split("=")[0] in r.output and not out.exists()
    r = runner.invoke(app, ["ingest", "recon", str(src), "--out", str(tmp_path / "o"), "--set", "motion.max_stpe_m=1"])
    assert r.exit_code == 2 and "did you mean 'motion.max_step_m'" in r.output
    r = runner.invoke(app, ["ingest", "recon", str(src), "--out", str(tmp_path / "o"), "--num-shards", "0"])
    assert r.exit_code == 2 and "--num-shards must be at least 1" in r.output


def test_train_bad_keys_and_values(tmp_path):
    from dataset_factory import make_dataset

    ds = make_dataset(tmp_path / "ds", n_traj=2, frames=30)
    base = ["train", "scalenet", "--config", "scalenet-cpu", "--data", str(ds), "--out", str(tmp_path / "r")]
    r = runner.invoke(app, base + ["--set", "train.epochz=1"])
    assert r.exit_code == 2 and "did you mean 'train.epochs'" in r.output
    for bad in ("train.batch_size=0", "train.epochs=0"):
        r = runner.invoke(app, base + ["--set", bad])
        assert r.exit_code == 2 and "at least 1" in r.output, r.output


def _fake_checkpoint(run: Path) -> Path:
    from safetensors.torch import save_file

    folder = run / "checkpoints" / "step-00000001"
    folder.mkdir(parents=True)
    save_file({"w": torch.zeros(2)}, str(folder / "model.safetensors"))
    (folder / "meta.json").write_text(json.dumps({"kind": "scalenet", "model": {"n": 2}}))
    (run / "last").write_text("checkpoints/step-00000001\n")
    return folder


def test_crafted_checkpoints(tmp_path, monkeypatch):
    from metricnet_data.models.io import handles

    run = tmp_path / "run"
    folder = _fake_checkpoint(run)
    (folder / "state.pt").write_bytes(b"")
    with pytest.raises(ckpt.CheckpointError, match="not a valid checkpoint"):
        ckpt.read_state(folder)

    class Evil:
        def __reduce__(self):
            return (os.system, ("true",))

    (folder / "state.pt").write_bytes(pickle.dumps({"x": Evil()}))
    with pytest.raises(ckpt.CheckpointError, match="not a valid checkpoint") as e:
        ckpt.read_state(folder)
    assert "weights_only" not in str(e.value)
    (run / "last").write_text(str(tmp_path / "elsewhere") + "\n")
    with pytest.raises(ckpt.CheckpointError, match="outside"):
        ckpt.latest_checkpoint(run)
    (run / "last").write_text("checkpoints/step-00000001\n")
    # meta.json claims a huge model: refused from the file's header before anything is allocated
    from metricnet_data.models.kinds import MetricNetKind

    monkeypatch.setattr(MetricNetKind, "build", lambda self, model, stats=None: torch.nn.Linear(model["n"], 1, bias=False))
    (folder / "meta.json").write_text(json.dumps({"kind": "scalenet", "model": {"n": 10**12}}))
    with pytest.raises(ckpt.CheckpointError, match="does not match"):
        handles.load_metricnet(run)
    (folder / "model.safetensors").write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00garbage!")
    with pytest.raises(ckpt.CheckpointError, match="not a valid safetensors"):
        handles.load_metricnet(run)


def test_dataloader_worker_traceback_is_cut():
    from metricnet_data.cli.common import clean_message

    text = ("Caught DatasetError in DataLoader worker process 0.\nOriginal Traceback (most recent call last):\n"
            '  File "x.py", line 1, in f\n    g()\nmetricnet_data.store.layout.DatasetError: shard part-00000.h5 bad')
    assert clean_message(text) == "shard part-00000.h5 bad"


def test_damaged_shard_read_names_everything(tmp_path):
    from dataset_factory import make_dataset
    from metricnet_data.store.shard_reader import ShardReader

    ds = make_dataset(tmp_path / "ds", n_traj=2, frames=30)
    shard = sorted((ds / "shards").glob("*.h5"))[0]
    os.chmod(shard, 0o644)
    with h5py.File(shard, "a") as f:
        tid = sorted(f["trajectories"])[0]
        f["trajectories"][tid]["images"][3] = np.frombuffer(b"\xff\xd8broken", np.uint8)
    with pytest.raises(DatasetError) as e:
        ShardReader(ds).jpegs(shard.name, tid, [2, 3])
    assert shard.name in str(e.value) and tid in str(e.value) and "frame 3" in str(e.value)


def test_leftover_tmp_shards_are_removed(tmp_path):
    out = tmp_path / "ds"
    build_dataset(out, "toy", toy_sources(2), toy_read, TOY_CFG)
    junk = out / "shards" / ".part-00000.h5.99999999.tmp"
    junk.write_bytes(b"half")
    r = build_dataset(out, "toy", toy_sources(2), toy_read, TOY_CFG)  # a resume, not --force
    assert r.complete and not junk.exists()


def test_raw_exception_text_is_not_the_reason(tmp_path):
    def bad_read(src, cfg):
        raise KeyError("Unable to synchronously open object (component not found)")
        yield

    r = build_dataset(tmp_path / "ds", "toy", toy_sources(1), bad_read, TOY_CFG)
    reason = r.rejected[0]["reason"]
    assert not reason.startswith("KeyError") and "damaged or unsupported" in reason


def test_gnm_mixed_sizes_extra_images_and_unmatched_splits(tmp_path):
    import cv2

    src = tmp_path / "g"
    write_gnm_traj(src / "t0", n=15)
    (src / "t0" / "4.jpg").write_bytes(cv2.imencode(".jpg", np.zeros((30, 40, 3), np.uint8))[1].tobytes())
    (src / "t0" / "15.jpg").write_bytes(jpeg(15))
    (src / "t0" / "16.jpg").write_bytes(jpeg(16))
    splits = tmp_path / "splits" / "g"
    for s, names in (("train", ["t0"]), ("test", ["nosuch"])):
        (splits / s).mkdir(parents=True)
        (splits / s / "traj_names.txt").write_text("\n".join(names) + "\n")
    out = tmp_path / "ds"
    r = runner.invoke(app, ["ingest", "gnm", str(src), "--out", str(out), "--name", "g", "--splits",
                            str(tmp_path / "splits")])
    assert r.exit_code == 0, r.output
    assert "differ in size" in r.output and "2 more images than poses" in r.output
    assert "nosuch" in r.output


# ------------------------------------------------------------------------------------------ export semantics


def test_export_cuts_at_collision_force_cleans_and_writes_data_config(tmp_path):
    src = tmp_path / "raw"
    write_recon(src / "a.hdf5", n=30, collision_at=20)
    write_recon(src / "b.hdf5", n=25)
    out = tmp_path / "ds"
    assert ingest("recon", src, out).exit_code == 0
    dest = tmp_path / "dest"
    r = export_gnm(out, dest)
    assert len(list((dest / "recon" / "a").glob("*.jpg"))) == 20
    assert "metric_waypoint_spacing: 0.25" in (dest / "data_config.yaml").read_text()
    assert r["cut_at_collision"] == 1
    # an earlier, longer export of another trajectory set: --force leaves nothing stale
    (dest / "recon" / "a" / "25.jpg").write_bytes(b"old")
    (dest / "recon" / "old_traj").mkdir()
    (dest / "recon" / "old_traj" / "0.jpg").write_bytes(b"old")
    (dest / "recon" / "old_traj" / "traj_data.pkl").write_bytes(b"old")
    export_gnm(out, dest, force=True)
    assert not (dest / "recon" / "a" / "25.jpg").exists() and not (dest / "recon" / "old_traj").exists()


def test_recon_names_do_not_depend_on_the_folder_passed(tmp_path):
    rel = tmp_path / "parent" / "recon_release"
    write_recon(rel / "jackal_1.hdf5", n=20)
    a, b = tmp_path / "a", tmp_path / "b"
    ingest("recon", tmp_path / "parent", a)
    ingest("recon", rel, b)
    ta = pd.read_parquet(a / "trajectories.parquet")
    tb = pd.read_parquet(b / "trajectories.parquet")
    assert list(ta["traj_id"]) == list(tb["traj_id"]) and list(ta["split"]) == list(tb["split"])


def test_bag_pipelines_split_reversals_by_default():
    from metricnet_data.config import load_pipeline

    for name in ("scand", "tartandrive", "sacson"):
        assert load_pipeline(name)["motion"]["reversals"] == "split"


@pytest.mark.parametrize("entry, reason", [
    ({"layer": "block99"}, "feature layer"),
    ({"preprocessing": ["decode", "crop"]}, "preprocessing"),
    ({"input_size": ["wide", "tall"]}, "whole numbers"),
    ({"input_size": [100000, 75000]}, "input size 100000x75000"),  # would size every frame at 90 GB
    ({"input_size": [128]}, "input size"),
    ({"dtype": "object"}, "dtype"),
    ({"encoder": "evil"}, "feature encoder"),
    ({"input_size": [64, 64]}, "4:3"),
    ({"input_size": [2048, 1536]}, "at most 1024"),
    ({"input_size": [True, 96]}, "whole numbers"),
    ({"input_size": 7}, "whole numbers"),
    ({"layer": ["trunk"]}, "feature layer"),
    ({"weights_sha256": 7}, "sha256"),
    ({"weights_sha256": None}, "sha256"),
])
def test_crafted_checkpoint_feature_entry(entry, reason):
    """A checkpoint's meta.json 'features' entry sizes and builds the frame encoder of every eval step: a crafted
    one is refused before anything is built or allocated, with the checkpoint named."""
    from metricnet_data.models.io import handles
    from metricnet_data.models.encoders.frame_encoder import FeatureSpec

    spec = dict(FeatureSpec(weights_sha256="0" * 64).to_dict(), **entry)
    with pytest.raises(ValueError, match=reason) as e:
        handles._feature_frames({"features": spec}, "runs/x/checkpoints/step-00000001")
    assert "runs/x/checkpoints/step-00000001" in str(e.value) and "damaged" in str(e.value)


@pytest.mark.parametrize("edit, reason", [
    (lambda m: m["features"].update(layer="stride16"), "disagree|model.features"),
    (lambda m: m["model"]["features"].update(input_size=[256, 192]), "model.features"),
    (lambda m: m["model"]["features"].update(input_size=[100000, 75000]), "at most 1024"),
    (lambda m: m.pop("features"), "without"),
])
def test_checkpoint_feature_entries_must_agree(tmp_path, edit, reason):
    """The model section's features block sizes the model, the features spec builds the encoder: a checkpoint whose
    two entries disagree, or whose block is crafted, is refused naming meta.json before anything is built."""
    from metricnet_data.models.io import handles
    from metricnet_data.models.encoders.frame_encoder import FeatureSpec

    run = tmp_path / "run"
    folder = _fake_checkpoint(run)
    spec = FeatureSpec(weights_sha256="0" * 64).to_dict()
    meta = {"kind": "scalenet", "model": {"features": {"encoder": "lite0", "input_size": [128, 96]}},
            "features": spec}
    edit(meta)
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ckpt.CheckpointError, match=reason) as e:
        handles.load_metricnet(run)
    assert "meta.json" in str(e.value)


def test_set_keeps_ratios_as_text_and_a_yaml_base60_crop_is_refused():
    from metricnet_data.cli.common import parse_sets
    from metricnet_data.sources.jpeg import parse_aspect

    assert parse_sets(["images.crop=4:3", "a.b=1e-3", "c=[1,2]"]) == {"images": {"crop": "4:3"}, "a": {"b": 1e-3},
                                                                       "c": [1, 2]}
    assert parse_aspect("4:3") == 4 / 3 and parse_aspect(1.5) == 1.5 and parse_aspect(None) is None
    with pytest.raises(ValueError, match="in quotes"):
        parse_aspect(243)  # what an unquoted `crop: 4:3` in a YAML file loads as
    for bad in ("4:0", "a:b", "4:3:2", "-4:3", "0:5.0", "inf:1", True, 0, 0.0, 10 ** 400, [4, 3]):
        with pytest.raises(ValueError, match="images.crop"):
            parse_aspect(bad)
    assert parse_aspect(False) is None and parse_aspect(" none ") is None  # YAML's `no` / `off`: no crop
    # signed and decimal ratios stay text too, so they are judged as ratios, not as YAML's base-60 numbers
    assert parse_sets(["x=1:1.5", "y=-4:3", "z=1-5"]) == {"x": "1:1.5", "y": "-4:3", "z": "1-5"}
    assert parse_aspect("1:1.5") == pytest.approx(2 / 3)


def test_huge_numbers_in_a_pipeline_or_set_are_usage_errors(tmp_path):
    src = tmp_path / "raw"
    write_recon(src / "a.hdf5", n=20)
    big = "1" + "0" * 400  # too large for a float: int -> float conversions raise OverflowError
    pipe = tmp_path / "p.yaml"
    pipe.write_text(f"images:\n  quality: {big}\n")
    r = runner.invoke(app, ["ingest", "recon", str(src), "--out", str(tmp_path / "o1"), "--pipeline", str(pipe)])
    assert r.exit_code == 2 and "images.quality" in r.output and not isinstance(r.exception, OverflowError)
    r = runner.invoke(app, ["ingest", "recon", str(src), "--out", str(tmp_path / "o2"), "--set", f"labels.horizon={big}"])
    assert r.exit_code == 2 and "labels.horizon" in r.output and "too large" in r.output
    deep = tmp_path / "deep.yaml"  # PyYAML composes recursively: this used to be a RecursionError traceback
    deep.write_text("images:\n  resize: " + "[" * 5000 + "]" * 5000 + "\n")
    r = runner.invoke(app, ["ingest", "recon", str(src), "--out", str(tmp_path / "o3"), "--pipeline", str(deep)])
    assert r.exit_code == 2 and "deep.yaml" in r.output and "nested too deeply" in r.output
    r = runner.invoke(app, ["ingest", "recon", str(src), "--out", str(tmp_path / "o4"), "--set", "images=1",
                            "--set", "images.crop=4:3"])
    assert r.exit_code == 2 and "images.crop" in r.output and "cannot have keys" in r.output
    pipe.write_text("images:\n  crop: 4:3\n")  # unquoted: YAML 1.1 would read 243; the config loader reads "4:3"
    r = runner.invoke(app, ["ingest", "recon", str(src), "--out", str(tmp_path / "o5"), "--pipeline", str(pipe)])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "o5" / "manifest.json").read_text())["config"]["images"]["crop"] == "4:3"


@pytest.fixture(scope="module")
def two_episodes(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench2") / "bench"
    res = CliRunner().invoke(app, ["synth", "--scenes", "procedural", "--purpose", "benchmark", "--trajectories", "2",
                                   "--per-scene", "1", "--image-size", "64x48", "--seed", "3", "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out


def _tampered(src: Path, dst: Path, edit) -> Path:
    import shutil

    shutil.copytree(src, dst)
    shard = sorted((dst / "shards").glob("part-*.h5"))[0]
    with h5py.File(shard, "r+") as f:
        g = next(iter(f["trajectories"].values()))
        edit(f, g, {k: json.loads(g.attrs[k]) for k in ("episode", "scene", "camera")})
    return dst


def _set(g, key, value):
    g.attrs[key] = value if isinstance(value, str) else json.dumps(value)


CRAFTED_EPISODES = {
    # a scene file outside the dataset (no --scene-dir): never read
    "mesh_outside": (lambda f, g, a: _set(g, "scene", {"kind": "mesh", "path": "/etc/hostname"}), "--scene-dir"),
    "mesh_relative": (lambda f, g, a: _set(g, "scene", "../../../../etc/passwd"), "--scene-dir"),
    # parameters that would build millions of objects (a hang) or allocate gigabytes
    "furniture": (lambda f, g, a: _set(g, "scene", dict(a["scene"], params=dict(a["scene"]["params"],
                                                                               furniture_per_room=[10**9, 10**9]))),
                  "furniture_per_room"),
    "tiles": (lambda f, g, a: _set(g, "scene", dict(a["scene"], params=dict(a["scene"]["params"], tile_m=[1e-4, 1e-4]))),
              "tile_m"),
    "grid": (lambda f, g, a: _set(g, "episode", dict(a["episode"], nav=dict(a["episode"]["nav"], cell_m=1e-3))),
             "nav.cell_m"),
    "camera": (lambda f, g, a: _set(g, "camera", dict(a["camera"], width=10**6)), "at most 8192"),
    "camera_nan": (lambda f, g, a: _set(g, "camera", dict(a["camera"], xi=float("nan"))), "finite"),
    # malformed values: named, not a traceback
    "start": (lambda f, g, a: _set(g, "start", '{"x": 1}'), "needs x and y"),
    "nested": (lambda f, g, a: _set(g, "scene", "[" * 100000 + "]" * 100000), "nested too deeply"),
    "seed": (lambda f, g, a: _set(g, "scene", {k: v for k, v in a["scene"].items() if k != "seed"}), "seed"),
    "floor": (lambda f, g, a: g.attrs.__setitem__("floor_z", np.nan), "floor_z"),
    "no_images": (lambda f, g, a: g.__delitem__("images"), "'images'"),
    # data stored outside the shard: the whole shard is refused, nothing read from it
    "external": (lambda f, g, a: (g.__delitem__("yaw"), g.create_dataset("yaw", shape=(len(g["position"]),),
                                                                           dtype="f8", external=[("/etc/passwd", 0, 10**6)])),
                 "external files"),
}


@pytest.mark.parametrize("case", sorted(CRAFTED_EPISODES))
def test_crafted_benchmark_episodes_are_rejected_by_name(two_episodes, tmp_path, case):
    """A crafted episode is refused naming its shard, the episode and why; the other episode is still evaluated
    (exit 3), nothing outside the dataset is read, and no traceback reaches the user."""
    edit, why = CRAFTED_EPISODES[case]
    bad = _tampered(two_episodes, tmp_path / "bad", edit)
    out = tmp_path / "eval"
    res = CliRunner().invoke(app, ["eval", "sim", "--episodes", str(bad), "--policy", "oracle", "--scale", "oracle",
                                   "--control", "position", "--seeds", "1", "--max-steps", "2", "--render-size", "32",
                                   "--trajectory-plots", "1", "--out", str(out)])
    assert res.exit_code == 3, res.output
    assert "REJECTED" in res.output and "Traceback" not in res.output
    assert why in " ".join(res.output.split()) or why in res.output.replace("\n", "")
    (reason,) = [r["rejected"] for r in json.loads((out / "failed.json").read_text()) if "rejected" in r]
    assert "part-00000.h5" in reason and why in reason
    df = pd.read_csv(out / "results.csv")
    assert set(df["episode"]) == {"procedural_scene-0001_000"}  # the untouched episode, evaluated


def test_mesh_episodes_read_only_inside_scene_dir(tmp_path):
    from metricnet_data.evaluation.episodes import check_scene_spec

    scenes = tmp_path / "mp3d"
    (scenes / "abc").mkdir(parents=True)
    inside = check_scene_spec({"kind": "mesh", "path": "abc/abc.glb"}, scenes)
    assert inside["path"] == str((scenes / "abc" / "abc.glb").resolve())
    assert check_scene_spec({"kind": "mesh", "path": str(scenes / "abc" / "abc.glb")}, scenes)["path"] == inside["path"]
    for path in ("../x.glb", "/etc/hostname", str(tmp_path / "other.glb")):
        with pytest.raises(ValueError, match="outside --scene-dir"):
            check_scene_spec({"kind": "mesh", "path": path}, scenes)
    with pytest.raises(ValueError, match="--scene-dir"):
        check_scene_spec({"kind": "mesh", "path": "abc/abc.glb"}, None)


def test_a_jpeg_declaring_a_gigapixel_is_not_decoded():
    """30000 x 30000 pixels in a 300-byte header: refused by OpenCV's pixel cap (set by the package), not 2.7 GB."""
    import cv2

    import metricnet_data  # noqa: F401 - sets OPENCV_IO_MAX_IMAGE_PIXELS
    from metricnet_data.core.jpeg import decode
    from metricnet_data.models.preprocess import decode_jpeg

    ok, b = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))
    b = bytearray(b.tobytes())
    i = b.find(b"\xff\xc0")
    b[i + 5:i + 7] = (30000).to_bytes(2, "big")
    b[i + 7:i + 9] = (30000).to_bytes(2, "big")
    assert int(os.environ["OPENCV_IO_MAX_IMAGE_PIXELS"]) == 8192 * 8192
    assert decode(bytes(b)) is None
    with pytest.raises(ValueError, match="not a decodable JPEG"):
        decode_jpeg(bytes(b))


def test_an_episode_that_fails_while_running_is_reported_and_nothing_left_is_exit_2(two_episodes, tmp_path):
    """A topomap frame declaring a gigapixel passes the episode checks and fails in its worker: named (FAILED ...),
    the rest evaluated (exit 3); when it was the only episode asked for, nothing could be evaluated (exit 2)."""
    import cv2

    def bomb(f, g, a):
        ok, b = cv2.imencode(".jpg", np.zeros((48, 64, 3), np.uint8))
        b = bytearray(b.tobytes())
        i = b.find(b"\xff\xc0")
        b[i + 5:i + 9] = (30000).to_bytes(2, "big") * 2
        g["images"][0] = np.frombuffer(bytes(b), np.uint8)

    bad = _tampered(two_episodes, tmp_path / "bad", bomb)
    ev = ["eval", "sim", "--episodes", str(bad), "--policy", "oracle", "--scale", "oracle", "--control", "position",
          "--seeds", "1", "--max-steps", "2", "--render-size", "32", "--trajectory-plots", "0"]
    res = CliRunner().invoke(app, [*ev, "--out", str(tmp_path / "all")])
    assert res.exit_code == 3 and "FAILED" in res.output and "Traceback" not in res.output, res.output
    (f,) = json.loads((tmp_path / "all" / "failed.json").read_text())
    assert f["episode_id"] == "procedural_scene-0000_000" and "undecodable" in f["reason"]
    res = CliRunner().invoke(app, [*ev, "--limit", "1", "--out", str(tmp_path / "one")])
    assert res.exit_code == 2 and "nothing could be evaluated" in " ".join(res.output.split()), res.output
