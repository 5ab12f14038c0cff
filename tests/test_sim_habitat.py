import importlib.util

import pytest
from typer.testing import CliRunner

from metricnet_data.cli.main import app

HAVE_HABITAT = importlib.util.find_spec("habitat_sim") is not None


@pytest.mark.skipif(HAVE_HABITAT, reason="habitat-sim is installed")
def test_habitat_backend_missing_is_a_clear_error(tmp_path):
    r = CliRunner().invoke(app, ["synth", "--scenes", "procedural", "--backend", "habitat", "--out", str(tmp_path / "h")])
    assert r.exit_code == 2
    assert "habitat-sim is not installed" in r.output and "--backend embree" in r.output
    assert not (tmp_path / "h").exists()


@pytest.mark.habitat
@pytest.mark.skipif(not HAVE_HABITAT, reason="habitat-sim is not installed")
@pytest.mark.parametrize("model", ["double_sphere", "pinhole"])
def test_habitat_backend_agrees_with_embree_on_the_same_scene(tmp_path, model):
    """With the real habitat-sim: render a y-up procedural scene, re-create it from the recorded spec with embree and
    render the same poses and camera. Up axis, frames, principal point and depth convention all have to be right for
    the depth images to agree (a 0.5 px shift or planar-vs-range depth shows up at the image edges)."""
    import json

    import h5py
    import numpy as np

    from metricnet_data.sim.camera import Camera
    from metricnet_data.sim.render import Renderer
    from metricnet_data.sim.scenes import export_scene, load_scene
    from metricnet_data.sim.procedural import generate_scene
    from metricnet_data.sim.synth import synthesize
    from metricnet_data.store.verify import verify_dataset

    export_scene(generate_scene(0), tmp_path / "mp3d" / "s0" / "s0.glb", up="z")  # z-up like MP3D (the default)
    res = synthesize(tmp_path / "out", scenes="mp3d", scene_dir=tmp_path / "mp3d", trajectories=1, per_scene=1,
                     backend="habitat", image_size=(48, 36), purpose="benchmark",
                     overrides={"camera": {"model": model, "max_fov_deg": 170.0}})
    assert res.exit_code == 0, res.rejected
    assert verify_dataset(tmp_path / "out").ok
    with h5py.File(next((tmp_path / "out" / "shards").glob("*.h5")), "r") as f:
        g = f["trajectories"]["mp3d_s0_000"]
        pos, yaw = g["position"][()], g["yaw"][()]
        depth = g["depth"][()].astype(np.float64)
        scene_spec, cam = json.loads(g.attrs["scene"]), Camera.from_dict(json.loads(g.attrs["camera"]))
        floor_z = float(g.attrs["floor_z"])
    assert scene_spec["up"] == "z"
    scene = load_scene(scene_spec)
    assert abs(floor_z - scene.vertices[:, 2].min()) < 0.05  # poses on the re-created scene's floor
    idx = np.linspace(0, len(pos) - 1, 5).astype(int)
    _, ref = Renderer(scene).render_batch(np.c_[pos[idx], yaw[idx]], cam, floor_z=floor_z)
    both = (ref > 0) & (depth[idx] > 0)
    assert both.mean() > 0.5
    close = np.abs(depth[idx] - ref) <= 0.03 + 0.03 * ref
    assert close[both].mean() > 0.9, f"habitat vs embree depth agree on only {close[both].mean():.1%} of pixels"


SPHERE_R = 2.0  # the stand-in's world: every ray hits a sphere of this radius around the camera


