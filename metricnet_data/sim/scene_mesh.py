"""The scene type (``Scene``: a z-up triangle mesh in metres with one RGB colour per face and the spec that
re-creates it) and ``MeshBuilder``, the boxes-and-quads builder the procedural generator draws with."""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Scene:
    vertices: np.ndarray  # (V, 3) float64, z-up metres
    faces: np.ndarray  # (F, 3) int64
    face_colors: np.ndarray  # (F, 3) uint8 RGB
    spec: dict = field(default_factory=dict)
    name: str = ""

    @property
    def bounds(self) -> np.ndarray:
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    @property
    def num_faces(self) -> int:
        return len(self.faces)

    def mesh(self):
        """A trimesh.Trimesh view (vertices not merged, face colours attached)."""
        import trimesh

        m = trimesh.Trimesh(self.vertices, self.faces, process=False)
        m.visual.face_colors = np.concatenate([self.face_colors, np.full((len(self.faces), 1), 255, np.uint8)], 1)
        return m

    def face_normals(self) -> np.ndarray:
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        ln = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.where(ln > 0, ln, 1.0)

    def digest(self) -> str:
        h = hashlib.sha256()
        for a in (self.vertices[self.faces].astype(np.float32), self.face_colors):  # independent of vertex sharing
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]


BOX_CORNERS = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)


# outward-facing triangles of the unit cube with corners indexed as x*4 + y*2 + z
BOX_FACES = np.array([
    [0, 1, 3], [0, 3, 2],  # x = 0
    [4, 6, 7], [4, 7, 5],  # x = 1
    [0, 4, 5], [0, 5, 1],  # y = 0
    [2, 3, 7], [2, 7, 6],  # y = 1
    [0, 2, 6], [0, 6, 4],  # z = 0
    [1, 5, 7], [1, 7, 3],  # z = 1
], dtype=np.int64)


class MeshBuilder:
    """Collects triangles with colours; every piece is a closed solid or a one-sided quad."""

    def __init__(self):
        self.verts: list[np.ndarray] = []
        self.faces: list[np.ndarray] = []
        self.colors: list[np.ndarray] = []
        self.n = 0

    def add(self, v: np.ndarray, f: np.ndarray, color) -> None:
        c = np.asarray(color, dtype=np.float64).reshape(-1, 3)
        c = np.broadcast_to(c, (len(f), 3)) if len(c) == 1 else c
        self.verts.append(v)
        self.faces.append(f + self.n)
        self.colors.append(np.clip(np.rint(c), 0, 255).astype(np.uint8))
        self.n += len(v)

    def box(self, lo, hi, color, yaw: float = 0.0) -> None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        v = lo + BOX_CORNERS * (hi - lo)
        if yaw:
            c = 0.5 * (lo + hi)
            cs, sn = math.cos(yaw), math.sin(yaw)
            xy = v[:, :2] - c[:2]
            v = v.copy()
            v[:, 0] = c[0] + cs * xy[:, 0] - sn * xy[:, 1]
            v[:, 1] = c[1] + sn * xy[:, 0] + cs * xy[:, 1]
        self.add(v, BOX_FACES, color)

    def cylinder(self, cx, cy, z0, z1, r, color, sections: int = 12) -> None:
        a = np.arange(sections) * (2 * math.pi / sections)
        ring = np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], 1)
        v = np.concatenate([np.c_[ring, np.full(sections, z0)], np.c_[ring, np.full(sections, z1)],
                            [[cx, cy, z0], [cx, cy, z1]]])
        i = np.arange(sections)
        j = (i + 1) % sections
        side = np.concatenate([np.stack([i, j, sections + j], 1), np.stack([i, sections + j, sections + i], 1)])
        bottom = np.stack([np.full(sections, 2 * sections), j, i], 1)
        top = np.stack([np.full(sections, 2 * sections + 1), sections + i, sections + j], 1)
        self.add(v, np.concatenate([side, bottom, top]), color)

    def tiled_quad(self, x0, y0, x1, y1, z, tile, colors_fn, up: bool = True) -> None:
        """A horizontal rectangle cut into tiles; colors_fn(ix, iy) -> (n, 3) colours per tile."""
        nx = max(1, int(round((x1 - x0) / tile)))
        ny = max(1, int(round((y1 - y0) / tile)))
        xs = np.linspace(x0, x1, nx + 1)
        ys = np.linspace(y0, y1, ny + 1)
        ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        ix, iy = ix.ravel(), iy.ravel()
        a = np.c_[xs[ix], ys[iy]]
        b = np.c_[xs[ix + 1], ys[iy]]
        c = np.c_[xs[ix + 1], ys[iy + 1]]
        d = np.c_[xs[ix], ys[iy + 1]]
        n = len(ix)
        v = np.concatenate([a, b, c, d])
        v = np.c_[v, np.full(len(v), z)]
        k = np.arange(n)
        if up:
            f = np.concatenate([np.stack([k, n + k, 2 * n + k], 1), np.stack([k, 2 * n + k, 3 * n + k], 1)])
        else:
            f = np.concatenate([np.stack([k, 2 * n + k, n + k], 1), np.stack([k, 3 * n + k, 2 * n + k], 1)])
        col = np.asarray(colors_fn(ix, iy), dtype=np.float64)
        self.add(v, f, np.concatenate([col, col]))

    def build(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        v = np.concatenate(self.verts).astype(np.float32).astype(np.float64)  # float32-exact: glb round trip
        return v, np.concatenate(self.faces), np.concatenate(self.colors)
