import hashlib
import json

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from metricnet_data.cli.main import app
from metricnet_data.sim.camera import Camera
from metricnet_data.sim.gltf import export_glb
from metricnet_data.sim.scenes import export_procedural, export_scene
from metricnet_data.sim.procedural import generate_scene
from metricnet_data.sim.recording import encode_depth
from metricnet_data.sim.synth import synthesize

SMALL = dict(image_size=(32, 24), per_scene=1)


def _digests(root):
    out = {}
    for p in sorted((root / "shards").glob("*.h5")):
        out[p.name] = hashlib.sha256(p.read_bytes()).hexdigest()
    out["segments"] = hashlib.sha256((root / "segments.parquet").read_bytes()).hexdigest()
    return out


def _groups(root):
    for p in sorted((root / "shards").glob("*.h5")):
        with h5py.File(p, "r") as f:
            for tid in f["trajectories"]:
                g = f["trajectories"][tid]
                yield tid, {k: g[k][()] for k in g if k != "images"}, dict(g.attrs), len(g["images"])


@pytest.fixture(scope="module")
def policy_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "policy"
    res = synthesize(root, trajectories=2, purpose="policy", seed=5, **SMALL)
    assert res.exit_code == 0 and res.complete
    return root


def test_synth_passes_verification(policy_set):
    from metricnet_data.store.verify import verify_dataset

    rep = verify_dataset(policy_set)
    assert rep.ok, rep.problems
    manifest = json.loads((policy_set / "manifest.json").read_text())
    assert manifest["totals"]["trajectories"] == 2 and manifest["totals"]["segments"] > 0
    assert manifest["name"] == "sim-procedural-policy"  # named after its scenes and purpose
    for tid, arrays, attrs, n in _groups(policy_set):
        assert attrs["environment"] == "sim"
        cam = Camera.from_dict(json.loads(attrs["camera"]))
        assert cam.model == "double_sphere" and 0.25 <= cam.height_m <= 1.0 and (cam.width, cam.height) == (32, 24)
        assert arrays["depth"].dtype == np.float16 and arrays["depth"].shape == (n, 24, 32)
        assert np.isfinite(arrays["depth"]).all() and arrays["depth"].max() > 0.5
        assert json.loads(attrs["scene"])["kind"] == "procedural"
        assert attrs["depth_convention"] == "range" and attrs["spacing_m"] == 0.25
        steps = np.linalg.norm(np.diff(arrays["position"], axis=0), axis=1)
        assert steps.max() <= 0.25 + 1e-9


def test_same_seed_same_bytes_any_worker_count(policy_set, tmp_path):
    again = tmp_path / "again"
    res = synthesize(again, trajectories=2, purpose="policy", seed=5, workers=2, **SMALL)
    assert res.exit_code == 0
    assert _digests(again) == _digests(policy_set)
    other = tmp_path / "other"
    synthesize(other, trajectories=2, purpose="policy", seed=6, **SMALL)
    assert _digests(other)["part-00000.h5"] != _digests(policy_set)["part-00000.h5"]


def test_two_synth_datasets_export_into_one_folder(policy_set, tmp_path):
    """Same scenes, other purpose: the trajectory names are the same, the dataset names are not, so both exports
    share one folder (and one data_config.yaml) under their default names."""
    import yaml

    scalenet = tmp_path / "scalenet"
    assert synthesize(scalenet, trajectories=1, purpose="scalenet", seed=5, **SMALL).exit_code == 0
    dest = tmp_path / "gnm"
    for root in (policy_set, scalenet):
        r = CliRunner().invoke(app, ["export", "gnm", str(root), "--out", str(dest)])
        assert r.exit_code == 0, r.output
    a = dest / "sim-procedural-policy" / "procedural_scene-0000_000"
    b = dest / "sim-procedural-scalenet" / "procedural_scene-0000_000"
    assert (a / "traj_data.pkl").is_file() and (b / "traj_data.pkl").is_file()
    assert len(list(b.glob("*.jpg"))) > len(list(a.glob("*.jpg")))  # 0.10 m against 0.25 m between frames
    spacing = {k: v["metric_waypoint_spacing"] for k, v in yaml.safe_load((dest / "data_config.yaml").read_text()).items()}
    assert set(spacing) == {"sim-procedural-policy", "sim-procedural-scalenet"}
    assert spacing["sim-procedural-scalenet"] < spacing["sim-procedural-policy"] <= 0.25


