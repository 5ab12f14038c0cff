"""The seeded procedural indoor generators: ``rooms-v1`` here (a footprint cut into rooms and corridors by walls
with doors, then floors, ceilings, skirting, wall panels, furniture and clutter, one colour per face) and
``rooms-v2`` (``rooms_v2.py``: the same floor plans with textured surfaces and furniture of many shapes, the
default); ``generate_scene`` and ``check_params`` take the generator's name."""

from __future__ import annotations

import copy
import math
import numpy as np

from ..core.checks import is_real
from .floorplan import PLAN_BOUNDS, floor_plan, uniform
from .scene_mesh import MeshBuilder, Scene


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


# what a procedural scene's parameters may be: (low, high) for each number; a crafted or careless spec outside them
# could build a scene of millions of objects or tiles (hours, gigabytes), so it is refused before anything is built
PARAM_BOUNDS = {
    **PLAN_BOUNDS,
    "tile_m": (0.05, 10.0),
    "wall_panel_m": (0.1, 20.0),
}


GENERATORS = ("rooms-v1", "rooms-v2")
"""The procedural generators this version has. A generator's scenes never change: a spec that names one (its seed
and parameters) gives the same scene, byte for byte, in every later version."""
DEFAULT_GENERATOR = "rooms-v2"
"""What ``synth --scenes procedural`` (pipeline key ``generator``) and ``generate_scene`` use unless told: textured
rooms with furniture (``rooms_v2.py``). ``rooms-v1`` (flat-coloured boxes, this module) stays selectable."""
SPEC_GENERATOR = "rooms-v1"
"""The generator of a procedural spec that names none (written before there was a choice)."""


def _tables(generator: str):
    if generator == GENERATOR:
        return DEFAULT_PARAMS, PARAM_BOUNDS
    if generator == "rooms-v2":
        from . import rooms_v2

        return rooms_v2.DEFAULT_PARAMS, rooms_v2.PARAM_BOUNDS
    raise ValueError(f"procedural scene generator {generator!r} is not available (this version has "
                     f"{', '.join(GENERATORS)})")


def check_params(params, generator: str = GENERATOR) -> dict:
    """The full parameter set of ``generator`` (defaults + ``params``), or ValueError naming the first bad key and
    its bounds (or an unknown generator)."""
    import math

    defaults, bounds = _tables(generator)
    if params is None:
        params = {}
    if not isinstance(params, dict):
        raise ValueError(f"procedural scene params must be a mapping, got {type(params).__name__}")
    unknown = sorted(str(k) for k in params if k not in defaults)
    if unknown:
        raise ValueError(f"unknown procedural scene param(s) {', '.join(unknown)} for {generator}; known: "
                         f"{', '.join(defaults)}")
    p = copy.deepcopy(defaults)
    p.update(params)
    for k, (lo, hi) in bounds.items():
        v, pair = p[k], isinstance(defaults[k], list)
        vals = v if pair and isinstance(v, (list, tuple)) else [v]
        integer = isinstance(lo, int)
        ok = (len(vals) == 2 if pair else len(vals) == 1) and all(
            is_real(x, lo, hi, integer=integer) for x in vals)
        if ok and pair and vals[0] > vals[1]:
            ok = False
        if not ok:
            shape = "a pair [low, high] of" if pair else "a number"
            kind = " integers" if integer else (" numbers" if pair else "")
            raise ValueError(f"procedural scene param {k} = {v!r}: must be {shape}{kind} in [{lo}, {hi}]")
        if pair:
            p[k] = [int(x) for x in vals] if integer else list(map(float, vals))
        else:
            p[k] = int(vals[0]) if integer else float(vals[0])
    return p


def _hsv(h, s, v):
    h = (h % 1.0) * 6.0
    i = int(h)
    f = h - i
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    rgb = [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i % 6]
    return np.array(rgb) * 255.0


def generate_scene(seed: int, params: dict | None = None, generator: str = DEFAULT_GENERATOR) -> Scene:
    """A procedural indoor scene of ``generator`` (``GENERATORS``) from its seed and parameter overrides."""
    if generator != GENERATOR:
        p = check_params(params, generator)
        from . import rooms_v2

        return rooms_v2.generate(seed, p)
    return _rooms_v1(seed, params)


def _rooms_v1(seed: int, params: dict | None = None) -> Scene:
    """A ``rooms-v1`` scene: BSP rooms and corridors with doorways, furniture, clutter, tiled floors."""
    p = check_params(params)
    rng = np.random.default_rng([int(seed), 0x5CE7E])
    W, D = uniform(rng, p["size_m"]), uniform(rng, p["size_m"])
    H = uniform(rng, p["wall_height_m"])
    t = p["wall_thickness_m"]
    walls, leaves = floor_plan(rng, W, D, p)
    b = MeshBuilder()

    # floors: per region tiles in two shades of a material colour, jittered per tile
    for (x0, y0, x1, y1, kind) in leaves:
        hue = rng.choice([0.07, 0.09, 0.11, 0.58, 0.0, 0.3]) + rng.uniform(-0.02, 0.02)
        base = _hsv(hue, rng.uniform(0.1, 0.55), rng.uniform(0.35, 0.8))
        alt = base * rng.uniform(0.7, 0.95)
        tile = uniform(rng, p["tile_m"])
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
        panel = uniform(rng, p["wall_panel_m"])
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