def _habitat_rays(spec):
    """Unit rays per pixel (H, W, 3) as habitat-sim's sensors form them (our reading of its shader and camera code):
    fisheye: OpenGL window coordinates (pixel centres at +0.5, rows counted from the bottom) against
    ``principal_point_offset`` and ``focal_length``, double-sphere unprojection; pinhole: square pixels, centred
    principal point, focal from ``hfov``. Returns rays and habitat's own mask (pixels its shader discards)."""
    import numpy as np

    h, w = spec.resolution
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    if getattr(spec, "sensor_model_type", None) == "ds":
        fx, fy = spec.focal_length
        px, py = spec.principal_point_offset
        mx = (u + 0.5 - px) / fx
        my = ((h - 1 - v) + 0.5 - py) / fy  # up
        r2 = mx * mx + my * my
        a, xi = spec.alpha, spec.xi
        sq1 = 1.0 - (2.0 * a - 1.0) * r2
        mz = (1.0 - a * a * r2) / (a * np.sqrt(np.clip(sq1, 0, None)) + 1.0 - a)
        sq2 = mz * mz + (1.0 - xi * xi) * r2
        k = (mz * xi + np.sqrt(np.clip(sq2, 0, None))) / (mz * mz + r2)
        ray = np.stack([k * mx, k * my, k * mz - xi], -1)
        ok = (sq1 >= 0) & (sq2 >= 0)
    else:
        f = (w / 2.0) / np.tan(np.radians(spec.hfov) / 2.0)
        ray = np.stack([(u + 0.5 - w / 2.0) / f, -(v + 0.5 - h / 2.0) / f, np.ones_like(u)], -1)
        ok = np.ones((h, w), bool)
    return ray / np.linalg.norm(ray, axis=-1, keepdims=True), ok


def _file_to_habitat(up, front):
    """The rotation habitat-sim applies to a stage whose file frame has these up / front vectors."""
    import numpy as np

    up, front = np.asarray(up, float), np.asarray(front, float)
    right = np.cross(front, up)
    return np.stack([right, up, -front])  # rows: habitat x (right), y (up), z (back)


