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
def test_habitat_backend_renders_a_scene(tmp_path):
    from metricnet_data.sim.scenes import export_glb, generate_scene
    from metricnet_data.sim.synth import synthesize
    from metricnet_data.store.verify import verify_dataset

    export_glb(generate_scene(0), tmp_path / "mp3d" / "s0" / "s0.glb")
    res = synthesize(tmp_path / "out", scenes="mp3d", scene_dir=tmp_path / "mp3d", trajectories=1, per_scene=1,
                     backend="habitat", image_size=(32, 24), purpose="policy")
    assert res.exit_code == 0
    assert verify_dataset(tmp_path / "out").ok


def _fake_habitat(monkeypatch, scene_path):
    """A stand-in for habitat_sim with the API surface the backend uses (a straight corridor navmesh)."""
    import sys
    import types

    import numpy as np

    hs = types.ModuleType("habitat_sim")
    calls = {"navmesh_radius": None, "gpu": None, "specs": []}

    class Obj:
        def __init__(self, **kw):
            self.__dict__.update(kw)

    class NavMeshSettings(Obj):
        def set_defaults(self):
            self.agent_radius = 0.1

    class PathFinder:
        def __init__(self):
            self.rng = np.random.default_rng(0)

        def seed(self, s):
            self.rng = np.random.default_rng(s)

        def get_random_navigable_point(self):
            return np.array([self.rng.uniform(-5, 5), 0.0, 0.0], np.float32)  # along habitat x, floor y = 0

        def find_path(self, path):
            a, b = np.asarray(path.requested_start), np.asarray(path.requested_end)
            path.points = [a, b]
            path.geodesic_distance = float(np.linalg.norm(b - a))
            return True

        def distance_to_closest_obstacle(self, pt, max_search_radius=2.0):
            return 0.5

    class Simulator:
        def __init__(self, cfg):
            calls["gpu"] = cfg.sim_cfg.gpu_device_id
            calls["specs"] = cfg.agents[0].sensor_specifications
            self.pathfinder = PathFinder()
            self._agent = Obj(set_state=lambda st: None)

        def recompute_navmesh(self, pf, settings):
            calls["navmesh_radius"] = settings.agent_radius

        def get_agent(self, i):
            return self._agent

        def get_sensor_observations(self):
            spec = calls["specs"][0]
            h, w = spec.resolution
            return {"rgb": np.full((h, w, 4), 100, np.uint8), "depth": np.full((h, w), 2.0, np.float32)}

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


def test_habitat_backend_code_path_with_a_stand_in(tmp_path, monkeypatch):
    """Not habitat itself: checks our side (frames, navmesh radius, sensor spec, record layout) end to end."""
    import json

    import h5py
    import numpy as np

    from metricnet_data.sim.scenes import export_glb, generate_scene
    from metricnet_data.sim.synth import synthesize
    from metricnet_data.store.verify import verify_dataset

    export_glb(generate_scene(0), tmp_path / "mp3d" / "s0" / "s0.glb")
    calls = _fake_habitat(monkeypatch, tmp_path)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "")
    res = synthesize(tmp_path / "out", scenes="mp3d", scene_dir=tmp_path / "mp3d", trajectories=2, per_scene=2,
                     backend="habitat", image_size=(16, 12), purpose="policy")
    assert res.exit_code == 0, res.rejected
    assert verify_dataset(tmp_path / "out").ok
    assert calls["navmesh_radius"] == 0.17 and calls["gpu"] == -1
    spec = calls["specs"][0]
    assert spec.resolution == [12, 16] and spec.sensor_model_type == "ds" and 0 <= spec.xi <= 1
    with h5py.File(next((tmp_path / "out" / "shards").glob("*.h5")), "r") as f:
        g = f["trajectories"]["mp3d_s0_000"]
        assert g.attrs["backend"] == "habitat"
        pos = g["position"][()]
        # habitat x stays our x, habitat z = 0 -> our y = 0
        assert np.allclose(pos[:, 1], 0.0) and np.ptp(pos[:, 0]) >= 7.5 - 1e-6
        assert json.loads(g.attrs["camera"])["model"] == "double_sphere"
