"""``--backend habitat``: render and navigate with habitat-sim when it imports (it is optional; conda only).

What it does per scene (habitat-sim semantics as read from its source, v0.2.3 to v0.3.x):

* **Up axis.** habitat-sim loads a bare ``.glb`` as z-up (gravity -Z, the Matterport3D convention: stage ``up``
  [0, 0, 1], ``front`` [0, 1, 0]) and rotates it into its y-up world. The pipeline's ``scene_up`` says what the
  file is: ``z`` (MP3D / HM3D scans, and ``export_procedural``'s files; the default for both layouts) loads the
  file as is; ``y`` (glTF convention, our ``export_glb`` scenes) loads
  it through a stage config with ``up`` [0, 1, 0], ``front`` [0, 0, -1], i.e. unrotated. Either way our coordinates
  are exactly those of ``load_scene(path, up=scene_up)``, and the recorded scene spec says ``up: scene_up``, so the
  embree backend re-creates the same frame.
* **Navigation.** The navmesh is recomputed for ``robot_radius_m + margin_m`` (the clearance the embree grid asks
  for). Recast rounds the radius up to a whole number of cells (``cell_size`` 0.05 m: 0.17 becomes 0.20, 0.22
  becomes 0.25); the radius in effect is recorded. Paths already keep that clearance (the navmesh is shrunk by it;
  path corners lie on its boundary, where ``distance_to_closest_obstacle`` is about 0), so no clearance test is
  repeated. Start and goal are drawn from the largest navmesh island (``island_index``; habitat-sim >= 0.2.3),
  with a geodesic of at least ``nav.min_geodesic_m`` and a height range of at most ``nav.max_height_range_m``.
* **Cameras.** Double sphere: ``FisheyeSensorDoubleSphereSpec`` with focal (fx, fy) and principal point
  ``[cx + 0.5, H - 0.5 - cy]`` (habitat's shader works in OpenGL window coordinates: pixel centres at +0.5, rows
  from the bottom). Pinhole: ``CameraSensorSpec`` with the horizontal FOV; it has square pixels and a centred
  principal point, so fy is set to fx (recorded in the camera) and an off-centre principal point is refused.
* **Depth.** Stored as range, like the embree backend: pinhole depth is z-depth, divided by the ray's z; the fisheye
  sensor samples a cube-map depth texture, whose value is the planar depth of the cube face the ray hits, i.e.
  range x max(|r_x|, |r_y|, |r_z|) for the unit ray r, so it is divided by that. Pixels outside ``max_fov_deg`` (or
  outside the model's image) are masked as the embree backend does: background colour and depth 0.
* **GL context.** ``gpu_device_id`` is the CUDA device when one is visible, else -1, which only the headless (EGL)
  build of habitat-sim accepts (with Mesa EGL on a host without a GPU); a GLX build needs device 0 and a DISPLAY.
  ``METRICNET_HABITAT_GPU=<id>`` overrides the choice.

Frames: Habitat's world is y-up with the agent looking along -z; we convert to our z-up robot frame with
(x, y, z) = (x_h, -z_h, y_h) and yaw psi <-> a rotation of psi - pi/2 about Habitat's +y.

This module is never imported unless ``--backend habitat`` is chosen.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..core.trajectory import SourceError
from .habitat_frame import from_habitat, habitat_principal_point, to_habitat

INSTALL_HINT = ("habitat-sim is not installed (it has no PyPI wheel): install its headless build with conda, e.g. "
                "`conda install habitat-sim withbullet headless -c conda-forge -c aihabitat` (a host without a GPU "
                "also needs Mesa EGL, e.g. `apt install libegl1 libegl-mesa0`), or use --backend embree")

RECAST_CELL_M = 0.05  # NavMeshSettings.cell_size default


def require_habitat():
    """The habitat_sim module, or a ValueError with the install instructions (the CLI turns it into exit 2)."""
    try:
        import habitat_sim  # noqa: F401
    except ImportError as e:
        raise ValueError(INSTALL_HINT) from e
    return habitat_sim


def effective_navmesh_radius(radius: float, cell: float = RECAST_CELL_M) -> float:
    """The agent radius Recast really erodes by: rounded up to whole cells (0.17 m -> 0.20 m at 0.05 m cells)."""
    return math.ceil(float(radius) / cell - 1e-9) * cell


def fisheye_principal_point(camera) -> list[float]:
    """Our (cx, cy) (pixel centres at integers, rows down) -> habitat's principal_point_offset (GL window coords)."""
    return habitat_principal_point(camera.cx, camera.cy, camera.height)


