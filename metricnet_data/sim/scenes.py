"""Indoor scenes: a seeded procedural generator and a loader for .glb files (procedural, Matterport3D, HM3D).

Every ``Scene`` is z-up in metres (x, y on the floor, z up), with one RGB colour per triangle. glTF files are
y-up (Habitat's convention too); ``load_scene`` turns them into z-up with (x, y, z) = (x_gl, -z_gl, y_gl) and
``export_glb`` writes the inverse, so procedural scenes round-trip through the same loader as real scans.

``Scene.spec`` re-creates the scene anywhere: ``{"kind": "procedural", "seed": s, "generator": ..., "params": {...}}``
or ``{"kind": "mesh", "path": "/abs/file.glb", "up": "y"}``; ``load_scene(spec)`` accepts either.
"""

from __future__ import annotations

import copy
import hashlib
import io
import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

GENERATOR = "rooms-v1"

DEFAULT_PARAMS = {
    "size_m": [11.0, 17.0],  # footprint side lengths, uniform
    "wall_height_m": [2.4, 3.0],
    "wall_thickness_m": 0.12,
    "min_room_m": 2.6,
    "max_room_area_m2": 30.0,  # regions larger than this are always split
    "door_width_m": [0.95, 1.5],
    "door_height_m": 2.05,
    "corridor_probability": 0.35,
    "corridor_width_m": [1.3, 2.0],
    "furniture_per_room": [1, 5],
    "clutter_per_room": [0, 5],
    "tile_m": [0.4, 1.0],
    "wall_panel_m": [0.6, 1.6],
}

# z-up <-> y-up (glTF / Habitat)
_ZUP_FROM_YUP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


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


# ---------------------------------------------------------------------------------------------- geometry pieces
_BOX_CORNERS = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
# outward-facing triangles of the unit cube with corners indexed as x*4 + y*2 + z
_BOX_FACES = np.array([
    [0, 1, 3], [0, 3, 2],  # x = 0
    [4, 6, 7], [4, 7, 5],  # x = 1
    [0, 4, 5], [0, 5, 1],  # y = 0
    [2, 3, 7], [2, 7, 6],  # y = 1
    [0, 2, 6], [0, 6, 4],  # z = 0
    [1, 5, 7], [1, 7, 3],  # z = 1
], dtype=np.int64)


class _Builder:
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
        v = lo + _BOX_CORNERS * (hi - lo)
        if yaw:
            c = 0.5 * (lo + hi)
            cs, sn = math.cos(yaw), math.sin(yaw)
            xy = v[:, :2] - c[:2]
            v = v.copy()
            v[:, 0] = c[0] + cs * xy[:, 0] - sn * xy[:, 1]
            v[:, 1] = c[1] + sn * xy[:, 0] + cs * xy[:, 1]
        self.add(v, _BOX_FACES, color)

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


# ---------------------------------------------------------------------------------------------- procedural scenes
def _hsv(h, s, v):
    h = (h % 1.0) * 6.0
    i = int(h)
    f = h - i
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i % 6]
    return np.array(rgb) * 255.0


@dataclass
class _Wall:
    axis: str  # "x": wall along x at y = c; "y": wall along y at x = c
    c: float
    lo: float
    hi: float
    doors: list = field(default_factory=list)  # (lo, hi) along the wall


def _u(rng, lohi):
    lo, hi = lohi
    return float(rng.uniform(lo, hi))