def _fake_habitat(monkeypatch, corridor_file_pts, file_up="y"):
    """A stand-in for habitat_sim that follows its documented behaviour where our code depends on it:

    * a bare ``.glb`` is loaded z-up (up [0,0,1], front [0,1,0]) and rotated into the y-up world; a
      ``.stage_config.json`` scene_id is read for its ``up`` / ``front``;
    * the navmesh is already shrunk by the agent radius, so path points lie on its boundary:
      ``distance_to_closest_obstacle`` is 0 there; two islands, the small one first;
    * depth: pinhole z-depth; fisheye the cube-map's planar depth (range x max |r|); a sphere world of radius R.

    ``corridor_file_pts(t)`` gives the big island's floor points in the *file's* frame, t in [0, 10].
    """
    import json
    import sys
    import types

    import numpy as np

    hs = types.ModuleType("habitat_sim")
    calls = {"navmesh_radius": None, "gpu": None, "specs": [], "scene_id": None, "islands": set(), "R": None}

    class Obj:
        def __init__(self, **kw):
            self.__dict__.update(kw)

    class NavMeshSettings(Obj):
        def set_defaults(self):
            self.agent_radius = 0.1
            self.cell_size = 0.05

    class PathFinder:
        num_islands = 2

        def __init__(self, rot):
            self.rng = np.random.default_rng(0)
            self.rot = rot

        def seed(self, s):
            self.rng = np.random.default_rng(s)

        def island_area(self, i):
            return [0.5, 40.0][i]

        def _point(self, island):
            if island == 1:
                p = corridor_file_pts(self.rng.uniform(0, 10))
            else:
                p = np.array([50.0, 50.0, 50.0]) + self.rng.uniform(-0.3, 0.3, 3)
            return (self.rot @ np.asarray(p, float)).astype(np.float32)

        def get_random_navigable_point(self, max_tries=10, island_index=-1):
            calls["islands"].add(island_index)
            return self._point(island_index if island_index >= 0 else int(self.rng.integers(2)))

        def find_path(self, path):
            a, b = np.asarray(path.requested_start, float), np.asarray(path.requested_end, float)
            if np.linalg.norm(a - b) > 30:
                return False  # different islands
            path.points = [a, (a + b) / 2, b]  # a corner, on the navmesh boundary
            path.geodesic_distance = float(np.linalg.norm(b - a))
            return True

        def distance_to_closest_obstacle(self, pt, max_search_radius=2.0):
            return 0.0  # on the shrunk navmesh's boundary

    class Simulator:
        def __init__(self, cfg):
            sid = cfg.sim_cfg.scene_id
            calls["scene_id"] = sid
            if sid.endswith(".stage_config.json"):
                st = json.loads(open(sid).read())
                calls["stage"] = st
                rot = _file_to_habitat(st.get("up", [0, 1, 0]), st.get("front", [0, 0, -1]))
            else:
                assert sid.endswith(".glb")
                rot = _file_to_habitat([0, 0, 1], [0, 1, 0])  # habitat's default for a .glb: MP3D, gravity -Z
            calls["R"] = rot
            calls["gpu"] = cfg.sim_cfg.gpu_device_id
            calls["specs"] = cfg.agents[0].sensor_specifications
            self.pathfinder = PathFinder(rot)
            self._agent = Obj(set_state=lambda st: None)

        def recompute_navmesh(self, pf, settings):
            calls["navmesh_radius"] = settings.agent_radius

        def get_agent(self, i):
            return self._agent

        def get_sensor_observations(self):
            out = {}
            for spec in calls["specs"]:
                rays, ok = _habitat_rays(spec)
                if spec.uuid == "rgb":
                    out["rgb"] = np.where(ok[..., None], 100, 0).astype(np.uint8).repeat(4, -1)[..., :4]
                elif getattr(spec, "sensor_model_type", None) == "ds":
                    out["depth"] = np.where(ok, SPHERE_R * np.abs(rays).max(-1), 0.0).astype(np.float32)
                else:
                    out["depth"] = (SPHERE_R * rays[..., 2]).astype(np.float32)
            return out

        def close(self):
            pass

    hs.SimulatorConfiguration = Obj
    hs.Configuration = lambda sim_cfg, agents: Obj(sim_cfg=sim_cfg, agents=agents)
    hs.Simulator = Simulator
    hs.NavMeshSettings = NavMeshSettings
    hs.ShortestPath = Obj
    hs.FisheyeSensorDoubleSphereSpec = Obj
    hs.CameraSensorSpec = Obj
    hs.SensorType = Obj(COLOR="color", DEPTH="depth")
    hs.SensorSubType = Obj(FISHEYE="fisheye", PINHOLE="pinhole")
    hs.FisheyeSensorModelType = Obj(DOUBLE_SPHERE="ds")
    agent = types.ModuleType("habitat_sim.agent")
    agent.AgentConfiguration = Obj
    agent.AgentState = Obj
    hs.agent = agent
    utils = types.ModuleType("habitat_sim.utils")
    common = types.ModuleType("habitat_sim.utils.common")
    common.quat_from_angle_axis = lambda angle, axis: (float(angle), tuple(axis))
    utils.common = common
    hs.utils = utils
    for name, mod in (("habitat_sim", hs), ("habitat_sim.agent", agent), ("habitat_sim.utils", utils),
                      ("habitat_sim.utils.common", common)):
        monkeypatch.setitem(sys.modules, name, mod)
    return calls


def _corridor_yup(t):
    """Floor of a y-up (glTF) file: y_gl = 0; the corridor runs along -z_gl at x = 1 (our frame: x = 1, y = t)."""
    return [1.0, 0.0, -t]


def _corridor_zup(t):
    """Floor of a z-up (MP3D) file: z = 0; the corridor runs along +y at x = 1."""
    return [1.0, t, 0.0]