def cube_depth_to_range(depth: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Cube-map planar depth (the hit face's axis distance) -> range along the unit rays (H, W, 3)."""
    m = np.abs(rays).max(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(m > 1e-9, np.asarray(depth, dtype=np.float64) / m, 0.0)


def habitat_camera(camera):
    """The camera habitat can render: pinhole gets square pixels (fy = fx); an off-centre pinhole is refused."""
    if camera.model == "double_sphere":
        return camera
    if camera.model != "pinhole":
        raise ValueError(f"--backend habitat supports double_sphere and pinhole cameras, not {camera.model!r}")
    if abs(camera.cx - (camera.width - 1) / 2.0) > 1e-6 or abs(camera.cy - (camera.height - 1) / 2.0) > 1e-6:
        raise ValueError("--backend habitat: a pinhole CameraSensorSpec has its principal point at the image centre; "
                         f"cx={camera.cx}, cy={camera.cy} for {camera.width}x{camera.height} cannot be rendered")
    if abs(camera.fy - camera.fx) <= 1e-9:
        return camera
    extra = dict(camera.extra, habitat=f"fy {camera.fy:.4f} set to fx (CameraSensorSpec has square pixels)")
    return replace(camera, fy=camera.fx, extra=extra)


def _gpu_id() -> int:
    override = os.environ.get("METRICNET_HABITAT_GPU")
    if override not in (None, ""):
        return int(override)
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
            s.principal_point_offset = fisheye_principal_point(camera)
        else:
            s = hs.CameraSensorSpec()
            s.sensor_subtype = hs.SensorSubType.PINHOLE
            s.hfov = math.degrees(2.0 * math.atan(camera.width / (2.0 * camera.fx)))
        s.uuid = uuid
        s.sensor_type = kind
        s.resolution = [camera.height, camera.width]
        s.position = [0.0, float(camera.height_m), 0.0]
        s.orientation = [-float(camera.pitch), 0.0, 0.0]
        specs.append(s)
    return specs


def scene_id_for(path: Path, up: str, workdir: Path) -> str:
    """What to pass as ``scene_id``: the .glb itself for a z-up file, else a stage config that keeps it unrotated."""
    if up == "z":
        return str(path)
    if up != "y":
        raise ValueError(f"scene_up must be 'y' or 'z', got {up!r}")
    cfg = workdir / (path.name.split(".")[0] + ".stage_config.json")
    cfg.write_text(json.dumps({"render_asset": str(Path(path).resolve()), "up": [0.0, 1.0, 0.0],
                               "front": [0.0, 0.0, -1.0]}, indent=1))
    return str(cfg)


def _make_sim(hs, scene_id: str, camera, radius: float):
    sim_cfg = hs.SimulatorConfiguration()
    sim_cfg.scene_id = scene_id
    sim_cfg.gpu_device_id = _gpu_id()
    agent_cfg = hs.agent.AgentConfiguration()
    agent_cfg.sensor_specifications = _sensor_specs(hs, camera)
    sim = hs.Simulator(hs.Configuration(sim_cfg, [agent_cfg]))
    settings = hs.NavMeshSettings()
    settings.set_defaults()
    settings.agent_radius = float(radius)
    sim.recompute_navmesh(sim.pathfinder, settings)
    return sim


def largest_island(pf) -> int:
    """Index of the navmesh island with the largest area (-1: the whole navmesh, for habitat-sim without islands)."""
    n = int(getattr(pf, "num_islands", 0) or 0)
    if n <= 1 or not hasattr(pf, "island_area"):
        return -1 if n == 0 else 0
    return int(np.argmax([float(pf.island_area(i)) for i in range(n)]))


class HabitatRenderer:
    """``render_batch`` with the same signature and conventions as ``render.Renderer``."""

    def __init__(self, sim, camera):
        self.sim = sim
        self.camera = camera

    def render_batch(self, poses, camera, floor_z=0.0):
        from habitat_sim.utils.common import quat_from_angle_axis

        from .render import BACKGROUND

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
            rgb = np.asarray(obs["rgb"])[..., :3].astype(np.uint8).copy()
            d = np.asarray(obs["depth"], dtype=np.float64)
            if camera.model == "pinhole":
                with np.errstate(divide="ignore", invalid="ignore"):
                    d = np.where(rays[..., 2] > 1e-9, d / rays[..., 2], 0.0)
            else:
                d = cube_depth_to_range(d, rays)
            ok = valid & np.isfinite(d) & (d > 0)
            rgb[~valid] = BACKGROUND
            rgbs.append(rgb)
            depths.append(np.where(ok, d, 0.0).astype(np.float32))
        return np.stack(rgbs), np.stack(depths)


def read_scene_habitat(source, cfg):
    """Like ``synth.read_scene`` but with habitat-sim for rendering and navigation."""
    from .navgrid import DEFAULT_NAV, Episode, path_yaw, resample_path
    from .recording import camera_for, scene_seed, trajectory_record

    hs = require_habitat()
    if not source.path:
        raise SourceError(source.key, "--backend habitat needs scene files (mp3d/hm3d); procedural scenes are "
                                      "generated for the embree backend (write them with export_glb first)")
    nav = dict(cfg.get("nav", {}))
    radius = (float(nav.get("robot_radius_m", DEFAULT_NAV["robot_radius_m"]))
              + float(nav.get("margin_m", DEFAULT_NAV["margin_m"])))
    nav["habitat_navmesh_radius_m"] = effective_navmesh_radius(radius)
    up = str(cfg.get("scene_up") or "z")  # synthesize resolves null to the layout's default (z for mp3d, hm3d)
    seed = int(cfg.get("seed", 0))
    sseed = scene_seed(seed, source.key)
    n = int(source.params.get("trajectories", cfg.get("per_scene", 20)))
    spec = {"kind": "mesh", "path": str(Path(source.path).resolve()), "up": up}
    sim = None
    made = 0
    reasons: dict[str, int] = {}
    with tempfile.TemporaryDirectory(prefix="metricnet-habitat-") as work:
        try:
            scene_id = scene_id_for(Path(source.path), up, Path(work))
        except ValueError as e:
            raise SourceError(source.path, str(e)) from e
        try:
            for k in range(n):
                rng = np.random.default_rng([seed, sseed, k])
                try:
                    camera = habitat_camera(camera_for(rng, cfg))
                except ValueError as e:
                    raise SourceError(source.path, str(e)) from e
                if sim is not None:
                    sim.close()
                sim = _make_sim(hs, scene_id, camera, radius)
                pf = sim.pathfinder
                pf.seed(int(rng.integers(1 << 31)))
                island = largest_island(pf)
                ep = None
                for _try in range(int(cfg.get("plan_tries", 10)) * 5):
                    if island >= 0:
                        a = pf.get_random_navigable_point(island_index=island)
                        b = pf.get_random_navigable_point(island_index=island)
                    else:
                        a, b = pf.get_random_navigable_point(), pf.get_random_navigable_point()
                    path = hs.ShortestPath()
                    path.requested_start, path.requested_end = a, b
                    if not pf.find_path(path):
                        reasons["no path"] = reasons.get("no path", 0) + 1
                        continue
                    if path.geodesic_distance < nav.get("min_geodesic_m", 7.5):
                        reasons["too short"] = reasons.get("too short", 0) + 1
                        continue
                    pts = from_habitat(np.array([np.asarray(p) for p in path.points]))
                    if pts[:, 2].max() - pts[:, 2].min() > nav.get("max_height_range_m", 0.05):
                        reasons["not flat (stairs, or scene_up wrong)"] = reasons.get(
                            "not flat (stairs, or scene_up wrong)", 0) + 1
                        continue
                    xy = resample_path(pts[:, :2], cfg["spacing_m"])
                    ep = Episode(xy, path_yaw(xy), np.full(len(xy), pts[0, 2]), xy[0], xy[-1],
                                 float(path.geodesic_distance), float(pts[0, 2]), "navmesh")
                    break
                if ep is None:
                    continue
                rend = HabitatRenderer(sim, camera)
                made += 1
                yield trajectory_record(source, cfg, k, camera, ep, rend, spec, backend="habitat", grid_cfg=nav,
                                         depth_convention="range")
        finally:
            if sim is not None:
                sim.close()
    if made == 0:
        why = ", ".join(f"{r}: {c}" for r, c in sorted(reasons.items())) or "none"
        raise SourceError(source.path, f"habitat: no trajectory could be planned ({n} tried; rejections {why}; "
                                       f"scene_up is {up!r}: MP3D/HM3D scans are z-up, glTF exports y-up)")