def _layout(rng, W, D, p):
    """BSP floor plan: list of walls (with doors), list of (x0, y0, x1, y1, kind) leaf regions."""
    t = p["wall_thickness_m"]
    mr = p["min_room_m"]
    walls = [_Wall("x", 0.0, 0.0, W), _Wall("x", D, 0.0, W), _Wall("y", 0.0, 0.0, D), _Wall("y", W, 0.0, D)]
    leaves = []

    def door_blocks(axis, pos, region):
        """A wall along `axis` at `pos` must not end inside a door of the region's boundary walls."""
        x0, y0, x1, y1 = region
        for w in walls:
            if axis == "y" and w.axis == "x" and w.c in (y0, y1) or axis == "x" and w.axis == "y" and w.c in (x0, x1):
                for a, b in w.doors:
                    if a - 0.35 <= pos <= b + 0.35:
                        return True
        return False

    def add_doors(w: _Wall, count: int):
        length = w.hi - w.lo
        for _ in range(count):
            width = min(_u(rng, p["door_width_m"]), length - 0.8)
            if width < 0.9:
                return
            for _try in range(10):
                a = float(rng.uniform(w.lo + 0.4, w.hi - 0.4 - width))
                if all(b + 0.5 < a or a + width + 0.5 < c for c, b in w.doors):
                    w.doors.append((a, a + width))
                    break
        w.doors.sort()

    def split(region, depth):
        x0, y0, x1, y1 = region
        w, d = x1 - x0, y1 - y0
        area = w * d
        can_x = w >= 2 * mr + t  # wall along y at some x
        can_y = d >= 2 * mr + t
        stop = depth > 0 and area <= p["max_room_area_m2"] and rng.uniform() < 0.45
        if not (can_x or can_y) or stop or depth > 6:
            leaves.append((x0, y0, x1, y1, "room"))
            return
        axis = "y" if (can_x and (not can_y or rng.uniform() < w / (w + d))) else "x"
        lo, hi = (x0, x1) if axis == "y" else (y0, y1)
        span = hi - lo
        corridor = rng.uniform() < p["corridor_probability"] and span >= 2 * mr + p["corridor_width_m"][1] + 2 * t
        cw = _u(rng, p["corridor_width_m"]) if corridor else 0.0
        for _try in range(12):
            pos = float(rng.uniform(lo + mr, hi - mr - cw))
            if not door_blocks(axis, pos, region) and not (corridor and door_blocks(axis, pos + cw, region)):
                break
        else:
            leaves.append((x0, y0, x1, y1, "room"))
            return
        cut = [pos, pos + cw] if corridor else [pos]
        wl, wh = (y0, y1) if axis == "y" else (x0, x1)
        for c in cut:
            wall = _Wall(axis, c, wl, wh)
            add_doors(wall, 1 + int(rng.uniform() < (wh - wl) / 12.0) + (1 if corridor else 0))
            if not wall.doors:  # keep the plan connected
                mid = 0.5 * (wl + wh)
                wall.doors.append((mid - 0.5, mid + 0.5))
            walls.append(wall)
        if axis == "y":
            first, last = (x0, y0, pos, y1), (pos + cw, y0, x1, y1)
            mid = (pos, y0, pos + cw, y1)
        else:
            first, last = (x0, y0, x1, pos), (x0, pos + cw, x1, y1)
            mid = (x0, pos, x1, pos + cw)
        if corridor:
            leaves.append((*mid, "corridor"))
        split(first, depth + 1)
        split(last, depth + 1)

    split((0.0, 0.0, W, D), 0)
    return walls, leaves


