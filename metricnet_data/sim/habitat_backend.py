"""``--backend habitat``: render and navigate with habitat-sim when it imports (it is optional; conda only).

What it does per scene: loads the .glb into a ``habitat_sim.Simulator`` (``gpu_device_id=-1`` when no GPU is
visible), recomputes the navmesh for the robot radius, samples start/goal with the pathfinder (geodesic at least
``nav.min_geodesic_m``), resamples the path every ``spacing`` metres, rejects height ranges above
``nav.max_height_range_m`` and poses closer than the robot radius to an obstacle, and renders RGB + depth with a
``FisheyeSensorDoubleSphereSpec`` (double-sphere cameras) or a pinhole ``CameraSensorSpec``.

Frames: Habitat is y-up with the agent looking along -z; we convert to our z-up robot frame with
(x, y, z) = (x_h, -z_h, y_h) and yaw psi <-> a rotation of psi - pi/2 about Habitat's +y.
Depth: pinhole depth (z-depth in Habitat) is converted to range; fisheye depth is stored as Habitat returns it
and recorded as ``depth_convention: habitat-fisheye`` (not verified here: habitat-sim cannot be installed on
the development machines).

This module is never imported unless ``--backend habitat`` is chosen.
"""

from __future__ import annotations

import math
import os

import numpy as np

from ..core.trajectory import SourceError

INSTALL_HINT = ("habitat-sim is not installed (it has no PyPI wheel): install it with conda, e.g. "
                "`conda install habitat-sim -c conda-forge -c aihabitat`, or use --backend embree")


def require_habitat():
    """The habitat_sim module, or a ValueError with the install instructions (the CLI turns it into exit 2)."""
    try:
        import habitat_sim  # noqa: F401
    except ImportError as e:
        raise ValueError(INSTALL_HINT) from e
    return habitat_sim


def to_habitat(xyz: np.ndarray) -> np.ndarray:
    p = np.asarray(xyz, dtype=np.float64)
    return np.stack([p[..., 0], p[..., 2], -p[..., 1]], -1)


