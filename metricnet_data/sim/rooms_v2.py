"""The ``rooms-v2`` procedural generator: the ``rooms-v1`` floor plan (BSP rooms and corridors with doors), every
surface textured, furniture of many shapes.

What a scene holds, all drawn from its seed:

* **Proportions** vary per scene: footprint, wall height and thickness, the smallest room side, the largest room
  area and the door widths are drawn from ranges (``DEFAULT_PARAMS``), so no length is the same constant in every
  scene (a network must not learn the scale from a door's width).
* **Materials** (``textures.py``): floors of wooden planks, tiles or carpet, walls painted or papered (each room
  its own finish on its side of a wall, plus a skirting board), ceilings painted, acoustic tiles or boards. Each
  texture is a small seamless image (``texture_px``, default 128) shared by the faces that use it, with UVs in
  metres: one repeat covers a real size (a plank 0.09-0.22 m wide, a tile 0.2-0.6 m), the metric cue real floors
  carry.
* **Furniture** at the heights a low camera (0.25-1.0 m) sees: tables with legs (square or round), chairs with
  backs, shelves with books, sofas, beds, cabinets, stools and bins (cylinders), potted plants and floor lamps;
  plus small clutter (boxes, buckets) and rugs flat on the floor (walkable).

Floors are single quads, so a textured scene has fewer faces than a ``rooms-v1`` one (whose floor tiles were
geometry). Navigation sees only the geometry, as for every scene.
"""

from __future__ import annotations

import math

import numpy as np

from . import textures as tx
from .floorplan import PLAN_BOUNDS, floor_plan, uniform
from .scene_mesh import Material, MeshBuilder, Scene

GENERATOR = "rooms-v2"

DEFAULT_PARAMS = {
    "size_m": [9.0, 19.0],  # footprint side lengths, uniform
    "wall_height_m": [2.3, 3.2],
    "wall_thickness_m": [0.08, 0.2],  # drawn once per scene
    "min_room_m": [2.2, 3.2],  # drawn once per scene: the smallest side a split may leave
    "max_room_area_m2": [14.0, 40.0],  # drawn once per scene: larger regions are always split
    "door_width_m": [0.7, 1.8],  # drawn per door
    "door_height_m": [1.95, 2.25],  # drawn once per scene
    "corridor_probability": 0.35,
    "corridor_width_m": [1.0, 2.2],
    "furniture_per_room": [2, 7],
    "clutter_per_room": [0, 6],
    "rug_probability": 0.4,
    "texture_px": 128,  # side of every texture image (pixels)
}

PARAM_BOUNDS = {
    **PLAN_BOUNDS,
    "rug_probability": (0.0, 1.0),
    "texture_px": (8, 512),
}