def generate_scene(seed: int, params: dict | None = None) -> Scene:
    """A procedural indoor scene: BSP rooms and corridors with doorways, furniture, clutter, tiled floors."""
    p = copy.deepcopy(DEFAULT_PARAMS)
    p.update(params or {})
    rng = np.random.default_rng([int(seed), 0x5CE7E])
    W, D = _u(rng, p["size_m"]), _u(rng, p["size_m"])
    H = _u(rng, p["wall_height_m"])
    t = p["wall_thickness_m"]
    walls, leaves = _layout(rng, W, D, p)
    b = _Builder()

    # floors: per region tiles in two shades of a material colour, jittered per tile
    for (x0, y0, x1, y1, kind) in leaves:
        hue = rng.choice([0.07, 0.09, 0.11, 0.58, 0.0, 0.3]) + rng.uniform(-0.02, 0.02)
        base = _hsv(hue, rng.uniform(0.1, 0.55), rng.uniform(0.35, 0.8))
        alt = base * rng.uniform(0.7, 0.95)
        tile = _u(rng, p["tile_m"])
        jitter = float(rng.uniform(0.0, 0.12))
        key = int(rng.integers(1 << 30))

        def floor_colors(ix, iy, base=base, alt=alt, jitter=jitter, key=key):
            h = (ix * 73856093 ^ iy * 19349663 ^ key) % 1000 / 1000.0
            chk = ((ix + iy) % 2 == 0)[:, None]
            return np.where(chk, base, alt) * (1.0 - jitter + 2 * jitter * h[:, None])

        b.tiled_quad(x0, y0, x1, y1, 0.0, tile, floor_colors, up=True)
    # ceiling: large pale panels
    ceil = _hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.08), rng.uniform(0.8, 0.95))
    b.tiled_quad(-t, -t, W + t, D + t, H, 1.2,
                 lambda ix, iy: np.where(((ix + iy) % 2 == 0)[:, None], ceil, ceil * 0.93), up=False)

    # walls: panels of jittered colour plus a darker skirting board; lintels over doors
    skirting = _hsv(rng.uniform(0, 1), rng.uniform(0.0, 0.3), rng.uniform(0.15, 0.5))
    dh = min(p["door_height_m"], H - 0.2)
    for w in walls:
        wall_col = _hsv(rng.uniform(0, 1), rng.uniform(0.05, 0.45), rng.uniform(0.55, 0.95))
        panel = _u(rng, p["wall_panel_m"])
        pieces = []
        a = w.lo - t / 2
        for (d0, d1) in w.doors:
            pieces.append((a, d0, 0.0, H))
            pieces.append((d0, d1, dh, H))  # lintel
            a = d1
        pieces.append((a, w.hi + t / 2, 0.0, H))
        for (s0, s1, z0, z1) in pieces:
            if s1 - s0 < 1e-3:
                continue
            n = max(1, int(round((s1 - s0) / panel)))
            edges = np.linspace(s0, s1, n + 1)
            for k in range(n):
                shade = wall_col * (0.9 + 0.2 * rng.uniform())
                for (za, zb, col) in ((z0, min(z1, 0.1), skirting), (max(z0, 0.1), z1, shade)) if z0 < 0.1 else ((z0, z1, shade),):
                    if zb - za < 1e-3:
                        continue
                    if w.axis == "x":
                        b.box((edges[k], w.c - t / 2, za), (edges[k + 1], w.c + t / 2, zb), col)
                    else:
                        b.box((w.c - t / 2, edges[k], za), (w.c + t / 2, edges[k + 1], zb), col)

    # door zones (kept free of furniture): 1.1 m either side of each door
    zones = []
    for w in walls:
        for (d0, d1) in w.doors:
            if w.axis == "x":
                zones.append((d0 - 0.3, w.c - 1.1, d1 + 0.3, w.c + 1.1))
            else:
                zones.append((w.c - 1.1, d0 - 0.3, w.c + 1.1, d1 + 0.3))

    def overlaps(r, rects):
        return any(r[0] < q[2] and q[0] < r[2] and r[1] < q[3] and q[1] < r[3] for q in rects)

    for (x0, y0, x1, y1, kind) in leaves:
        ix0, iy0, ix1, iy1 = x0 + t / 2 + 0.02, y0 + t / 2 + 0.02, x1 - t / 2 - 0.02, y1 - t / 2 - 0.02
        placed = []
        area = (ix1 - ix0) * (iy1 - iy0)
        used = 0.0
        n_furn = 0 if kind == "corridor" else int(rng.integers(p["furniture_per_room"][0], p["furniture_per_room"][1] + 1))
        for _ in range(n_furn):
            for _try in range(15):
                kind_f = rng.choice(["box", "box", "table", "cylinder"])
                sx, sy = rng.uniform(0.35, 1.6), rng.uniform(0.35, 0.9)
                if rng.uniform() < 0.5:
                    sx, sy = sy, sx
                if kind_f == "cylinder":
                    sx = sy = 2 * rng.uniform(0.15, 0.4)
                if sx > (ix1 - ix0) - 1.2 or sy > (iy1 - iy0) - 1.2:
                    continue
                # against a wall half of the time
                fx = rng.uniform(ix0, ix1 - sx)
                fy = rng.uniform(iy0, iy1 - sy)
                if rng.uniform() < 0.5:
                    side = int(rng.integers(4))
                    fx = [ix0, ix1 - sx, fx, fx][side]
                    fy = [fy, fy, iy0, iy1 - sy][side]
                rect = (fx, fy, fx + sx, fy + sy)
                grown = (rect[0] - 0.15, rect[1] - 0.15, rect[2] + 0.15, rect[3] + 0.15)
                if overlaps(rect, zones) or overlaps(grown, placed) or used + sx * sy > 0.3 * area:
                    continue
                placed.append(rect)
                used += sx * sy
                col = _hsv(rng.uniform(0, 1), rng.uniform(0.2, 0.8), rng.uniform(0.25, 0.85))
                h = rng.uniform(0.4, 1.3)
                if kind_f == "box":
                    b.box((rect[0], rect[1], 0.0), (rect[2], rect[3], h), col)
                    if rng.uniform() < 0.4:  # a second tone on top (drawer / cushion)
                        b.box((rect[0] + 0.05, rect[1] + 0.05, h), (rect[2] - 0.05, rect[3] - 0.05, h + 0.08), col * 0.7)
                elif kind_f == "table":
                    h = rng.uniform(0.65, 0.8)
                    b.box((rect[0], rect[1], h - 0.04), (rect[2], rect[3], h), col)
                    leg = 0.05
                    for (lx, ly) in ((rect[0], rect[1]), (rect[2] - leg, rect[1]), (rect[0], rect[3] - leg),
                                     (rect[2] - leg, rect[3] - leg)):
                        b.box((lx, ly, 0.0), (lx + leg, ly + leg, h - 0.04), col * 0.6)
                else:
                    b.cylinder(0.5 * (rect[0] + rect[2]), 0.5 * (rect[1] + rect[3]), 0.0, h, 0.5 * sx, col)
                break
        n_clutter = int(rng.integers(p["clutter_per_room"][0], p["clutter_per_room"][1] + 1))
        for _ in range(n_clutter):
            for _try in range(10):
                s = rng.uniform(0.1, 0.35, size=3)
                cx_, cy_ = rng.uniform(ix0 + 0.3, ix1 - 0.3), rng.uniform(iy0 + 0.3, iy1 - 0.3)
                r = 0.5 * math.hypot(s[0], s[1])
                rect = (cx_ - r, cy_ - r, cx_ + r, cy_ + r)
                if overlaps(rect, zones) or overlaps((rect[0] - 0.1, rect[1] - 0.1, rect[2] + 0.1, rect[3] + 0.1), placed):
                    continue
                placed.append(rect)
                col = _hsv(rng.uniform(0, 1), rng.uniform(0.3, 0.9), rng.uniform(0.3, 0.95))
                b.box((cx_ - s[0] / 2, cy_ - s[1] / 2, 0.0), (cx_ + s[0] / 2, cy_ + s[1] / 2, s[2]), col,
                      yaw=float(rng.uniform(0, math.pi)))
                break
        if kind == "room" and rng.uniform() < 0.35:  # a rug: flat, below the floor clearance, walkable
            rx, ry = rng.uniform(1.0, 2.2), rng.uniform(0.8, 1.6)
            if rx < ix1 - ix0 - 0.4 and ry < iy1 - iy0 - 0.4:
                gx, gy = rng.uniform(ix0 + 0.2, ix1 - rx - 0.2), rng.uniform(iy0 + 0.2, iy1 - ry - 0.2)
                col = _hsv(rng.uniform(0, 1), rng.uniform(0.4, 0.9), rng.uniform(0.3, 0.8))
                stripe = max(0.1, float(rng.uniform(0.1, 0.4)))
                b.tiled_quad(gx, gy, gx + rx, gy + ry, 0.008, stripe,
                             lambda ix, iy, col=col: np.where((ix % 2 == 0)[:, None], col, col * 0.6), up=True)

    v, f, c = b.build()
    spec = {"kind": "procedural", "seed": int(seed), "generator": GENERATOR, "params": p}
    return Scene(v, f, c, spec=spec, name=f"procedural-{int(seed):06d}")