def test_habitat_backend_code_path_with_a_stand_in(tmp_path, monkeypatch):
    """Not habitat itself: our side (up axis, navmesh radius, islands, sensor spec, record layout) end to end."""
    import json

    import h5py
    import numpy as np

    from metricnet_data.sim.gltf import export_glb
    from metricnet_data.sim.procedural import generate_scene
    from metricnet_data.sim.scenes import load_scene
    from metricnet_data.sim.synth import synthesize
    from metricnet_data.store.verify import verify_dataset

    export_glb(generate_scene(0), tmp_path / "mp3d" / "s0" / "s0.glb")  # a y-up file (glTF convention)
    calls = _fake_habitat(monkeypatch, _corridor_yup)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    monkeypatch.delenv("METRICNET_HABITAT_GPU", raising=False)
    res = synthesize(tmp_path / "out", scenes="mp3d", scene_dir=tmp_path / "mp3d", trajectories=2, per_scene=2,
                     backend="habitat", image_size=(16, 12), purpose="policy", overrides={"scene_up": "y"})
    assert res.exit_code == 0, res.rejected
    assert verify_dataset(tmp_path / "out").ok
    # a y-up file goes through a stage config that keeps it unrotated (habitat would treat a bare .glb as z-up)
    assert calls["scene_id"].endswith("s0.stage_config.json")
    assert calls["stage"]["up"] == [0.0, 1.0, 0.0] and calls["stage"]["front"] == [0.0, 0.0, -1.0]
    assert np.allclose(calls["R"], np.eye(3))
    # robot radius 0.17 + margin 0.05; Recast erodes by whole 0.05 m cells: 0.25 m in effect
    assert calls["navmesh_radius"] == pytest.approx(0.22) and calls["gpu"] == -1
    assert calls["islands"] == {1}  # only the largest island is sampled
    spec = calls["specs"][0]
    assert spec.resolution == [12, 16] and spec.sensor_model_type == "ds" and 0 <= spec.xi <= 1
    with h5py.File(next((tmp_path / "out" / "shards").glob("*.h5")), "r") as f:
        g = f["trajectories"]["mp3d_s0_000"]
        assert g.attrs["backend"] == "habitat"
        pos = g["position"][()]
        scene = json.loads(g.attrs["scene"])
        cam = json.loads(g.attrs["camera"])
        assert g.attrs["depth_convention"] == "range" and float(g.attrs["floor_z"]) == 0.0
    # file (1, 0, -t) -> our (1, t, 0): the frame load_scene(path, up="y") gives, and the spec says up "y", so the
    # embree backend re-creates the same scene around these poses (its floor at z = 0, where the poses are)
    assert np.allclose(pos[:, 0], 1.0, atol=1e-5) and np.ptp(pos[:, 1]) >= 7.5 - 1e-6
    assert scene["kind"] == "mesh" and scene["up"] == "y"
    v = load_scene(scene).vertices
    assert v[:, 2].min() == pytest.approx(0.0, abs=1e-4) and v[:, 2].max() > 2.0  # upright: floor 0, walls up
    assert cam["model"] == "double_sphere" and cam["depth"] == "range"


def test_habitat_backend_z_up_file_is_loaded_bare(tmp_path, monkeypatch):
    import json

    import h5py
    import numpy as np

    from metricnet_data.sim.scenes import export_procedural
    from metricnet_data.sim.synth import synthesize

    export_procedural(tmp_path / "mp3d", 1)  # z-up, like Matterport3D's files: no scene_up needed
    calls = _fake_habitat(monkeypatch, _corridor_zup)
    res = synthesize(tmp_path / "out", scenes="mp3d", scene_dir=tmp_path / "mp3d", trajectories=1, per_scene=1,
                     backend="habitat", image_size=(16, 12), purpose="benchmark")
    assert res.exit_code == 0, res.rejected
    assert calls["scene_id"].endswith("proc-0000.glb")  # habitat's own z-up handling
    with h5py.File(next((tmp_path / "out" / "shards").glob("*.h5")), "r") as f:
        g = f["trajectories"]["mp3d_proc-0000_000"]
        pos = g["position"][()]
        episode = json.loads(g.attrs["episode"])
    assert np.allclose(pos[:, 0], 1.0, atol=1e-5) and np.ptp(pos[:, 1]) >= 7.5 - 1e-6  # file (1, t, 0) = ours
    assert episode["scene"]["up"] == "z"
    # benchmark episodes plan for the bare 0.17 m robot (no margin, docs/benchmark.md): 0.20 after Recast's rounding
    assert episode["nav"]["habitat_navmesh_radius_m"] == pytest.approx(0.20)