class _Palette:
    """The scene's materials: drawn once, shared by every face that uses them."""

    def __init__(self, rng, b: MeshBuilder, px: int):
        self.rng, self.b, self.px = rng, b, int(px)
        self.cache: dict[str, list[tuple[int, float]]] = {}

    def make(self, fn, name: str, **kw) -> tuple[int, float]:
        img, metres = fn(self.rng, self.px, **kw) if fn is not tx.plain else fn(self.rng, max(8, self.px // 8), **kw)
        return self.b.material(Material(image=img, name=name)), metres

    def pick(self, kind: str, count: int, fn, **kw) -> tuple[int, float]:
        """One of ``count`` materials of a kind (made on first use), chosen at random."""
        have = self.cache.setdefault(kind, [])
        i = int(self.rng.integers(count))
        while len(have) <= i:
            have.append(self.make(fn, f"{kind}-{len(have)}", **kw))
        return have[i]


def _quad_floor(b, x0, y0, x1, y1, z, mat, metres, rng, up=True):
    """A horizontal textured rectangle (front up for floors, down for ceilings), the texture turned 0 or 90
    degrees and shifted at random."""
    off = (float(rng.uniform()), float(rng.uniform()))
    along_x = rng.uniform() < 0.5
    if up:  # seen from above: image right = +x, down = -y (or right = +y, down = +x)
        if along_x:
            b.textured_quad((x0, y1, z), (x1 - x0, 0, 0), (0, y0 - y1, 0), mat, metres, off)
        else:
            b.textured_quad((x0, y0, z), (0, y1 - y0, 0), (x1 - x0, 0, 0), mat, metres, off)
    else:  # seen from below: right = +x, down = +y (or right = +y, down = -x ... mirrored: right = +y, down = +x)
        if along_x:
            b.textured_quad((x0, y0, z), (x1 - x0, 0, 0), (0, y1 - y0, 0), mat, metres, off)
        else:
            b.textured_quad((x0, y1, z), (0, y0 - y1, 0), (x1 - x0, 0, 0), mat, metres, off)


def _wall_face(b, axis, c, normal_sign, s0, s1, z0, z1, mat, metres, u_off):
    """A vertical textured rectangle on the plane (axis "x": y = c; "y": x = c) from s0 to s1 along the wall,
    z0 to z1 high, facing ``normal_sign`` along the wall's normal; the image upright."""
    if axis == "x":  # along x, normal +-y
        if normal_sign > 0:  # seen from +y: right = -x
            o, eu = (s1, c, z1), (s0 - s1, 0, 0)
        else:
            o, eu = (s0, c, z1), (s1 - s0, 0, 0)
    else:  # along y, normal +-x
        if normal_sign > 0:  # seen from +x: right = +y
            o, eu = (c, s0, z1), (0, s1 - s0, 0)
        else:
            o, eu = (c, s1, z1), (0, s0 - s1, 0)
    b.textured_quad(o, eu, (0, 0, z0 - z1), mat, metres, (u_off + s0 / metres if normal_sign > 0 else u_off, 0.0))


def _side_doors(walls, axis, c, lo, hi):
    """Door intervals (clipped to [lo, hi]) of the wall on which a room's side (axis, c, lo..hi) lies."""
    for w in walls:
        if w.axis == axis and abs(w.c - c) < 1e-9 and w.lo <= lo + 1e-6 and w.hi >= hi - 1e-6:
            return [(max(a, lo), min(d, hi)) for a, d in w.doors if d > lo and a < hi]
    return []


def generate(seed: int, p: dict) -> Scene:
    """A ``rooms-v2`` scene from its seed and checked parameters (``procedural.check_params``)."""

    rng = np.random.default_rng([int(seed), 0x5CE7E, 2])
    W, D = uniform(rng, p["size_m"]), uniform(rng, p["size_m"])
    H = uniform(rng, p["wall_height_m"])
    t = uniform(rng, p["wall_thickness_m"])
    plan = dict(p, wall_thickness_m=t, min_room_m=uniform(rng, p["min_room_m"]),
                max_room_area_m2=uniform(rng, p["max_room_area_m2"]))
    plan["min_room_m"] = max(plan["min_room_m"], 2 * t + 1.2)
    walls, leaves = floor_plan(rng, W, D, plan)
    dh = min(uniform(rng, p["door_height_m"]), H - 0.2)
    b = MeshBuilder()
    pal = _Palette(rng, b, p["texture_px"])

    # the structure: wall boxes (their visible faces are covered by each room's finish), lintels over doors
    struct_mat, struct_m = pal.make(tx.paint, "plaster")
    for w in walls:
        pieces, a = [], w.lo - t / 2
        for (d0, d1) in w.doors:
            pieces.append((a, d0, 0.0, H))
            pieces.append((d0, d1, dh, H))
            a = d1
        pieces.append((a, w.hi + t / 2, 0.0, H))
        for (s0, s1, z0, z1) in pieces:
            if s1 - s0 < 1e-3 or z1 - z0 < 1e-3:
                continue
            if w.axis == "x":
                b.textured_box((s0, w.c - t / 2, z0), (s1, w.c + t / 2, z1), struct_mat, tile_m=struct_m)
            else:
                b.textured_box((w.c - t / 2, s0, z0), (w.c + t / 2, s1, z1), struct_mat, tile_m=struct_m)

    eps = 0.003  # room finishes sit this far in front of the wall boxes
    for (x0, y0, x1, y1, kind) in leaves:
        # floor and ceiling of the room (to the wall centre lines; the walls stand on them)
        fkind = "carpet" if kind == "room" and rng.uniform() < 0.25 else ("tiles" if rng.uniform() < 0.35 else "wood")
        fmat, fm = pal.pick("floor-" + fkind, 2, tx.FLOORS[fkind])
        _quad_floor(b, x0, y0, x1, y1, 0.0, fmat, fm, rng, up=True)
        cmat, cm = pal.pick("ceiling", 2, tx.ceiling)
        _quad_floor(b, x0, y0, x1, y1, H, cmat, cm, rng, up=False)
        # walls: one finish per room side of the wall, a skirting board, door reveals left bare (plaster)
        wkind = "wallpaper" if rng.uniform() < 0.35 else "paint"
        wmat, wm = pal.pick("wall-" + wkind, 3, tx.WALLS[wkind])
        smat, sm = pal.pick("skirting", 1, tx.paint)
        skirt = float(rng.uniform(0.06, 0.14))
        for axis, c, sign, lo, hi in (("x", y0 + t / 2 + eps, +1, x0 + t / 2, x1 - t / 2),
                                      ("x", y1 - t / 2 - eps, -1, x0 + t / 2, x1 - t / 2),
                                      ("y", x0 + t / 2 + eps, +1, y0 + t / 2, y1 - t / 2),
                                      ("y", x1 - t / 2 - eps, -1, y0 + t / 2, y1 - t / 2)):
            wall_c = c - sign * (t / 2 + eps)
            doors = _side_doors(walls, axis, wall_c, lo, hi)
            u_off = float(rng.uniform())
            a = lo
            spans = []
            for (d0, d1) in doors:
                spans.append((a, d0, 0.0, H))
                spans.append((d0, d1, dh, H))
                a = d1
            spans.append((a, hi, 0.0, H))
            for (s0, s1, z0, z1) in spans:
                if s1 - s0 < 1e-3:
                    continue
                if z0 < skirt:
                    _wall_face(b, axis, c, sign, s0, s1, 0.0, skirt, smat, sm, 0.0)
                    _wall_face(b, axis, c, sign, s0, s1, skirt, z1, wmat, wm, u_off)
                else:
                    _wall_face(b, axis, c, sign, s0, s1, z0, z1, wmat, wm, u_off)

    # door zones (kept free of furniture): 1.1 m either side of each door
    zones = []
    for w in walls:
        for (d0, d1) in w.doors:
            zones.append((d0 - 0.3, w.c - 1.1, d1 + 0.3, w.c + 1.1) if w.axis == "x"
                         else (w.c - 1.1, d0 - 0.3, w.c + 1.1, d1 + 0.3))
    for (x0, y0, x1, y1, kind) in leaves:
        _furnish(b, pal, rng, p, (x0 + t / 2 + 0.03, y0 + t / 2 + 0.03, x1 - t / 2 - 0.03, y1 - t / 2 - 0.03),
                 kind, zones, H)
    spec = {"kind": "procedural", "seed": int(seed), "generator": GENERATOR, "params": p}
    return b.scene(spec, name=f"procedural-{int(seed):06d}")


def _cyl(b, cx, cy, z0, z1, r, mat, sections: int = 12, metres: float = 0.5) -> None:
    """A closed textured cylinder: the side wrapped once around (u along the circumference, v down the side, in
    metres per ``metres`` repeat), the caps mapped from above."""
    k = np.arange(sections + 1)  # the seam's vertices twice, so u runs on past 1
    a = k * (2 * math.pi / sections)
    ring = np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], 1)
    n = sections + 1
    v = np.empty((2 * n + 2, 3))
    v[:n, :2] = ring
    v[n:2 * n, :2] = ring
    v[:n, 2] = z0
    v[n:2 * n, 2] = z1
    v[2 * n:] = ((cx, cy, z0), (cx, cy, z1))
    u_side = a * r / metres
    uv = np.zeros((2 * n + 2, 2))
    uv[:n, 0] = u_side
    uv[:n, 1] = (z1 - z0) / metres
    uv[n:2 * n, 0] = u_side
    i, j = k[:-1], k[1:]
    side = np.concatenate([np.stack([i, j, n + j], 1), np.stack([i, n + j, n + i], 1)])
    b.add(v, side, None, uv=uv, material=mat)
    cap_uv = (v[:, :2] - [cx, cy]) / metres
    bottom = np.stack([np.full(sections, 2 * n), j, i], 1)
    top = np.stack([np.full(sections, 2 * n + 1), n + i, n + j], 1)
    b.add(v, np.concatenate([bottom, top]), None, uv=cap_uv, material=mat)