# ---------------------------------------------------------------------------------------------- .glb in and out
def export_glb(scene: Scene, path: str | Path | None = None) -> bytes:
    """Write the scene as a y-up .glb (one vertex colour per corner, faces unshared). Returns the bytes."""
    import trimesh

    v = scene.vertices[scene.faces].reshape(-1, 3) @ _ZUP_FROM_YUP  # z-up -> y-up (inverse = transpose)
    f = np.arange(len(v)).reshape(-1, 3)
    vc = np.concatenate([np.repeat(scene.face_colors, 3, axis=0), np.full((len(v), 1), 255, np.uint8)], 1)
    mesh = trimesh.Trimesh(v.astype(np.float32), f, vertex_colors=vc, process=False)
    data = trimesh.Scene(mesh).export(file_type="glb")
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(data)
        tmp.replace(path)
    return data


def export_procedural(out_dir: str | Path, count: int, seed: int = 0, params: dict | None = None,
                      layout: str = "mp3d") -> list[Path]:
    """Write ``count`` procedural scenes as .glb files in a dataset layout (for ``--scenes mp3d`` / habitat).

    mp3d: ``<out>/proc-NNNN/proc-NNNN.glb``; hm3d: ``<out>/NNNNN-procNNNN/procNNNN.basis.glb`` (no basis
    textures are involved; the name only follows the layout). Scene i uses seed ``seed * 100000 + i``.
    """
    out = Path(out_dir)
    paths = []
    for i in range(int(count)):
        s = generate_scene(int(seed) * 100000 + i, params)
        if layout == "mp3d":
            p = out / f"proc-{i:04d}" / f"proc-{i:04d}.glb"
        elif layout == "hm3d":
            p = out / f"{i:05d}-proc{i:04d}" / f"proc{i:04d}.basis.glb"
        else:
            raise ValueError(f"layout must be mp3d or hm3d, got {layout!r}")
        export_glb(s, p)
        paths.append(p)
    return paths