def test_fisheye_cube_depth_becomes_range_and_pixels_outside_the_fov_are_masked(monkeypatch):
    import numpy as np

    from metricnet_data.sim.camera import Camera
    from metricnet_data.sim.habitat_backend import (
        HabitatRenderer,
        _make_sim,
        cube_depth_to_range,
        fisheye_principal_point,
    )
    from metricnet_data.sim.render import BACKGROUND

    # exact numbers: a ray at 45 deg in x-z has max |r| = cos 45, so cube depth 2 cos 45 -> range 2
    r = np.array([[[np.sqrt(0.5), 0.0, np.sqrt(0.5)]]])
    assert cube_depth_to_range(np.array([[2.0 * np.sqrt(0.5)]]), r)[0, 0] == pytest.approx(2.0, abs=1e-12)
    cam = Camera(model="double_sphere", width=20, height=14, fx=7.0, fy=6.0, cx=9.0, cy=7.5, xi=0.8, alpha=0.1,
                 max_fov_deg=150.0)
    assert fisheye_principal_point(cam) == [9.5, 6.0]  # [cx + 0.5, H - 0.5 - cy]
    _fake_habitat(monkeypatch, _corridor_yup)
    import habitat_sim as hs

    sim = _make_sim(hs, "x.glb", cam, 0.2)
    rgb, depth = HabitatRenderer(sim, cam).render_batch(np.zeros((1, 3)), cam)
    _, valid = cam.rays()
    assert (~valid).sum() > 0 and valid.sum() > 50
    assert np.allclose(depth[0][valid], SPHERE_R, rtol=1e-5)  # range, as the embree backend stores it
    assert (depth[0][~valid] == 0).all() and (rgb[0][~valid] == np.array(BACKGROUND)).all()
    assert (rgb[0][valid] == 100).all()


def test_pinhole_gets_square_pixels_and_z_depth_becomes_range(monkeypatch):
    import numpy as np

    from metricnet_data.sim.camera import Camera, sample_camera
    from metricnet_data.sim.habitat_backend import HabitatRenderer, _make_sim, habitat_camera

    cam = sample_camera(np.random.default_rng(0), {"model": "pinhole"}, width=16, height=16)
    assert cam.fx == cam.fy  # the sampler has square pixels at every size; a camera given with fx != fy still maps
    from dataclasses import replace

    cam = replace(cam, fy=cam.fx * 0.75)
    hc = habitat_camera(cam)
    assert hc.fy == hc.fx == cam.fx and "square pixels" in hc.extra["habitat"]
    with pytest.raises(ValueError, match="principal point"):
        habitat_camera(Camera(model="pinhole", width=16, height=12, fx=10, fy=10, cx=7.0, cy=5.5))
    _fake_habitat(monkeypatch, _corridor_yup)
    import habitat_sim as hs

    sim = _make_sim(hs, "x.glb", hc, 0.2)
    _, depth = HabitatRenderer(sim, hc).render_batch(np.zeros((1, 3)), hc)
    assert np.allclose(depth[0], SPHERE_R, rtol=1e-5)


def test_recast_radius_rounding_and_install_hint():
    from metricnet_data.sim.habitat_backend import INSTALL_HINT, effective_navmesh_radius

    assert effective_navmesh_radius(0.17) == pytest.approx(0.20)
    assert effective_navmesh_radius(0.22) == pytest.approx(0.25)
    assert effective_navmesh_radius(0.20) == pytest.approx(0.20)
    assert "headless" in INSTALL_HINT and "EGL" in INSTALL_HINT