def _overlaps(r, rects) -> bool:
    return any(r[0] < q[2] and q[0] < r[2] and r[1] < q[3] and q[1] < r[3] for q in rects)


# furniture: (kind, weight, footprint ranges (side a, side b) in metres)
_FURNITURE = (
    ("table", 3, (0.7, 1.8), (0.6, 1.0)),
    ("round_table", 1, (0.6, 1.1), None),
    ("chair", 3, (0.4, 0.5), None),
    ("shelf", 2, (0.6, 1.6), (0.25, 0.4)),
    ("sofa", 2, (1.4, 2.3), (0.8, 1.0)),
    ("bed", 1, (1.9, 2.1), (0.9, 1.7)),
    ("cabinet", 2, (0.5, 1.6), (0.4, 0.6)),
    ("stool", 1, (0.3, 0.45), None),
    ("bin", 1, (0.25, 0.45), None),
    ("plant", 2, (0.3, 0.6), None),
    ("lamp", 1, (0.3, 0.45), None),
)
_FURNITURE_P = np.array([f[1] for f in _FURNITURE], np.float64) / sum(float(f[1]) for f in _FURNITURE)
_AGAINST_WALL = {"shelf", "sofa", "bed", "cabinet", "lamp", "plant"}


def _furnish(b, pal, rng, p, inner, kind, zones, H):
    ix0, iy0, ix1, iy1 = inner
    w, d = ix1 - ix0, iy1 - iy0
    if w < 0.5 or d < 0.5:
        return
    area = w * d
    placed, used = [], 0.0
    n_furn = 0 if kind == "corridor" else int(rng.integers(p["furniture_per_room"][0], p["furniture_per_room"][1] + 1))
    for _ in range(n_furn):
        for _try in range(15):
            name, _, ra, rb = _FURNITURE[int(rng.choice(len(_FURNITURE), p=_FURNITURE_P))]
            sa = uniform(rng, ra)
            sb = uniform(rng, rb) if rb is not None else sa
            sx, sy = (sa, sb) if rng.uniform() < 0.5 else (sb, sa)
            if sx > w - 1.0 or sy > d - 1.0:
                continue
            fx, fy = float(rng.uniform(ix0, ix1 - sx)), float(rng.uniform(iy0, iy1 - sy))
            facing = None  # for wall pieces: the side of the room they stand against (0 -x, 1 +x, 2 -y, 3 +y)
            if name in _AGAINST_WALL or rng.uniform() < 0.3:
                facing = int(rng.integers(4))
                if facing in (0, 1) and rb is not None:
                    sx, sy = min(sa, sb), max(sa, sb)  # the long side along the wall
                elif rb is not None:
                    sx, sy = max(sa, sb), min(sa, sb)
                if sx > w - 1.0 or sy > d - 1.0:
                    continue
                fx = [ix0, ix1 - sx, float(rng.uniform(ix0, ix1 - sx)), float(rng.uniform(ix0, ix1 - sx))][facing]
                fy = [float(rng.uniform(iy0, iy1 - sy)), float(rng.uniform(iy0, iy1 - sy)), iy0, iy1 - sy][facing]
            rect = (fx, fy, fx + sx, fy + sy)
            grown = (rect[0] - 0.2, rect[1] - 0.2, rect[2] + 0.2, rect[3] + 0.2)
            if _overlaps(rect, zones) or _overlaps(grown, placed) or used + sx * sy > 0.3 * area:
                continue
            placed.append(rect)
            used += sx * sy
            _piece(b, pal, rng, name, rect, facing, H)
            break
    n_clutter = int(rng.integers(p["clutter_per_room"][0], p["clutter_per_room"][1] + 1))
    for _ in range(n_clutter):
        for _try in range(10):
            s = rng.uniform(0.1, 0.4, size=3)
            cx, cy = float(rng.uniform(ix0 + 0.3, ix1 - 0.3)), float(rng.uniform(iy0 + 0.3, iy1 - 0.3))
            r = 0.5 * math.hypot(s[0], s[1])
            rect = (cx - r, cy - r, cx + r, cy + r)
            grown = (rect[0] - 0.1, rect[1] - 0.1, rect[2] + 0.1, rect[3] + 0.1)
            if _overlaps(rect, zones) or _overlaps(grown, placed):
                continue
            placed.append(rect)
            if rng.uniform() < 0.6:
                mat, m = pal.pick("cardboard", 1, tx.cardboard)
                b.textured_box((cx - s[0] / 2, cy - s[1] / 2, 0.0), (cx + s[0] / 2, cy + s[1] / 2, s[2]), mat,
                               yaw=float(rng.uniform(0, math.pi)), tile_m=m)
            else:
                mat, _m = pal.pick("plastic", 3, tx.plain)
                _cyl(b, cx, cy, 0.0, float(s[2]), float(0.5 * min(s[0], s[1])), mat, sections=10)
            break
    if kind == "room" and rng.uniform() < p["rug_probability"]:  # flat, below the floor clearance: walkable
        rx, ry = float(rng.uniform(1.0, 2.4)), float(rng.uniform(0.8, 1.8))
        if rx < w - 0.4 and ry < d - 0.4:
            gx, gy = float(rng.uniform(ix0 + 0.2, ix1 - rx - 0.2)), float(rng.uniform(iy0 + 0.2, iy1 - ry - 0.2))
            mat, m = pal.pick("rug", 2, tx.carpet)
            b.textured_quad((gx, gy + ry, 0.008), (rx, 0, 0), (0, -ry, 0), mat, (rx, ry))


