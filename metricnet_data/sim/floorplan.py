"""The floor plan both procedural generators draw on: a footprint cut into rooms and corridors (BSP) by walls
with doors. ``rooms-v1`` (``procedural.py``) and ``rooms-v2`` (``rooms_v2.py``) build their geometry on it."""

from __future__ import annotations

from dataclasses import dataclass, field

# bounds of the parameters every generator shares (the floor plan, doors, corridors, furniture counts): (low, high)
PLAN_BOUNDS = {
    "size_m": (2.0, 100.0),
    "wall_height_m": (1.0, 10.0),
    "wall_thickness_m": (0.02, 1.0),
    "min_room_m": (1.0, 50.0),
    "max_room_area_m2": (1.0, 10000.0),
    "door_width_m": (0.3, 5.0),
    "door_height_m": (0.5, 10.0),
    "corridor_probability": (0.0, 1.0),
    "corridor_width_m": (0.5, 10.0),
    "furniture_per_room": (0, 50),
    "clutter_per_room": (0, 50),
}


@dataclass
class Wall:
    axis: str  # "x": wall along x at y = c; "y": wall along y at x = c
    c: float
    lo: float
    hi: float
    doors: list = field(default_factory=list)  # (lo, hi) along the wall


def uniform(rng, lohi):
    lo, hi = lohi
    return float(rng.uniform(lo, hi))


def floor_plan(rng, W, D, p):
    """BSP floor plan: list of walls (with doors), list of (x0, y0, x1, y1, kind) leaf regions."""
    t = p["wall_thickness_m"]
    mr = p["min_room_m"]
    walls = [Wall("x", 0.0, 0.0, W), Wall("x", D, 0.0, W), Wall("y", 0.0, 0.0, D), Wall("y", W, 0.0, D)]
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

    def add_doors(w: Wall, count: int):
        length = w.hi - w.lo
        for _ in range(count):
            width = min(uniform(rng, p["door_width_m"]), length - 0.8)
            if width < 0.9:
                return
            lo = w.lo + 0.4
            hi = max(lo, w.hi - 0.4 - width)  # equal in exact arithmetic when the width was capped to the wall
            for _try in range(10):
                a = float(rng.uniform(lo, hi))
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
        cw = uniform(rng, p["corridor_width_m"]) if corridor else 0.0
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
            wall = Wall(axis, c, wl, wh)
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
