"""CPU ray-casting renderer (trimesh's embreex binding): one ray per pixel, exact for every camera model.

``Renderer(scene).render_batch(poses, camera)`` renders many robot poses in one call; rays of several frames go to
Embree together, and frames are spread over threads (Embree releases the GIL). Colours are the scene's face
colours lit by two fixed directional lights plus ambient (precomputed per face, so shading is one table lookup).
Depth is *range* along each ray in metres (see ``camera.py``); 0 where there is no measurement.

Anti-aliasing (``antialias=True``): pixels on a triangle boundary (their face differs from a 4-neighbour's) are
re-cast with 4 sub-pixel rays and averaged; typically 5-15% of the pixels, so it costs far less than 4x.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from .camera import Camera
from .scenes import Scene

BACKGROUND = (0, 0, 0)
_FRAME_RAYS = 1 << 16  # rays sent to Embree per call (several small frames are grouped to reach it)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def shade_faces(scene: Scene, ambient: float = 0.38) -> np.ndarray:
    """(F + 1, 3) uint8: lit colour per face and the background in the last row (index -1 = miss)."""
    n = scene.face_normals()
    l1 = np.array([0.35, 0.25, 0.9])
    l1 /= np.linalg.norm(l1)
    l2 = np.array([-0.8, 0.55, 0.2])
    l2 /= np.linalg.norm(l2)
    k = ambient + (1.0 - ambient) * (0.62 * np.abs(n @ l1) + 0.38 * np.abs(n @ l2))
    lit = np.clip(scene.face_colors.astype(np.float64) * k[:, None], 0, 255)
    return np.concatenate([np.rint(lit).astype(np.uint8), np.array([BACKGROUND], np.uint8)])


class Renderer:
    """Renders RGB and range depth of ``scene`` from robot poses (x, y, yaw) with a ``Camera``."""

    def __init__(self, scene: Scene, *, antialias: bool = False, threads: int | None = None, ambient: float = 0.38):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.scene = scene
        self.antialias = bool(antialias)
        self.threads = max(1, int(threads if threads else (os.cpu_count() or 1)))
        self.origin = np.floor(scene.bounds.mean(axis=0))  # float32 precision around the scene centre
        self._embree = rtcore_scene.EmbreeScene()
        self._mesh = TriangleMesh(scene=self._embree,
                                  vertices=(scene.vertices - self.origin).astype(np.float32),
                                  indices=np.ascontiguousarray(scene.faces, dtype=np.int32))
        self.lut = shade_faces(scene, ambient)
        self._ray_cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._pool = ThreadPoolExecutor(self.threads) if self.threads > 1 else None

    def close(self):
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass

    # ------------------------------------------------------------------ rays
    def _camera_rays(self, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
        """(P, 3) float32 robot-frame directions of the valid pixels and their flat pixel indices."""
        import json

        key = json.dumps(camera.to_dict(), sort_keys=True)
        hit = self._ray_cache.get(key)
        if hit is None:
            d, valid = camera.rays()
            idx = np.flatnonzero(valid.ravel())
            dr = (d.reshape(-1, 3)[idx] @ camera.robot_from_camera().T).astype(np.float32)
            hit = (dr, idx)
            if len(self._ray_cache) > 32:
                self._ray_cache.clear()
            self._ray_cache[key] = hit
        return hit

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World-frame rays (N, 3) -> (face index or -1, range in metres; inf for a miss). Directions must be unit."""
        o = np.ascontiguousarray(np.asarray(origins, dtype=np.float64) - self.origin, dtype=np.float32)
        d = np.ascontiguousarray(directions, dtype=np.float32)
        res = self._embree.run(o, d, output=1)
        prim = np.asarray(res["primID"], dtype=np.int64)
        dist = np.where(prim >= 0, np.asarray(res["tfar"], dtype=np.float64), np.inf)
        return prim, dist

    # ------------------------------------------------------------------ rendering
    def render(self, x: float, y: float, yaw: float, camera: Camera, floor_z: float = 0.0):
        """One frame: (rgb uint8 (H, W, 3), depth float32 (H, W) range in metres, 0 = none)."""
        rgb, depth = self.render_batch(np.array([[x, y, yaw]], dtype=np.float64), camera, floor_z=floor_z)
        return rgb[0], depth[0]

    def render_batch(self, poses, camera: Camera, floor_z=0.0):
        """Poses (N, 3) of (x, y, yaw) -> rgb (N, H, W, 3) uint8 and depth (N, H, W) float32 (range, metres).

        ``floor_z``: floor height under each pose (scalar or (N,)), the camera is ``camera.height_m`` above it.
        """
        poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
        n = len(poses)
        fz = np.broadcast_to(np.asarray(floor_z, dtype=np.float64), (n,))
        H, W = camera.height, camera.width
        rgb = np.zeros((n, H * W, 3), np.uint8)
        rgb[:] = BACKGROUND
        depth = np.zeros((n, H * W), np.float32)
        if n == 0:
            return rgb.reshape(n, H, W, 3), depth.reshape(n, H, W)
        dirs, idx = self._camera_rays(camera)
        per_call = max(1, _FRAME_RAYS // max(1, len(idx)))
        groups = [list(range(i, min(n, i + per_call))) for i in range(0, n, per_call)]

        def work(frames):
            self._render_frames(frames, poses, fz, camera, dirs, idx, rgb, depth)

        if self._pool is None or len(groups) == 1:
            for g in groups:
                work(g)
        else:
            list(self._pool.map(work, groups))
        return rgb.reshape(n, H, W, 3), depth.reshape(n, H, W)

    def _render_frames(self, frames, poses, fz, camera, dirs, idx, rgb, depth):
        P = len(idx)
        k = len(frames)
        d_all = np.empty((k, P, 3), np.float32)
        o_all = np.empty((k, P, 3), np.float32)
        for j, f in enumerate(frames):
            x, y, yaw = poses[f]
            rz = _rot_z(yaw).astype(np.float32)
            np.matmul(dirs, rz.T, out=d_all[j])
            o_all[j] = (np.array([x, y, fz[f] + camera.height_m]) - self.origin).astype(np.float32)
        res = self._embree.run(o_all.reshape(-1, 3), d_all.reshape(-1, 3), output=1)
        prim = np.asarray(res["primID"]).reshape(k, P)
        tfar = np.asarray(res["tfar"], dtype=np.float32).reshape(k, P)
        for j, f in enumerate(frames):
            pj = prim[j]
            rgb[f, idx] = self.lut[pj]
            depth[f, idx] = np.where(pj >= 0, tfar[j], np.float32(0.0))
            if self.antialias:
                self._antialias(f, pj, poses[f], fz[f], camera, idx, rgb)

    def _antialias(self, f, prim_valid, pose, fz, camera, idx, rgb):
        H, W = camera.height, camera.width
        pid = np.full(H * W, -2, np.int64)
        pid[idx] = prim_valid
        pid = pid.reshape(H, W)
        edge = np.zeros((H, W), bool)
        dh = pid[:, 1:] != pid[:, :-1]
        dv = pid[1:, :] != pid[:-1, :]
        edge[:, 1:] |= dh
        edge[:, :-1] |= dh
        edge[1:, :] |= dv
        edge[:-1, :] |= dv
        edge &= pid != -2
        rows, cols = np.nonzero(edge)
        if len(rows) == 0:
            return
        offs = np.array([[-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25]])
        u = cols[:, None] + offs[None, :, 0]
        v = rows[:, None] + offs[None, :, 1]
        d, ok = camera.rays_at(u, v)
        x, y, yaw = pose
        rot = _rot_z(yaw) @ camera.robot_from_camera()
        dw = (d.reshape(-1, 3) @ rot.T).astype(np.float32)
        o = np.broadcast_to((np.array([x, y, fz + camera.height_m]) - self.origin).astype(np.float32), dw.shape)
        res = self._embree.run(np.ascontiguousarray(o), np.ascontiguousarray(dw), output=0)
        p = np.asarray(res).reshape(-1, 4)
        p = np.where(ok, p, -1)
        col = self.lut[p].astype(np.uint16).sum(axis=1)
        rgb[f, rows * W + cols] = ((col + 2) // 4).astype(np.uint8)