def _legs(b, rect, z1, leg, mat, m, round_legs):
    x0, y0, x1, y1 = rect
    for (lx, ly) in ((x0, y0), (x1 - leg, y0), (x0, y1 - leg), (x1 - leg, y1 - leg)):
        if round_legs:
            _cyl(b, lx + leg / 2, ly + leg / 2, 0.0, z1, leg / 2, mat, sections=8)
        else:
            b.textured_box((lx, ly, 0.0), (lx + leg, ly + leg, z1), mat, tile_m=m)


def _piece(b, pal, rng, name, rect, facing, H):
    """One piece of furniture filling ``rect`` (x0, y0, x1, y1) on the floor."""
    x0, y0, x1, y1 = rect
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    sx, sy = x1 - x0, y1 - y0
    wood, wm = pal.pick("wood", 2, tx.wood)
    if name == "table":
        h = float(rng.uniform(0.68, 0.78))
        top = float(rng.uniform(0.025, 0.05))
        b.textured_box((x0, y0, h - top), (x1, y1, h), wood, tile_m=wm)
        _legs(b, (x0 + 0.03, y0 + 0.03, x1 - 0.03, y1 - 0.03), h - top, float(rng.uniform(0.04, 0.07)), wood, wm,
              rng.uniform() < 0.4)
    elif name == "round_table":
        h = float(rng.uniform(0.68, 0.76))
        _cyl(b, cx, cy, h - 0.035, h, 0.5 * sx, wood, sections=20)
        _cyl(b, cx, cy, 0.0, h - 0.035, float(rng.uniform(0.04, 0.07)), wood, sections=10)
        _cyl(b, cx, cy, 0.0, 0.03, 0.22 * sx, wood, sections=12)
    elif name in ("chair", "stool"):
        seat = float(rng.uniform(0.42, 0.48)) if name == "chair" else float(rng.uniform(0.45, 0.75))
        if name == "stool" and rng.uniform() < 0.5:
            _cyl(b, cx, cy, seat - 0.04, seat, 0.5 * sx, wood, sections=14)
            _cyl(b, cx, cy, 0.0, seat - 0.04, 0.03, wood, sections=8)
            _cyl(b, cx, cy, 0.0, 0.02, 0.35 * sx, wood, sections=10)
            return
        b.textured_box((x0, y0, seat - 0.04), (x1, y1, seat), wood, tile_m=wm)
        _legs(b, rect, seat - 0.04, 0.035, wood, wm, rng.uniform() < 0.3)
        if name == "chair":  # the back on one side
            side = int(rng.integers(4))
            back_h = seat + float(rng.uniform(0.35, 0.5))
            bt = 0.04
            lo, hi = [((x0, y0), (x0 + bt, y1)), ((x1 - bt, y0), (x1, y1)), ((x0, y0), (x1, y0 + bt)),
                      ((x0, y1 - bt), (x1, y1))][side]
            b.textured_box((*lo, seat), (*hi, back_h), wood, tile_m=wm)
    elif name == "shelf":
        h = float(rng.uniform(0.9, min(2.1, H - 0.2)))
        n = int(rng.integers(3, 6))
        th = 0.025
        side_pairs = ((x0, y0, x0 + th, y1), (x1 - th, y0, x1, y1)) if sx >= sy else ((x0, y0, x1, y0 + th),
                                                                                     (x0, y1 - th, x1, y1))
        for (a0, b0, a1, b1) in side_pairs:
            b.textured_box((a0, b0, 0.0), (a1, b1, h), wood, tile_m=wm)
        for k in range(n + 1):
            z = k * (h - th) / n
            b.textured_box((x0, y0, z), (x1, y1, z + th), wood, tile_m=wm)
            if k < n and rng.uniform() < 0.75:  # a row of books on it
                gap = (h - th) / n - th
                along = sx >= sy
                length = sx if along else sy
                pos = 0.03
                while pos < length - 0.06:
                    bw = float(rng.uniform(0.02, 0.06))
                    bh = float(rng.uniform(0.5, 0.9)) * gap
                    depth = 0.7 * (sy if along else sx)
                    col = tx.hsv(rng.uniform(0, 1), rng.uniform(0.3, 0.8), rng.uniform(0.25, 0.8))
                    if along:
                        b.box((x0 + pos, y0 + 0.02, z + th), (x0 + pos + bw, y0 + 0.02 + depth, z + th + bh), col)
                    else:
                        b.box((x0 + 0.02, y0 + pos, z + th), (x0 + 0.02 + depth, y0 + pos + bw, z + th + bh), col)
                    pos += bw + (0.0 if rng.uniform() < 0.85 else float(rng.uniform(0.05, 0.2)))
                    if pos > length * float(rng.uniform(0.6, 1.0)):
                        break
    elif name in ("sofa", "bed"):
        fab, fm = pal.pick("fabric", 2, tx.fabric)
        base_h = float(rng.uniform(0.38, 0.46)) if name == "sofa" else float(rng.uniform(0.45, 0.6))
        b.textured_box((x0, y0, 0.0), (x1, y1, base_h), fab, tile_m=fm)
        back = facing if facing is not None else int(rng.integers(4))
        bt = 0.18 if name == "sofa" else 0.06
        back_h = float(rng.uniform(0.75, 0.95)) if name == "sofa" else float(rng.uniform(0.8, 1.1))
        lo, hi = [((x0, y0), (x0 + bt, y1)), ((x1 - bt, y0), (x1, y1)), ((x0, y0), (x1, y0 + bt)),
                  ((x0, y1 - bt), (x1, y1))][back]
        back_mat, back_m = (fab, fm) if name == "sofa" else (wood, wm)
        b.textured_box((*lo, base_h), (*hi, back_h), back_mat, tile_m=back_m)
        if name == "sofa":  # arms at both ends
            arm_h = base_h + float(rng.uniform(0.15, 0.25))
            at = 0.15
            ends = (((x0, y0), (x1, y0 + at)), ((x0, y1 - at), (x1, y1))) if back in (0, 1) else (
                ((x0, y0), (x0 + at, y1)), ((x1 - at, y0), (x1, y1)))
            for lo, hi in ends:
                b.textured_box((*lo, base_h), (*hi, arm_h), fab, tile_m=fm)
        else:  # a pillow
            pw = 0.35
            plo, phi = [((x0 + bt, y0 + 0.1), (x0 + bt + pw, y1 - 0.1)),
                        ((x1 - bt - pw, y0 + 0.1), (x1 - bt, y1 - 0.1)),
                        ((x0 + 0.1, y0 + bt), (x1 - 0.1, y0 + bt + pw)),
                        ((x0 + 0.1, y1 - bt - pw), (x1 - 0.1, y1 - bt))][back]
            lin, lm = pal.pick("linen", 1, tx.fabric)
            b.textured_box((*plo, base_h), (*phi, base_h + 0.12), lin, tile_m=lm)
    elif name == "cabinet":
        h = float(rng.uniform(0.45, 1.0))
        b.textured_box((x0, y0, 0.06), (x1, y1, h), wood, tile_m=wm)
        b.textured_box((x0 + 0.03, y0 + 0.03, 0.0), (x1 - 0.03, y1 - 0.03, 0.06), wood, tile_m=wm)  # plinth
        if rng.uniform() < 0.5:  # something on top
            mat, _m = pal.pick("plastic", 3, tx.plain)
            _cyl(b, cx, cy, h, h + float(rng.uniform(0.1, 0.35)), 0.06, mat, sections=10)
    elif name == "bin":
        mat, _m = pal.pick("plastic", 3, tx.plain)
        _cyl(b, cx, cy, 0.0, float(rng.uniform(0.3, 0.7)), 0.5 * sx, mat, sections=14)
    elif name == "plant":
        pot, _m = pal.pick("pot", 1, tx.plain)
        leaf, _lm = pal.pick("leaves", 1, tx.leaves)
        ph = float(rng.uniform(0.2, 0.45))
        r = 0.5 * sx
        _cyl(b, cx, cy, 0.0, ph, 0.75 * r, pot, sections=12)
        z = ph
        for k in range(int(rng.integers(2, 4))):  # foliage: stacked, narrowing, turned drums
            hh = float(rng.uniform(0.2, 0.5))
            _cyl(b, cx, cy, z, z + hh, r * (1.0 - 0.25 * k), leaf, sections=7)
            z += hh
    elif name == "lamp":
        metal, _m = pal.pick("metal", 1, tx.plain)
        shade, _s = pal.pick("lampshade", 1, tx.fabric)
        top = float(rng.uniform(1.3, min(1.8, H - 0.3)))
        r = 0.5 * sx
        _cyl(b, cx, cy, 0.0, 0.03, 0.8 * r, metal, sections=12)
        _cyl(b, cx, cy, 0.03, top - 0.25, 0.015, metal, sections=6)
        _cyl(b, cx, cy, top - 0.3, top, r, shade, sections=14)