def test_every_pose_collision_free(policy_set):
    from metricnet_data.sim.navgrid import build_navgrids
    from metricnet_data.sim.render import Renderer
    from metricnet_data.sim.scenes import load_scene
    from test_sim_navgrid import true_clearance

    for tid, arrays, attrs, n in _groups(policy_set):
        scene = load_scene(json.loads(attrs["scene"]))
        r = Renderer(scene, threads=1)
        grid = build_navgrids(scene, renderer=r)[0]
        pos = arrays["position"]
        assert (grid.clearance(pos[:, 0], pos[:, 1]) > 0.17).all()
        for x, y in pos[:: max(1, len(pos) // 10)]:
            assert true_clearance(r, x, y, n_dirs=90) > 0.17


def test_benchmark_episodes(tmp_path):
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.sim_world import SimWorld

    root = tmp_path / "bench"
    res = synthesize(root, trajectories=1, purpose="benchmark", seed=2, **SMALL)
    assert res.exit_code == 0
    (tid, arrays, attrs, n), = list(_groups(root))
    ep = json.loads(attrs["episode"])
    for key in ("scene", "start", "goal", "floor_z", "camera", "robot_radius_m", "nav", "topomap_spacing_m"):
        assert key in ep
    assert ep["geodesic_m"] >= 7.5 and ep["topomap_spacing_m"] == 0.25
    np.testing.assert_allclose(ep["start"], [*arrays["position"][0], arrays["yaw"][0]])
    np.testing.assert_allclose(ep["goal"][:2], arrays["position"][-1])
    assert n == len(arrays["position"]) >= 30
    # the closed loop's world re-creates the scene, the floor and the camera the episode was recorded with
    world = SimWorld(load_episodes(root)[0], render_size=None)
    assert world.camera == Camera.from_dict(ep["camera"])
    assert not world.collides(*ep["start"][:2])
    rgb, depth = world.render(*ep["start"])
    np.testing.assert_allclose(depth, arrays["depth"][0].astype(np.float32), rtol=2e-3, atol=2e-3)


def test_depth_encodings():
    d = np.array([[0.0, 1.2345, 30.0]], np.float32)
    assert encode_depth(d, "float16").dtype == np.float16
    np.testing.assert_array_equal(encode_depth(d, "uint16_mm"), [[0, 1234, 30000]])
    assert encode_depth(d, "none") is None
    with pytest.raises(ValueError, match="depth.store"):
        encode_depth(d, "png")


def test_cli_mesh_scenes_rejects_bad_files_and_bad_usage(tmp_path):
    scenes = tmp_path / "mp3d"
    export_scene(generate_scene(11), scenes / "aaa" / "aaa.glb", up="z")  # z-up like MP3D
    (scenes / "bbb").mkdir(parents=True)
    (scenes / "bbb" / "bbb.glb").write_bytes(b"glTF but broken")
    out = tmp_path / "mesh"
    runner = CliRunner()
    r = runner.invoke(app, ["synth", "--scenes", "mp3d", "--scene-dir", str(scenes), "--out", str(out),
                            "--per-scene", "1", "--image-size", "16x12", "--purpose", "policy"])
    assert r.exit_code == 3, r.output
    assert "REJECTED bbb/bbb.glb" in r.output
    with h5py.File(next((out / "shards").glob("*.h5")), "r") as f:
        (tid,) = list(f["trajectories"])
        assert tid == "mp3d_aaa_000" and f["trajectories"][tid].attrs["source"] == "aaa/aaa.glb"
        assert f["trajectories"][tid].attrs["dataset"] == "sim-mp3d-policy"
        assert json.loads(f["trajectories"][tid].attrs["scene"])["kind"] == "mesh"
    r = runner.invoke(app, ["synth", "--scenes", "mp3d", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "--scene-dir" in r.output
    r = runner.invoke(app, ["synth", "--scenes", "procedural", "--out", str(tmp_path / "x"), "--purpose", "fun"])
    assert r.exit_code == 2 and "--purpose" in r.output
    r = runner.invoke(app, ["synth", "--scenes", "procedural", "--out", str(out)])
    assert r.exit_code == 2 and "--force" in r.output  # never overwrites another dataset


def test_mesh_benchmark_episodes_evaluate_only_with_their_scene_dir(tmp_path):
    """A benchmark made in mp3d scenes names its mesh; `eval sim` reads it only from inside --scene-dir."""
    scenes = tmp_path / "mp3d"
    export_scene(generate_scene(11), scenes / "aaa" / "aaa.glb", up="z")  # z-up like MP3D
    bench = tmp_path / "bench"
    runner = CliRunner()
    r = runner.invoke(app, ["synth", "--scenes", "mp3d", "--scene-dir", str(scenes), "--out", str(bench),
                            "--per-scene", "1", "--image-size", "32x24", "--purpose", "benchmark"])
    assert r.exit_code == 0, r.output
    ev = ["eval", "sim", "--episodes", str(bench), "--policy", "oracle", "--scale", "oracle", "--control", "position",
          "--seeds", "1", "--max-steps", "2", "--render-size", "16", "--trajectory-plots", "0"]
    r = runner.invoke(app, [*ev, "--out", str(tmp_path / "e0")])
    assert r.exit_code == 2 and "--scene-dir" in " ".join(r.output.split()), r.output  # nothing left to evaluate
    r = runner.invoke(app, [*ev, "--scene-dir", str(tmp_path / "elsewhere"), "--out", str(tmp_path / "e1")])
    assert r.exit_code == 2 and "--scene-dir" in r.output
    (tmp_path / "elsewhere").mkdir()
    r = runner.invoke(app, [*ev, "--scene-dir", str(tmp_path / "elsewhere"), "--out", str(tmp_path / "e1")])
    assert r.exit_code == 2 and "outside --scene-dir" in " ".join(r.output.split()), r.output
    r = runner.invoke(app, [*ev, "--scene-dir", str(scenes), "--out", str(tmp_path / "e2")])
    assert r.exit_code == 0, r.output
    import pandas as pd

    assert len(pd.read_csv(tmp_path / "e2" / "results.csv")) == 1


@pytest.mark.parametrize("layout", ["mp3d", "hm3d"])
def test_z_up_scenes_load_in_each_layout_with_no_flag(tmp_path, layout):
    """Raw MP3D / HM3D files are z-up; export_procedural writes them so and synth reads them by default."""
    export_procedural(tmp_path / layout, 1, seed=3, layout=layout)
    res = synthesize(tmp_path / "out", scenes=layout, scene_dir=tmp_path / layout, purpose="policy",
                     image_size=(16, 12), per_scene=1)
    assert res.exit_code == 0, res.rejected
    (tid, arrays, attrs, _), = list(_groups(tmp_path / "out"))
    scene = json.loads(attrs["scene"])
    assert scene["kind"] == "mesh" and scene["up"] == "z"
    assert abs(float(attrs["floor_z"])) < 0.05  # on the floor at z = 0, not on a wall
    assert json.loads((tmp_path / "out" / "manifest.json").read_text())["config"]["scene_up"] == "z"


def test_wrong_up_axis_is_refused_even_with_short_paths(tmp_path):
    """With the wrong axis a house lies on its side: its "floors" are walls (slabs over rooms) and the outside.
    Short paths fit on them, so only the floor check stops it: the scene is rejected naming scene_up and the file,
    the other scene is converted, exit 3."""
    scenes = tmp_path / "mp3d"
    export_procedural(scenes, 1, seed=4)  # proc-0000, z-up
    export_glb(generate_scene(7), scenes / "ybbb" / "ybbb.glb")  # a glTF-convention (y-up) file
    short = {"nav": {"min_geodesic_m": 1.0}}
    res = synthesize(tmp_path / "o1", scenes="mp3d", scene_dir=scenes, purpose="policy", image_size=(16, 12),
                     per_scene=1, overrides=short)
    assert res.exit_code == 3
    (rej,) = res.rejected
    assert rej["key"] == "ybbb/ybbb.glb" and "scene_up z" in rej["reason"] and "floor" in rej["reason"]
    assert [t for t, *_ in _groups(tmp_path / "o1")] == ["mp3d_proc-0000_000"]
    # the other way round: the z-up file read as y-up
    res = synthesize(tmp_path / "o2", scenes="mp3d", scene_dir=scenes, purpose="policy", image_size=(16, 12),
                     per_scene=1, overrides={**short, "scene_up": "y"})
    assert res.exit_code == 3
    assert [r["key"] for r in res.rejected] == ["proc-0000/proc-0000.glb"]
    assert "scene_up y" in res.rejected[0]["reason"]
    assert [t for t, *_ in _groups(tmp_path / "o2")] == ["mp3d_ybbb_000"]


def test_generator_is_chosen_by_name_and_recorded(tmp_path):
    """rooms-v2 by default; --generator rooms-v1 gives the older scenes (recorded in the scene spec); a name this
    version does not have is a usage error."""
    runner = CliRunner()
    base = ["synth", "--scenes", "procedural", "--trajectories", "1", "--per-scene", "1", "--image-size", "16x12",
            "--purpose", "policy"]
    for gen, flag in (("rooms-v2", []), ("rooms-v1", ["--generator", "rooms-v1"])):
        r = runner.invoke(app, [*base, *flag, "--out", str(tmp_path / gen)])
        assert r.exit_code == 0, r.output
        ((_, _, attrs, _),) = list(_groups(tmp_path / gen))
        assert json.loads(attrs["scene"])["generator"] == gen
    r = runner.invoke(app, [*base, "--generator", "rooms-v9", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and "rooms-v9" in r.output
    r = runner.invoke(app, [*base, "--set", "procedural.texture_px=99999", "--out", str(tmp_path / "y")])
    assert r.exit_code == 2 and "texture_px" in r.output


def test_one_ahead_keeps_order_errors_and_stops_early():
    import threading

    from metricnet_data.sim.synth import one_ahead

    assert list(one_ahead(iter(range(7)))) == list(range(7))
    assert list(one_ahead(iter([]))) == []

    def failing():
        yield 1
        yield 2
        raise ValueError("third")

    seen = []
    with pytest.raises(ValueError, match="third"):
        for x in one_ahead(failing()):
            seen.append(x)
    assert seen == [1, 2]  # the items before the error arrive first
    made, closed = [], threading.Event()

    def endless():
        try:
            k = 0
            while True:
                made.append(k)
                yield k
                k += 1
        finally:
            closed.set()

    g = one_ahead(endless())
    assert [next(g), next(g)] == [0, 1]
    g.close()  # the caller stops: the producer thread ends and closes the source
    assert closed.is_set() and len(made) <= 4
    assert not any(t.name == "synth-ahead" for t in threading.enumerate())
