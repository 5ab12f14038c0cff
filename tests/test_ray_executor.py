"""``--executor ray`` on a local Ray runtime (2 CPUs, one per module): ingest, synth and eval sim give what the
local executor gives, and a task that fails is recorded while the rest goes on."""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from fixtures_raw import shard_hashes, write_recon
from metricnet_data.cli.main import app

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.slow  # a Ray runtime per module: `make test-slow`
HERE = Path(__file__).parent
SMALL = dict(image_size=(32, 24), per_scene=1)


@pytest.fixture(scope="module", autouse=True)
def runtime():
    """One local runtime for the module; its workers import this checkout and the test helpers."""
    old = {k: os.environ.get(k) for k in ("PYTHONPATH", "RAY_ADDRESS")}
    os.environ["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), str(HERE), old["PYTHONPATH"] or ""])
    os.environ.pop("RAY_ADDRESS", None)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def _files(root: Path) -> dict:
    """Every file of a dataset but the lock files, as bytes (segments, shards, records, plan), and the manifest
    without its creation time."""
    import json

    out = {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
           if p.is_file() and ".lock" not in p.name}
    man = json.loads(out.pop("manifest.json"))
    man.pop("created")
    out["manifest.json"] = json.dumps(man, sort_keys=True).encode()
    return out


def test_ingest_on_ray_gives_the_local_bytes(tmp_path):
    from metricnet_data.sources.ingest import ingest

    src = tmp_path / "raw"
    for i in range(3):
        write_recon(src / f"t{i}.hdf5", n=16 + i, heading=0.1 * i)
    sets = {"store": {"sources_per_shard": 2}}
    local = ingest("recon", src, tmp_path / "local", overrides=sets)
    remote = ingest("recon", src, tmp_path / "ray", overrides=sets, executor="ray")
    assert local.exit_code == remote.exit_code == 0 and remote.build.units_run == 2
    assert shard_hashes(tmp_path / "ray") == shard_hashes(tmp_path / "local")
    assert _files(tmp_path / "ray") == _files(tmp_path / "local")


def test_synth_on_ray_gives_the_local_bytes_and_resumes(tmp_path):
    from metricnet_data.sim.synth import synthesize

    local = synthesize(tmp_path / "local", trajectories=3, purpose="policy", seed=5, **SMALL)
    r = CliRunner().invoke(app, ["synth", "--scenes", "procedural", "--purpose", "policy", "--trajectories", "3",
                                 "--per-scene", "1", "--image-size", "32x24", "--seed", "5", "--executor", "ray",
                                 "--out", str(tmp_path / "ray")])
    assert local.exit_code == 0 and r.exit_code == 0, r.output
    assert _files(tmp_path / "ray") == _files(tmp_path / "local")
    # a lost shard is redone on Ray and committed with the same bytes
    (tmp_path / "ray" / "shards" / "part-00001.json").unlink()
    again = synthesize(tmp_path / "ray", trajectories=3, purpose="policy", seed=5, executor="ray", **SMALL)
    assert again.units_run == 1 and _files(tmp_path / "ray") == _files(tmp_path / "local")


def test_a_failed_task_is_recorded_and_the_rest_goes_on(tmp_path):
    from metricnet_data.store.source_files import Source
    from metricnet_data.store.builder import build_dataset, summarise
    from ray_helpers import read_or_die

    sources = [Source(key=k, params={"index": i, "frames": 12, "die": k == "b"}) for i, k in enumerate("abc")]
    res = build_dataset(tmp_path / "ds", "fx", sources, read_or_die, {"store": {"sources_per_shard": 1}},
                        executor="ray")
    assert not res.complete and res.exit_code == 3 and res.units_done == 2
    assert [f["sources"] for f in res.failed] == [["b"]] and res.failed[0]["reason"]
    assert any(line.startswith("FAILED unit 1 (b)") for line in summarise(res))
    assert (tmp_path / "ds" / "shards" / "part-00000.json").exists()
    assert (tmp_path / "ds" / "shards" / "part-00002.json").exists()
    assert not (tmp_path / "ds" / "shards" / "part-00001.json").exists()  # no record: a rerun retries it


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    from test_eval_closed_loop import make_benchmark

    return make_benchmark(tmp_path_factory.mktemp("raybench") / "bench", episodes=2, size=48)


def test_eval_on_ray_gives_the_local_results(bench, tmp_path):
    from untrained_runs import make_untrained_run

    nomad = make_untrained_run("nomad", tmp_path / "nomad")
    scalenet = make_untrained_run("scalenet", tmp_path / "scalenet")
    args = ["eval", "sim", "--episodes", str(bench), "--policy", "oracle", "--policy", str(nomad), "--scale",
            "constant", "--scale", f"scalenet:{scalenet}", "--control", "position", "--seeds", "2", "--max-steps",
            "6", "--render-size", "32", "--trajectory-plots", "0"]
    a = CliRunner().invoke(app, args + ["--out", str(tmp_path / "local")])
    b = CliRunner().invoke(app, args + ["--executor", "ray", "--out", str(tmp_path / "ray")])
    assert a.exit_code == 0, a.output
    assert b.exit_code == 0, b.output
    la, lb = (pd.read_csv(tmp_path / d / "results.csv") for d in ("local", "ray"))
    assert len(la) == 2 * 2 * 4
    # the same bytes: the wall-clock seconds each episode took live apart, in timing.json
    for f in ("results.csv", "table.md"):
        assert (tmp_path / "local" / f).read_bytes() == (tmp_path / "ray" / f).read_bytes(), f
    assert "seconds" not in la
