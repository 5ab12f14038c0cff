"""One object for closed-loop use: a scene, its renderer and the navigable grid of one floor.

``World.from_episode(episode)`` re-creates exactly what ``synth --purpose benchmark`` used (the ``episode``
attribute of a stored trajectory, parsed from JSON): same scene (procedural seed + params or mesh path), same
navigation settings, the floor the episode is on.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from ..core.robot import ROBOT_RADIUS_M
from .camera import Camera
from .navgrid import NavGrid, build_navgrids
from .render import Renderer
from .scene_mesh import Scene
from .scenes import load_scene


@dataclass
class World:
    scene: Scene
    renderer: Renderer
    grid: NavGrid

    @classmethod
    def open(cls, spec_or_path, nav: dict | None = None, level_z: float | None = None, *, antialias: bool = True,
             threads: int | None = None) -> "World":
        scene = load_scene(spec_or_path)
        renderer = Renderer(scene, antialias=antialias, threads=threads)
        grids = build_navgrids(scene, nav, renderer)
        if not grids:
            raise ValueError(f"{scene.spec}: no navigable floor in this scene")
        grid = grids[0] if level_z is None else min(grids, key=lambda g: abs(g.level_z - level_z))
        return cls(scene, renderer, grid)

    @classmethod
    def from_episode(cls, episode, **kw) -> "World":
        ep = json.loads(episode) if isinstance(episode, (str, bytes)) else episode
        return cls.open(ep["scene"], ep.get("nav"), ep.get("floor_z"), **kw)

    def render(self, x: float, y: float, yaw: float, camera: Camera):
        """(rgb uint8 (H, W, 3), depth float32 (H, W) range in metres) at a robot pose on this floor."""
        return self.renderer.render(x, y, yaw, camera, floor_z=self.grid.floor_height(x, y))

    def render_batch(self, poses, camera: Camera):
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        return self.renderer.render_batch(poses, camera, floor_z=self.grid.floor_height(poses[:, 0], poses[:, 1]))

    def clearance(self, x, y):
        return self.grid.clearance(x, y)

    def collides(self, x, y, radius: float = ROBOT_RADIUS_M):
        return self.grid.collides(x, y, radius)