def _face_colors_of(mesh, path: str) -> np.ndarray:
    """One RGB colour per face from whatever visual the mesh carries; untextured grey with a warning otherwise."""
    n = len(mesh.faces)
    vis = mesh.visual
    kind = getattr(vis, "kind", None)
    try:
        if kind == "face":
            return np.asarray(vis.face_colors)[:, :3].astype(np.uint8)
        if kind == "vertex":
            vc = np.asarray(vis.vertex_colors)[:, :3].astype(np.float64)
            return np.rint(vc[mesh.faces].mean(axis=1)).astype(np.uint8)
        if kind == "texture":
            mat = vis.material
            img = getattr(mat, "baseColorTexture", None) or getattr(mat, "image", None)
            uv = getattr(vis, "uv", None)
            if img is not None and uv is not None and len(uv) == len(mesh.vertices):
                arr = np.asarray(img.convert("RGB"))
                fuv = np.asarray(uv, dtype=np.float64)[mesh.faces].mean(axis=1) % 1.0
                h, w = arr.shape[:2]
                px = np.clip((fuv[:, 0] * w).astype(int), 0, w - 1)
                py = np.clip(((1.0 - fuv[:, 1]) * h).astype(int), 0, h - 1)
                return arr[py, px].astype(np.uint8)
            base = getattr(mat, "baseColorFactor", None)
            if base is None:
                base = getattr(mat, "main_color", None)
            warnings.warn(f"{path}: texture could not be decoded (basis-compressed or missing); "
                          f"using the material's plain colour", stacklevel=3)
            if base is not None:
                col = np.asarray(base, dtype=np.float64).reshape(-1)[:3]
                if col.max() <= 1.0:
                    col = col * 255.0
                return np.tile(np.clip(col, 0, 255).astype(np.uint8), (n, 1))
    except Exception as e:  # an odd visual must not stop the scene from loading
        warnings.warn(f"{path}: could not read colours ({type(e).__name__}: {e}); using grey", stacklevel=3)
    return np.full((n, 3), 160, np.uint8)


