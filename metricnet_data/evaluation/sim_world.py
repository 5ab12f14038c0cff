"""The simulator behind the closed loop: an episode's scene, its renderer, camera and navigable grid.

The world scores the disc the episode was planned for (``episode_robot_radius``): a benchmark planned with
``--set nav.robot_radius_m=0.25`` is run with a 0.25 m robot, an imported Habitat episode with its navmesh's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.checks import is_real
from ..store.layout import DatasetError


def resize_camera(camera, width: int, height: int):
    """The same camera rendering a (width, height) image (intrinsics scaled; pixel centres at integers)."""
    from dataclasses import replace

    sx, sy = width / camera.width, height / camera.height
    return replace(
        camera,
        width=int(width),
        height=int(height),
        fx=camera.fx * sx,
        fy=camera.fy * sy,
        cx=(camera.cx + 0.5) * sx - 0.5,
        cy=(camera.cy + 0.5) * sy - 0.5,
    )


@dataclass(frozen=True)
class ObservationSpec:
    """How closed-loop observations are made, to match the frames a checkpoint trained on (train/eval parity).

    ``size`` (width, height) or None (the episode camera's own size); ``antialias`` the renderer's edge
    supersampling; ``jpeg_quality`` a JPEG round trip at that quality (0: none), as ``synth`` stores frames."""

    size: tuple[int, int] | None = None
    antialias: bool = True
    jpeg_quality: int = 90

    def describe(self) -> str:
        s = f"{self.size[0]}x{self.size[1]}" if self.size else "the episode camera's size"
        return f"{s}, anti-aliasing {'on' if self.antialias else 'off'}, JPEG q{self.jpeg_quality or 'none'}"


def training_observations(run_dirs) -> tuple[ObservationSpec | None, list[str]]:
    """The ObservationSpec the checkpoints in ``run_dirs`` trained on (meta ``observations``), and notes.

    None when no checkpoint records synthetic frames (the oracle, or models trained on real data only)."""
    from ..models.io import checkpoint as ckpt

    specs, notes = [], []
    for run in run_dirs:
        try:
            o = ckpt.read_meta(ckpt.latest_checkpoint(run)).observations or {}
        except Exception:  # an unreadable run folder fails later with its own message
            continue
        if o.get("synthetic"):
            specs.append((str(run), ObservationSpec(tuple(int(v) for v in o["image_size"]), bool(o["antialias"]),
                                                    int(o["jpeg_quality"]))))
    if not specs:
        return None, notes
    first = specs[0][1]
    for run, sp in specs[1:]:
        if sp != first:
            notes.append(f"{run} trained on {sp.describe()}, {specs[0][0]} on {first.describe()}; rendering the "
                         "latter's")
    return first, notes


def observation_size(camera, render_size) -> tuple[int, int] | None:
    """The rendered observation's (width, height).

    An int S keeps the episode camera's aspect ratio with the shorter side S (a uniformly scaled camera), so the
    policies and MetricNet see what their training frames showed after the same 4:3 crop; a (width, height)
    tuple is taken as given (intrinsics scaled per axis); None or 0 renders at the camera's own size."""
    if isinstance(render_size, ObservationSpec):
        render_size = render_size.size
    if not render_size:
        return None
    if isinstance(render_size, (tuple, list)):
        return int(render_size[0]), int(render_size[1])
    f = float(render_size) / min(camera.width, camera.height)
    return max(1, int(round(camera.width * f))), max(1, int(round(camera.height * f)))


def _nav_cfg(attrs: dict) -> dict | None:
    """The navigation settings the episode was planned with (``synth --purpose benchmark`` and ``import
    episodes`` record them under ``episode.nav``); None: the navigation defaults."""
    ep = attrs.get("episode")
    if isinstance(ep, dict) and isinstance(ep.get("nav"), dict):
        return ep["nav"]
    return None


def episode_robot_radius(attrs: dict) -> float:
    """The robot radius (m) a benchmark episode was planned for, from its trajectory attributes.

    ``episode.robot_radius_m`` (what ``synth --purpose benchmark`` and ``import episodes`` record), else the
    ``robot_radius_m`` of the navigation settings it was planned with, else ``core.robot.ROBOT_RADIUS_M`` (the
    navigation defaults'). ValueError, naming the value, when it is not a radius the grid supports or the two
    records disagree (a crafted episode)."""
    from ..sim.navgrid import NAV_BOUNDS, check_nav

    nav = _nav_cfg(attrs)
    radius = check_nav(nav)["robot_radius_m"]
    ep = attrs.get("episode")
    if isinstance(ep, dict) and "robot_radius_m" in ep:
        v = ep["robot_radius_m"]
        lo, hi = NAV_BOUNDS["robot_radius_m"]
        if not is_real(v, lo, hi):
            raise ValueError(f"episode.robot_radius_m = {v!r}: must be a number in [{lo}, {hi}] metres")
        if isinstance(nav, dict) and "robot_radius_m" in nav and float(v) != radius:
            raise ValueError(f"episode.robot_radius_m = {v!r} but its nav.robot_radius_m = {radius!r}: which robot "
                             "was it planned for?")
        radius = float(v)
    return float(radius)


class SimWorld:
    """``render(x, y, yaw)`` and ``collides(x, y)`` for one episode; ``occupancy()`` for plots.

    Collisions are the navigable grid's: a disc of ``robot_radius`` (the episode's, ``episode_robot_radius``) whose
    centre is closer than that to the mesh cross-sections (walls, furniture between the floor clearance and the
    robot's height) or off the floor.
    """

    def __init__(self, episode, render_size: int | tuple[int, int] | None = (96, 96), scene=None):
        from ..sim.camera import Camera
        from ..sim.navgrid import build_navgrids
        from ..sim.render import Renderer
        from ..sim.scenes import load_scene

        self.episode = episode
        try:  # ``scene``: the episode's scene already built (the Ray executor sends it through the object store)
            self.scene = scene if scene is not None else load_scene(episode.scene)
        except (FileNotFoundError, ValueError) as e:
            raise DatasetError(f"episode {episode.episode_id}: cannot rebuild its scene ({e})") from e
        obs = render_size if isinstance(render_size, ObservationSpec) else ObservationSpec(
            size=None, antialias=False, jpeg_quality=0)
        self.observation = obs
        self.renderer = Renderer(self.scene, threads=1, antialias=obs.antialias)
        grids = build_navgrids(self.scene, _nav_cfg(episode.attrs), renderer=self.renderer)
        if not grids:
            raise DatasetError(f"episode {episode.episode_id}: the scene has no navigable floor")
        self.grid = self._grid_for(grids, episode)
        cam = Camera.from_dict(episode.camera) if episode.camera else Camera()
        self.native_camera = cam
        size = observation_size(cam, render_size)
        self.camera = resize_camera(cam, *size) if size else cam
        self.robot_radius = episode_robot_radius(episode.attrs)

    @staticmethod
    def _grid_for(grids, episode):
        level = episode.attrs.get("level_z", episode.attrs.get("floor_z"))
        if level is not None:
            return min(grids, key=lambda g: abs(g.level_z - float(level)))
        x, y = float(episode.start[0]), float(episode.start[1])
        on = [g for g in grids if np.isfinite(g.floor_height(x, y)) and g.clearance(x, y) > 0]
        return on[0] if on else grids[0]

    def floor_z(self, x: float, y: float) -> float:
        return float(self.grid.floor_height(x, y))

    def render(self, x: float, y: float, yaw: float):
        rgb, depth = self.renderer.render(x, y, yaw, self.camera, floor_z=self.floor_z(x, y))
        q = int(self.observation.jpeg_quality)
        if q:  # the JPEG round trip every synthetic training frame went through
            import cv2

            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]), [int(cv2.IMWRITE_JPEG_QUALITY), q])
            rgb = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
        return rgb, depth

    def collides(self, x: float, y: float) -> bool:
        return bool(self.grid.collides(x, y, self.robot_radius))

    def collides_many(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return np.asarray(self.grid.collides(xy[:, 0], xy[:, 1], self.robot_radius), dtype=bool).reshape(-1)

    def occupancy(self):
        """(clearance (H=ny, W=nx) metres, rows along y; (x0, y0) lower-left corner; cell size) for top-down plots.

        0 where the robot centre cannot be (obstacle cells, off the floor)."""
        g = self.grid
        clear = np.where(np.isfinite(g.floor), g.cell_clearance, 0.0)
        return clear.T, (float(g.origin[0] - g.cell / 2), float(g.origin[1] - g.cell / 2)), float(g.cell)