def from_habitat(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    return np.stack([p[..., 0], -p[..., 2], p[..., 1]], -1)


def _gpu_id() -> int:
    if os.environ.get("CUDA_VISIBLE_DEVICES", None) == "":
        return -1
    try:
        import torch

        return 0 if torch.cuda.is_available() else -1
    except Exception:
        return -1


def _sensor_specs(hs, camera):
    specs = []
    for uuid, kind in (("rgb", hs.SensorType.COLOR), ("depth", hs.SensorType.DEPTH)):
        if camera.model == "double_sphere":
            s = hs.FisheyeSensorDoubleSphereSpec()
            s.sensor_model_type = hs.FisheyeSensorModelType.DOUBLE_SPHERE
            s.sensor_subtype = hs.SensorSubType.FISHEYE
            s.xi = float(camera.xi)
            s.alpha = float(camera.alpha)
            s.focal_length = [float(camera.fx), float(camera.fy)]
            s.principal_point_offset = [float(camera.cx), float(camera.cy)]
        elif camera.model == "pinhole":
            s = hs.CameraSensorSpec()
            s.sensor_subtype = hs.SensorSubType.PINHOLE
            s.hfov = math.degrees(2.0 * math.atan(camera.width / (2.0 * camera.fx)))
        else:
            raise ValueError(f"--backend habitat supports double_sphere and pinhole cameras, not {camera.model!r}")
        s.uuid = uuid
        s.sensor_type = kind
        s.resolution = [camera.height, camera.width]
        s.position = [0.0, float(camera.height_m), 0.0]
        s.orientation = [-float(camera.pitch), 0.0, 0.0]
        specs.append(s)
    return specs


def _make_sim(hs, scene_path: str, camera, radius: float):
    sim_cfg = hs.SimulatorConfiguration()
    sim_cfg.scene_id = scene_path
    sim_cfg.gpu_device_id = _gpu_id()
    agent_cfg = hs.agent.AgentConfiguration()
    agent_cfg.sensor_specifications = _sensor_specs(hs, camera)
    sim = hs.Simulator(hs.Configuration(sim_cfg, [agent_cfg]))
    settings = hs.NavMeshSettings()
    settings.set_defaults()
    settings.agent_radius = float(radius)
    sim.recompute_navmesh(sim.pathfinder, settings)
    return sim


class HabitatRenderer:
    """``render_batch`` with the same signature and conventions as ``render.Renderer``."""

    def __init__(self, sim, camera):
        self.sim = sim
        self.camera = camera

    def render_batch(self, poses, camera, floor_z=0.0):
        from habitat_sim.utils.common import quat_from_angle_axis

        hs = require_habitat()
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        fz = np.broadcast_to(np.asarray(floor_z, dtype=np.float64), (len(poses),))
        agent = self.sim.get_agent(0)
        rgbs, depths = [], []
        rays, valid = camera.rays()
        for (x, y, yaw), z in zip(poses, fz):
            st = hs.agent.AgentState()
            st.position = to_habitat(np.array([x, y, z])).astype(np.float32)
            st.rotation = quat_from_angle_axis(yaw - math.pi / 2.0, np.array([0.0, 1.0, 0.0]))
            agent.set_state(st)
            obs = self.sim.get_sensor_observations()
            rgbs.append(np.asarray(obs["rgb"])[..., :3].astype(np.uint8))
            d = np.asarray(obs["depth"], dtype=np.float32)
            if camera.model == "pinhole":
                d = np.where(valid, d / np.maximum(rays[..., 2], 1e-6), 0.0).astype(np.float32)
            depths.append(d)
        return np.stack(rgbs), np.stack(depths)


def read_scene_habitat(source, cfg):
    """Like ``synth.read_scene`` but with habitat-sim for rendering and navigation."""
    from .navgrid import Episode, path_yaw, resample_path
    from .synth import _scene_seed, _trajectory_record, _camera_for

    hs = require_habitat()
    if not source.path:
        raise SourceError(source.key, "--backend habitat needs scene files (mp3d/hm3d); procedural scenes are "
                                      "generated for the embree backend (write them with export_glb first)")
    nav = cfg.get("nav", {})
    radius = float(nav.get("robot_radius_m", 0.17))
    seed = int(cfg.get("seed", 0))
    sseed = _scene_seed(seed, source.key)
    n = int(source.params.get("trajectories", cfg.get("per_scene", 20)))
    spec = {"kind": "mesh", "path": str(source.path), "up": "y"}
    sim = None
    made = 0
    try:
        for k in range(n):
            rng = np.random.default_rng([seed, sseed, k])
            camera = _camera_for(rng, cfg)
            if sim is None:
                sim = _make_sim(hs, str(source.path), camera, radius)
            else:
                sim.close()
                sim = _make_sim(hs, str(source.path), camera, radius)
            pf = sim.pathfinder
            pf.seed(int(rng.integers(1 << 31)))
            ep = None
            for _try in range(int(cfg.get("plan_tries", 10)) * 5):
                a, b = pf.get_random_navigable_point(), pf.get_random_navigable_point()
                path = hs.ShortestPath()
                path.requested_start, path.requested_end = a, b
                if not pf.find_path(path) or path.geodesic_distance < nav.get("min_geodesic_m", 7.5):
                    continue
                pts = from_habitat(np.array([np.asarray(p) for p in path.points]))
                if pts[:, 2].max() - pts[:, 2].min() > nav.get("max_height_range_m", 0.05):
                    continue
                xy = resample_path(pts[:, :2], cfg["spacing_m"])
                clear = [pf.distance_to_closest_obstacle(to_habitat(np.array([x, y, pts[0, 2]])).astype(np.float32),
                                                         1.0) for x, y in xy]
                if min(clear) < radius:
                    continue
                ep = Episode(xy, path_yaw(xy), np.full(len(xy), pts[0, 2]), xy[0], xy[-1],
                             float(path.geodesic_distance), float(pts[0, 2]))
                break
            if ep is None:
                continue
            rend = HabitatRenderer(sim, camera)
            made += 1
            yield _trajectory_record(source, cfg, k, camera, ep, rend, spec, backend="habitat", grid_cfg=nav,
                                     depth_convention="range" if camera.model == "pinhole" else "habitat-fisheye")
    finally:
        if sim is not None:
            sim.close()
    if made == 0:
        raise SourceError(source.path, f"habitat: no trajectory could be planned ({n} tried)")