def _load_glb(path: Path, up: str = "y") -> Scene:
    import trimesh

    if not path.is_file():
        raise FileNotFoundError(f"{path}: scene file not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # trimesh's own chatter about unknown extensions
            loaded = trimesh.load(str(path), force="scene", process=False)
    except Exception as e:
        raise ValueError(f"{path}: not a readable mesh ({type(e).__name__}: {e})") from e
    verts, faces, cols = [], [], []
    n = 0
    for node in loaded.graph.nodes_geometry:
        transform, gname = loaded.graph[node]
        g = loaded.geometry[gname]
        if not hasattr(g, "faces") or len(g.faces) == 0:
            continue
        v = np.asarray(g.vertices, dtype=np.float64)
        v = v @ transform[:3, :3].T + transform[:3, 3]
        verts.append(v)
        faces.append(np.asarray(g.faces, dtype=np.int64) + n)
        cols.append(_face_colors_of(g, str(path)))
        n += len(v)
    if not faces:
        raise ValueError(f"{path}: the file holds no triangles")
    v = np.concatenate(verts)
    if up == "y":
        v = v @ _ZUP_FROM_YUP.T
    elif up != "z":
        raise ValueError(f"up axis must be 'y' or 'z', got {up!r}")
    return Scene(v, np.concatenate(faces), np.concatenate(cols),
                 spec={"kind": "mesh", "path": str(path.resolve()), "up": up}, name=path.stem.split(".")[0])


def load_scene(path_or_spec, up: str = "y") -> Scene:
    """A Scene from a .glb path, a glb byte string, or a spec dict (procedural or mesh)."""
    if isinstance(path_or_spec, dict):
        spec = path_or_spec
        if spec.get("kind") == "procedural":
            if spec.get("generator", GENERATOR) != GENERATOR:
                raise ValueError(f"scene generator {spec.get('generator')!r} is not available (this version has {GENERATOR})")
            return generate_scene(int(spec["seed"]), spec.get("params"))
        if spec.get("kind") == "mesh":
            return _load_glb(Path(spec["path"]), spec.get("up", "y"))
        raise ValueError(f"unknown scene spec kind {spec.get('kind')!r} (procedural or mesh)")
    if isinstance(path_or_spec, (bytes, bytearray)):
        import trimesh

        loaded = trimesh.load(io.BytesIO(bytes(path_or_spec)), file_type="glb", force="scene", process=False)
        tmp = Path("<bytes>")
        m = loaded.dump(concatenate=True) if hasattr(loaded, "dump") else loaded
        v = np.asarray(m.vertices, dtype=np.float64)
        if up == "y":
            v = v @ _ZUP_FROM_YUP.T
        return Scene(v, np.asarray(m.faces, np.int64), _face_colors_of(m, str(tmp)), spec={"kind": "bytes"})
    return _load_glb(Path(path_or_spec), up)


def find_scene_files(kind: str, scene_dir: str | Path) -> list[tuple[str, Path]]:
    """(key, path) of every scene under ``scene_dir`` in the dataset's layout, sorted; key = path relative to it.

    mp3d: ``<scene>/<scene>.glb``; hm3d: ``<id>-<scene>/<scene>.basis.glb`` (also accepts ``<scene>.glb`` there).
    """
    root = Path(scene_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: scene directory not found (pass --scene-dir with the {kind} scenes)")
    out = []
    for sub in sorted(p for p in root.iterdir() if p.is_dir()):
        if kind == "mp3d":
            cand = [sub / f"{sub.name}.glb"]
        elif kind == "hm3d":
            name = sub.name.split("-", 1)[1] if "-" in sub.name else sub.name
            cand = [sub / f"{name}.basis.glb", sub / f"{name}.glb"]
        else:
            raise ValueError(f"unknown scene dataset {kind!r} (mp3d or hm3d)")
        for c in cand:
            if c.is_file():
                out.append((c.relative_to(root).as_posix(), c))
                break
    if not out:
        layout = "<scene>/<scene>.glb" if kind == "mp3d" else "<id>-<scene>/<scene>.basis.glb"
        raise FileNotFoundError(f"{root}: no {kind} scenes found (expected the layout {layout})")
    return out
