"""Navigable grids from a scene mesh, start/goal sampling, geodesic shortest paths and collision queries.

How a grid is built (one per floor level):
1. Rays cast straight down from above the scene at every cell centre, keeping every hit. Up-facing hits
   (normal z > ``floor_normal_z``) are floor candidates; levels are the floor heights that cover at least
   ``min_level_area_m2``.
2. Obstacles for a level at height L: any surface hit between L + ``floor_clearance_m`` and L + ``obstacle_top_m``
   above a cell (table tops, low ceilings) and the mesh cross-sections at several heights in that band (walls,
   furniture sides), rasterised.
3. ``clearance(x, y)``: the distance from (x, y) to the nearest obstacle: the cross-section segments (sampled every
   centimetre, so exact to ~5 mm) and the boundary of the cells without floor or with a column obstacle. A cell is
   navigable for the robot centre when its clearance exceeds ``robot_radius_m + margin_m``. The distances come
   from a compiled search of the points bucketed by cell (``clearance_kernel.py``), the same numbers as a k-d
   tree's, which answers instead where numba is missing.
4. Connected components (8-connected) of navigable cells; start/goal pairs are drawn inside one component at
   least ``min_geodesic_m`` apart (geodesic distance on the grid). Paths are minimum-cost paths over the navigable
   cells, smoothed over ``smoothing_m`` (0: not smoothed), resampled every ``spacing`` metres, and checked: every
   resampled pose keeps more than the robot radius of clearance, or the path is rejected.

Path cost (``path_cost``, see ``docs/benchmark.md``):

* ``"clearance"`` (the default, training data): a cell within ``cost_clearance_m`` of the clearance limit costs up
  to ``1 + cost_weight`` times its length, so paths keep away from walls where they can;
* ``"geodesic"``: every navigable cell costs its length: plain geodesic shortest paths, which hug walls and cut
  corners as closely as the robot radius (plus ``margin_m``) allows. ``synth --purpose benchmark`` uses these
  with ``margin_m`` 0 and no smoothing (``BENCHMARK_NAV``): the paper's "shortest paths that force the robot to
  navigate near walls" for a robot of radius 0.17 m.

Coordinates are the scene's (z-up, metres); grids index cells as [ix, iy].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..core.checks import is_real
from ..core.robot import ROBOT_RADIUS_M
from .scene_mesh import Scene

DEFAULT_NAV = {
    "cell_m": 0.05,
    "robot_radius_m": ROBOT_RADIUS_M,
    "margin_m": 0.05,
    "floor_clearance_m": 0.05,  # surfaces lower than this above the floor are walkable (rugs, thresholds)
    "obstacle_top_m": 1.1,  # the robot (and its camera) occupies the floor up to this height
    "floor_normal_z": 0.95,
    "min_level_area_m2": 4.0,
    "level_window_m": 0.4,  # floor heights within this of a level belong to it
    "section_heights": 6,
    "path_cost": "clearance",  # "clearance" (prefer room to the walls) or "geodesic" (plain shortest paths)
    "cost_clearance_m": 0.6,  # clearance paths pay extra within this distance of obstacles
    "cost_weight": 3.0,
    "smoothing_m": 0.4,
    "min_geodesic_m": 7.5,
    "max_geodesic_m": 30.0,
    "max_height_range_m": 0.05,
}


BENCHMARK_NAV = {"path_cost": "geodesic", "margin_m": 0.0, "smoothing_m": 0.0}
"""What ``synth --purpose benchmark`` plans with (on top of the pipeline's nav): plain geodesic shortest paths
for the bare robot radius, not smoothed."""

PATH_COSTS = ("clearance", "geodesic", "mixed")
"""``mixed``: each path draws clearance or geodesic at random (even odds, from the planning rng), so a dataset
holds both shapes at every scale: wall-hugging straight runs and room-keeping curves (MetricNet data: a network
that saw only one kind reads the scale off the path's shape instead of the image)."""


class PathError(Exception):
    """No acceptable start/goal pair or path could be found."""


def _multi_hits(renderer, xs, ys, ztop, max_layers=24):
    """Downward rays at (xs, ys) from ztop: lists of hit z and face index per layer, (L, N) arrays (nan/-1 padded)."""
    n = len(xs)
    zs = np.full((max_layers, n), np.nan, np.float32)  # float32 / int32: large scans have millions of cells
    faces = np.full((max_layers, n), -1, np.int32)
    z0 = np.full(n, ztop, dtype=np.float64)
    active = np.arange(n)
    down = np.zeros((n, 3), np.float32)
    down[:, 2] = -1.0
    for layer in range(max_layers):
        if len(active) == 0:
            break
        o = np.stack([xs[active], ys[active], z0[active]], 1)
        prim, dist = renderer.cast(o, down[: len(active)])
        hit = prim >= 0
        a = active[hit]
        zh = z0[a] - dist[hit]
        zs[layer, a] = zh
        faces[layer, a] = prim[hit]
        z0[a] = zh - 1e-4
        active = a
    used = int(np.isfinite(zs).any(axis=1).sum())
    return zs[:used], faces[:used]


def mesh_sections(scene: Scene, height: float, tri: np.ndarray | None = None) -> np.ndarray:
    """Cross-section of the mesh with the plane z = height: (S, 2, 2) segments in x, y. ``tri``: the mesh's
    triangles, ``scene.vertices[scene.faces]`` (F, 3, 3), where the caller cuts the mesh at several heights."""
    if tri is None:
        tri = scene.vertices[scene.faces]
    s = tri[:, :, 2] - height
    s = np.where(s == 0.0, 1e-9, s)
    # the three corners compared one by one: a reduction over the short axis of an (F, 3) array is far slower
    lo = np.minimum(np.minimum(s[:, 0], s[:, 1]), s[:, 2])
    hi = np.maximum(np.maximum(s[:, 0], s[:, 1]), s[:, 2])
    cross = (lo < 0) & (hi > 0)
    tri, s = tri[cross], s[cross]
    pts = []
    masks = []
    for i, j in ((0, 1), (1, 2), (2, 0)):
        si, sj = s[:, i], s[:, j]
        m = (si * sj) < 0
        t = np.where(m, si / np.where(m, si - sj, 1.0), 0.0)
        p = tri[:, i, :2] + t[:, None] * (tri[:, j, :2] - tri[:, i, :2])
        pts.append(p)
        masks.append(m)
    pts = np.stack(pts, 1)  # (F, 3, 2)
    masks = np.stack(masks, 1)
    ok = masks.sum(axis=1) == 2
    return pts[ok][masks[ok]].reshape(-1, 2, 2)


def _sample_segments(seg: np.ndarray, step: float, compiled: bool = True) -> np.ndarray:
    """Points at most ``step`` apart along each segment (S, 2, 2), both ends included: the compiled loop of
    ``clearance_kernel`` where it loads (``compiled``), else numpy (the same numbers)."""
    if len(seg) == 0:
        return np.zeros((0, 2))
    ln = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    k = np.maximum(1, np.ceil(ln / step).astype(int))
    if compiled:
        try:
            from . import clearance_kernel
        except ImportError:  # no numba
            clearance_kernel = None
        if clearance_kernel is not None and clearance_kernel.available():
            return clearance_kernel.sample_segments(seg, k)
    rep = np.repeat(np.arange(len(seg)), k + 1)
    starts = np.cumsum(k + 1) - (k + 1)
    t = (np.arange(rep.size) - np.repeat(starts, k + 1)) / np.repeat(k, k + 1)
    return seg[rep, 0] + t[:, None] * (seg[rep, 1] - seg[rep, 0])


@dataclass
class NavGrid:
    origin: np.ndarray  # (2,) world x, y of cell [0, 0]'s centre
    cell: float
    level_z: float
    floor: np.ndarray  # (nx, ny) floor height, nan where there is none
    free: np.ndarray  # (nx, ny) bool, navigable for the robot centre
    components: np.ndarray  # (nx, ny) int, 0 = not navigable
    cell_clearance: np.ndarray  # (nx, ny) clearance at cell centres (m)
    obstacle_points: np.ndarray  # (K, 2)
    occupied: np.ndarray | None = None  # (nx, ny) bool: cells holding an obstacle (clearance 0 inside)
    cfg: dict = field(default_factory=dict)
    _tree: object = None
    _buckets: object = None
    _memo: dict = field(default_factory=dict, repr=False, compare=False)  # searches and draws made once per grid

    # ------------------------------------------------------------------ queries
    @property
    def shape(self) -> tuple[int, int]:
        return self.free.shape

    def to_cell(self, xy) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        return np.rint((xy - self.origin) / self.cell).astype(np.int64)

    def to_world(self, ij) -> np.ndarray:
        return self.origin + np.asarray(ij, dtype=np.float64) * self.cell

    def _inside(self, ij) -> np.ndarray:
        return (ij[..., 0] >= 0) & (ij[..., 1] >= 0) & (ij[..., 0] < self.shape[0]) & (ij[..., 1] < self.shape[1])

    def tree(self):
        if self._tree is None:
            from scipy.spatial import cKDTree

            pts = self.obstacle_points if len(self.obstacle_points) else np.array([[1e9, 1e9]])
            self._tree = cKDTree(pts)
        return self._tree

    def nearest_obstacle(self, xy: np.ndarray) -> np.ndarray:
        """(N,) distance (m) from each point of ``xy`` (N, 2) to the nearest obstacle point: the compiled bucket
        search of ``clearance_kernel`` where it loads, else the k-d tree (the same numbers)."""
        if self._buckets is None:
            self._buckets = False
            try:
                from . import clearance_kernel
            except ImportError:  # no numba: the k-d tree
                clearance_kernel = None
            if clearance_kernel is not None and clearance_kernel.available():
                pts = self.obstacle_points if len(self.obstacle_points) else np.array([[1e9, 1e9]])
                self._buckets = clearance_kernel.Buckets(pts, self.origin, self.cell)
        if self._buckets is False:
            return self.tree().query(np.asarray(xy, dtype=np.float64).reshape(-1, 2))[0]
        return self._buckets.distances(xy)

    def clearance(self, x, y) -> np.ndarray | float:
        """Distance (m) from (x, y) to the nearest obstacle of this floor; 0 off the floor or inside an obstacle."""
        xy = np.stack(np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float)), -1)
        d = self.nearest_obstacle(xy.reshape(-1, 2))
        ij = self.to_cell(xy.reshape(-1, 2))
        inside = self._inside(ij)
        on_floor = np.zeros(len(ij), bool)
        on_floor[inside] = np.isfinite(self.floor[ij[inside, 0], ij[inside, 1]])
        if self.occupied is not None:
            on_floor[inside] &= ~self.occupied[ij[inside, 0], ij[inside, 1]]
        d = np.where(on_floor, d, 0.0).reshape(xy.shape[:-1])
        return float(d) if d.ndim == 0 else d

    def collides(self, x, y, radius: float = ROBOT_RADIUS_M) -> np.ndarray | bool:
        """True where a disc of ``radius`` centred at (x, y) touches an obstacle (or leaves the floor)."""
        c = self.clearance(x, y)
        return (c < radius) if isinstance(c, np.ndarray) else bool(c < radius)

    def floor_height(self, x, y) -> np.ndarray | float:
        ij = self.to_cell(np.stack(np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float)), -1))
        flat = ij.reshape(-1, 2)
        out = np.full(len(flat), self.level_z)
        ok = self._inside(flat)
        h = self.floor[flat[ok, 0], flat[ok, 1]]
        out[ok] = np.where(np.isfinite(h), h, self.level_z)
        out = out.reshape(ij.shape[:-1])
        return float(out) if out.ndim == 0 else out

    def is_free(self, x, y) -> np.ndarray | bool:
        ij = self.to_cell(np.stack(np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float)), -1))
        flat = ij.reshape(-1, 2)
        out = np.zeros(len(flat), bool)
        ok = self._inside(flat)
        out[ok] = self.free[flat[ok, 0], flat[ok, 1]]
        out = out.reshape(ij.shape[:-1])
        return bool(out) if out.ndim == 0 else out

    @property
    def free_area_m2(self) -> float:
        return float(self.free.sum()) * self.cell * self.cell

    # ------------------------------------------------------------------ paths
    def _cost(self, kind: str | None = None) -> np.ndarray:
        c = self.cfg
        kind = kind or c.get("path_cost", "clearance")
        if kind == "mixed":
            raise ValueError("nav.path_cost 'mixed' is drawn per path: pass path_cost= to shortest_path")
        if kind not in PATH_COSTS:
            raise ValueError(f"nav.path_cost must be one of {', '.join(PATH_COSTS)}, got {kind!r}")
        if kind == "geodesic":
            return np.where(self.free, 1.0, np.inf)
        pref = c["cost_clearance_m"]
        extra = np.clip((pref - (self.cell_clearance - c["robot_radius_m"])) / pref, 0.0, 1.0)
        cost = 1.0 + c["cost_weight"] * extra
        return np.where(self.free, cost, np.inf)

    def _geodesic_search(self):
        """The minimum-cost-path search (skimage ``MCP_Geometric``) over the navigable cells at unit cost, made once
        per grid: making one walks the whole grid. It serves ``geodesic_from`` alone, whose searches run until no
        cell is left to visit, so each one starts from an empty queue and gives the numbers a new search would
        (a search stopped at an end point leaves entries in skimage's queue that a later full search would pop:
        paths get a new search each)."""
        from skimage.graph import MCP_Geometric

        hit = self._memo.get("geodesic")
        if hit is not None and hit[0] is self.free:
            return hit[1]
        m = MCP_Geometric(np.where(self.free, 1.0, np.inf), fully_connected=True)
        self._memo["geodesic"] = (self.free, m)
        return m

    def geodesic_from(self, start_ij) -> np.ndarray:
        """Geodesic distance (m) over navigable cells from one cell to every cell (inf where unreachable)."""
        cum, _ = self._geodesic_search().find_costs([tuple(int(v) for v in start_ij)])
        return cum * self.cell

    def shortest_path(self, start_xy, goal_xy, path_cost: str | None = None) -> np.ndarray:
        """The minimum-cost path (M, 2) in world coordinates between two navigable points (cost: ``path_cost``,
        by default the grid's ``nav.path_cost``)."""
        from skimage.graph import MCP_Geometric

        s, g = self.to_cell(start_xy), self.to_cell(goal_xy)
        for p, name in ((s, "start"), (g, "goal")):
            if not (self._inside(p) and self.free[p[0], p[1]]):
                raise PathError(f"{name} {tuple(np.round(self.to_world(p), 3))} is not navigable")
        if self.components[s[0], s[1]] != self.components[g[0], g[1]]:
            raise PathError("start and goal are not connected")
        m = MCP_Geometric(self._cost(path_cost), fully_connected=True)
        m.find_costs([tuple(int(v) for v in s)], [tuple(int(v) for v in g)])
        cells = np.array(m.traceback(tuple(int(v) for v in g)))
        return self.to_world(cells)

    def smooth_path(self, path: np.ndarray) -> np.ndarray:
        """Moving-average smoothing over ``smoothing_m``; points that would lose clearance keep their place."""
        w = max(1, int(round(self.cfg["smoothing_m"] / self.cell)))
        if len(path) < 3 or w < 2:
            return path
        sm = moving_average_path(path, w)
        need = self.cfg["robot_radius_m"] + 0.5 * self.cfg["margin_m"]
        ok = self.clearance(sm[:, 0], sm[:, 1]) >= need
        return np.where(ok[:, None], sm, path)

    def _component_cells(self):
        """(ids, shares, {id: cells (K, 2) in row-major order}) of the navigable components, made once per
        components array: every start/goal draw on the grid picks from them."""
        hit = self._memo.get("components")
        if hit is not None and hit[0] is self.components:
            return hit[1]
        ids, counts = np.unique(self.components[self.components > 0], return_counts=True)
        cells = np.argwhere(self.components > 0)
        order = np.argsort(self.components[cells[:, 0], cells[:, 1]], kind="stable")  # row-major within each id
        split = np.split(cells[order], np.cumsum(counts)[:-1]) if len(ids) else []
        out = (ids, counts / counts.sum() if len(ids) else counts, {int(i): c for i, c in zip(ids, split)})
        self._memo["components"] = (self.components, out)
        return out

    def sample_pair(self, rng: np.random.Generator, min_geodesic: float | None = None, tries: int = 30):
        """A (start_xy, goal_xy, geodesic_m) pair in one component, at least ``min_geodesic`` apart."""
        c = self.cfg
        lo = c["min_geodesic_m"] if min_geodesic is None else float(min_geodesic)
        hi = max(lo, c["max_geodesic_m"])
        ids, prob, cells_of = self._component_cells()
        if len(ids) == 0:
            raise PathError("no navigable cells on this floor")
        for _ in range(tries):
            comp = ids[rng.choice(len(ids), p=prob)]
            cells = cells_of[int(comp)]
            s = cells[rng.integers(len(cells))]
            geo = self.geodesic_from(s)
            cand = np.argwhere((geo >= lo) & (geo <= hi) & np.isfinite(geo))
            if len(cand) == 0:
                continue
            g = cand[rng.integers(len(cand))]
            return self.to_world(s), self.to_world(g), float(geo[g[0], g[1]])
        raise PathError(f"no start/goal pair at least {lo} m apart (geodesic) after {tries} tries")


def moving_average_path(path: np.ndarray, w: int) -> np.ndarray:
    """Each point the mean of the 2w + 1 around it (ends padded by repetition); the end points stay."""
    pad = np.concatenate([np.repeat(path[:1], w, 0), path, np.repeat(path[-1:], w, 0)])
    ker = np.ones(2 * w + 1) / (2 * w + 1)
    sm = np.stack([np.convolve(pad[:, k], ker, mode="valid") for k in range(2)], 1)
    sm[0], sm[-1] = path[0], path[-1]
    return sm


def resample_path(path: np.ndarray, spacing: float) -> np.ndarray:
    """Points every ``spacing`` metres of arc length along a polyline (the end point included when it fits)."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    path = path[keep]
    s = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    if s[-1] < spacing:
        return path[[0, -1]] if len(path) > 1 else path
    t = np.arange(0.0, s[-1] + 1e-9, spacing)
    return np.stack([np.interp(t, s, path[:, 0]), np.interp(t, s, path[:, 1])], 1)


def path_yaw(points: np.ndarray) -> np.ndarray:
    """Heading along a resampled path (central differences; the ends use one-sided ones)."""
    if len(points) < 2:
        return np.zeros(len(points))
    g = np.gradient(points, axis=0)
    return np.arctan2(g[:, 1], g[:, 0])


# what navigation settings may be (a crafted benchmark episode carries its own): (low, high) per number
NAV_BOUNDS = {
    "cell_m": (0.01, 1.0), "robot_radius_m": (0.01, 2.0), "margin_m": (0.0, 2.0), "floor_clearance_m": (0.0, 1.0),
    "obstacle_top_m": (0.05, 5.0), "floor_normal_z": (0.0, 1.0), "min_level_area_m2": (0.0, 1e5),
    "level_window_m": (0.0, 5.0), "section_heights": (1, 64), "cost_clearance_m": (0.0, 10.0),
    "cost_weight": (0.0, 1e3), "smoothing_m": (0.0, 10.0), "min_geodesic_m": (0.0, 1e4), "max_geodesic_m": (0.0, 1e5),
    "max_height_range_m": (0.0, 10.0),
}
MAX_GRID_CELLS = 16_000_000  # 200 m x 200 m at 5 cm: far beyond an indoor floor


def check_nav(cfg: dict | None) -> dict:
    """The full navigation settings (defaults + ``cfg``), or ValueError naming the first bad key."""
    if cfg is None:
        cfg = {}
    if not isinstance(cfg, dict):
        raise ValueError(f"navigation settings must be a mapping, got {type(cfg).__name__}")
    c = dict(DEFAULT_NAV)
    c.update(cfg)
    for k, (lo, hi) in NAV_BOUNDS.items():
        v = c[k]
        integer = isinstance(lo, int)
        if not is_real(v, lo, hi, integer=integer):
            raise ValueError(f"nav.{k} = {v!r}: must be {'an integer' if integer else 'a number'} in [{lo}, {hi}]")
        c[k] = int(v) if integer else float(v)
    if c.get("path_cost", "clearance") not in PATH_COSTS:
        raise ValueError(f"nav.path_cost must be one of {', '.join(PATH_COSTS)}, got {c.get('path_cost')!r}")
    return c


def build_navgrids(scene: Scene, cfg: dict | None = None, renderer=None) -> list[NavGrid]:
    """One NavGrid per floor level of the scene (largest navigable area first)."""
    from scipy import ndimage

    from .render import Renderer

    c = check_nav(cfg)
    res = float(c["cell_m"])
    # the scene is checked once here, before anything indexes by its coordinates (clearance_kernel has no bounds
    # checks of its own beyond those it makes once per point set)
    where = scene.spec.get("path") or scene.name or "the scene"
    if not len(scene.vertices) or not len(scene.faces):
        raise ValueError(f"{where}: the mesh holds no triangles")
    lo, hi = scene.bounds
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise ValueError(f"{where}: vertices with NaN or infinite coordinates (a damaged mesh)")
    ext = (hi[:2] - lo[:2]) / res  # inf when the coordinates span more than a float64 holds
    if not np.isfinite(ext).all() or float(ext[0] + 2) * float(ext[1] + 2) > 4 * MAX_GRID_CELLS:
        raise ValueError(f"{where}: the mesh spans {hi[0] - lo[0]:.3g} m x {hi[1] - lo[1]:.3g} m, a navigation grid of "
                         f"more than {MAX_GRID_CELLS:,} cells at nav.cell_m {res:g}: the scene is too large, or "
                         f"cell_m too small")
    nx = int(math.ceil(ext[0])) + 1
    ny = int(math.ceil(ext[1])) + 1
    if nx * ny > MAX_GRID_CELLS:
        raise ValueError(f"{where}: a navigation grid of {nx} x {ny} cells ({(hi[0] - lo[0]):.0f} m x {(hi[1] - lo[1]):.0f} m at "
                         f"nav.cell_m {res:g}) is more than {MAX_GRID_CELLS:,}: the scene is too large, or cell_m too small")
    r = renderer or Renderer(scene, threads=1)
    origin = lo[:2].astype(np.float64)
    ix, iy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    xs = origin[0] + ix.ravel() * res
    ys = origin[1] + iy.ravel() * res
    zs, faces = _multi_hits(r, xs, ys, hi[2] + 0.5)
    # up-facing hits, the normals gathered from one column (not (F, 3) rows); a miss (-1) reads the last face's
    # and is masked
    normal_z = np.ascontiguousarray(scene.face_normals()[:, 2])
    is_floor = (faces >= 0) & (normal_z[faces] > c["floor_normal_z"])

    # floor levels: heights (0.1 m bins) covering enough area, merged within the window
    fz = zs[is_floor]
    if len(fz) == 0:
        return []
    bins = np.round(fz / 0.1).astype(np.int64)
    ub, uc = np.unique(bins, return_counts=True)
    order = np.argsort(-uc)
    levels: list[float] = []
    min_cells = c["min_level_area_m2"] / (res * res)
    for k in order:
        if uc[k] < min_cells:
            break
        z = float(np.median(fz[bins == ub[k]]))
        if all(abs(z - L) > 2 * c["level_window_m"] for L in levels):
            levels.append(z)

    tri = scene.vertices[scene.faces]  # cut at every level's section heights
    grids = []
    for L in levels:
        win = is_floor & (np.abs(zs - L) <= c["level_window_m"])
        # the highest floor candidate within the window (a rug above the floor wins over the floor)
        zf = np.where(win, zs, -np.inf).max(axis=0)
        has = np.isfinite(zf)
        band_lo = zf + c["floor_clearance_m"]
        band_hi = zf + c["obstacle_top_m"]
        col = ((zs > band_lo[None]) & (zs < band_hi[None]) & (faces >= 0)).any(axis=0)
        floor = np.where(has, zf, np.nan).reshape(nx, ny)
        blocked = (~has | col).reshape(nx, ny)
        heights = L + c["floor_clearance_m"] + (np.arange(c["section_heights"]) + 0.5) / c["section_heights"] * (
            c["obstacle_top_m"] - c["floor_clearance_m"]) + 0.00137
        segs = np.concatenate([mesh_sections(scene, h, tri) for h in heights]) if len(heights) else np.zeros((0, 2, 2))
        sec_pts = _sample_segments(segs, 0.01)
        sec_ij = np.rint((sec_pts - origin) / res).astype(np.int64)
        ok = (sec_ij[:, 0] >= 0) & (sec_ij[:, 1] >= 0) & (sec_ij[:, 0] < nx) & (sec_ij[:, 1] < ny)
        sec_mask = np.zeros((nx, ny), bool)
        sec_mask[sec_ij[ok, 0], sec_ij[ok, 1]] = True
        occupied = blocked | sec_mask
        # boundary cells of blocked areas that no section explains (floor edges, column obstacles)
        edge = blocked & ~sec_mask & ndimage.binary_dilation(~occupied, structure=np.ones((3, 3), bool))
        pts = np.concatenate([sec_pts, origin + np.argwhere(edge) * res])
        g = NavGrid(origin=origin, cell=res, level_z=float(L), floor=floor, free=np.zeros((nx, ny), bool),
                    components=np.zeros((nx, ny), np.int32), cell_clearance=np.zeros((nx, ny)),
                    obstacle_points=pts, occupied=occupied, cfg=c)
        cand = ~occupied
        clear = np.zeros((nx, ny))
        if cand.any():
            cx_, cy_ = np.nonzero(cand)
            d = g.nearest_obstacle(np.stack([origin[0] + cx_ * res, origin[1] + cy_ * res], 1))
            clear[cx_, cy_] = d
        g.cell_clearance = clear
        g.free = cand & (clear > c["robot_radius_m"] + c["margin_m"])
        lab, _ = ndimage.label(g.free, structure=np.ones((3, 3), bool))
        g.components = lab.astype(np.int32)
        grids.append(g)
    grids.sort(key=lambda g: -g.free_area_m2)
    return grids


@dataclass
class Episode:
    """A planned path: resampled poses on one floor, plus how it was made."""

    position: np.ndarray  # (T, 2)
    yaw: np.ndarray  # (T,)
    floor_z: np.ndarray  # (T,)
    start: np.ndarray
    goal: np.ndarray
    geodesic_m: float
    level_z: float
    path_cost: str = "clearance"  # the cost it was planned with (a draw of "mixed" records which)


def plan_episode(grid: NavGrid, rng: np.random.Generator, spacing: float, tries: int = 10) -> Episode:
    """Sample start/goal, plan, smooth, resample every ``spacing`` m, and check height range and clearance."""
    c = grid.cfg
    last = "no attempt"
    kind = c.get("path_cost", "clearance")
    if kind == "mixed":  # one draw per episode, before any other: the same seed gives the same kind
        kind = ("clearance", "geodesic")[int(rng.integers(2))]
    for _ in range(tries):
        start, goal, geo = grid.sample_pair(rng)
        path = grid.smooth_path(grid.shortest_path(start, goal, kind))
        pts = resample_path(path, spacing)
        if len(pts) < 2:
            last = "path too short"
            continue
        fz = grid.floor_height(pts[:, 0], pts[:, 1])
        if float(fz.max() - fz.min()) > c["max_height_range_m"]:
            last = f"height range {fz.max() - fz.min():.3f} m (stairs)"
            continue
        if np.any(grid.clearance(pts[:, 0], pts[:, 1]) <= c["robot_radius_m"]):
            last = "a resampled pose lost clearance"
            continue
        return Episode(pts, path_yaw(pts), fz, start, goal, geo, grid.level_z, kind)
    raise PathError(f"no acceptable path after {tries} tries (last: {last})")


# ---------------------------------------------------------------------------------------------- is it a floor?
FLOOR_CHECK = {
    "samples": 256,  # navigable cells probed per level (evenly strided, so deterministic)
    "ceiling_share": 0.5,  # at least this share of them has a surface overhead (else open sky: a roof, the outside)
    "min_room_height_m": 1.5,  # median free height above the floor (else a crawl space under furniture)
    "open_view_share": 0.5,  # at most this share of horizontal rays at 0.5 m may leave the scene unhit
    "below_tolerance_m": 0.03,  # surfaces this close under the floor are part of it (rugs, doubled sheets, noise)
    "ground_share": 0.5,  # a ground floor is the lowest surface under at least this share of its cells
}


@dataclass
class FloorCheck:
    """What probing rays found about one floor level (``check_floor``); ``problem`` is None for a plausible floor."""

    level_z: float
    free_area_m2: float
    ceiling_share: float  # share of probed cells with a surface straight above
    room_height_m: float  # median free height above the floor where there is a ceiling (inf: none)
    open_view_share: float  # share of horizontal rays at 0.5 m that hit nothing
    lowest_share: float  # share of probed cells with nothing under the floor (beyond below_tolerance_m)
    problem: str | None = None

    @property
    def ground(self) -> bool:
        return self.problem is None and self.lowest_share >= FLOOR_CHECK["ground_share"]

    def describe(self) -> str:
        height = f"median room height {self.room_height_m:.2f} m" if math.isfinite(self.room_height_m) else "none"
        return (f"level z={self.level_z:.2f} m ({self.free_area_m2:.0f} m2): ceiling over {self.ceiling_share:.0%} "
                f"({height}), horizontal rays open {self.open_view_share:.0%}, "
                f"nothing under the floor at {self.lowest_share:.0%}")


def check_floor(grid: NavGrid, renderer, eye_m: float = 0.5) -> FloorCheck:
    """Probe a level with rays from its navigable cells: is there a ceiling (and room under it), do views at camera
    height see an enclosed room, and is the floor the lowest surface there (a ground floor) or a slab over
    something? A scene loaded with the wrong up axis puts the "floor" on a wall (a slab over the rooms beside it)
    or on the outside of the building (open sky); a real floor has a ceiling, walls around, and, on the ground
    storey, nothing under it."""
    k = FLOOR_CHECK
    ij = np.argwhere(grid.free)
    if len(ij) == 0:
        return FloorCheck(grid.level_z, 0.0, 0.0, 0.0, 1.0, 0.0, "no navigable cells")
    ij = ij[np.linspace(0, len(ij) - 1, min(len(ij), k["samples"])).round().astype(np.int64)]
    xy = grid.to_world(ij)
    fz = grid.floor[ij[:, 0], ij[:, 1]]
    n = len(xy)
    up = np.tile(np.array([0.0, 0.0, 1.0], np.float32), (n, 1))
    prim, dist = renderer.cast(np.c_[xy, fz + 0.02], up)
    ceiling = prim >= 0
    height = float(np.median(dist[ceiling] + 0.02)) if ceiling.any() else math.inf
    prim_b, _ = renderer.cast(np.c_[xy, fz - k["below_tolerance_m"]], -up)
    lowest = float((prim_b < 0).mean())
    ang = np.arange(16) * (2 * math.pi / 16)
    dirs = np.c_[np.cos(ang), np.sin(ang), np.zeros(16)].astype(np.float32)
    prim_h, _ = renderer.cast(np.repeat(np.c_[xy, fz + eye_m], 16, axis=0), np.tile(dirs, (n, 1)))
    open_view = float((prim_h < 0).mean())
    fc = FloorCheck(grid.level_z, grid.free_area_m2, float(ceiling.mean()), height, open_view, lowest)
    if fc.ceiling_share < k["ceiling_share"]:
        fc.problem = "open sky above (a roof or the outside of the building, not a room's floor)"
    elif fc.open_view_share > k["open_view_share"]:
        fc.problem = "most views at camera height see no walls (outside the building)"
    elif fc.room_height_m < k["min_room_height_m"]:
        fc.problem = f"room height {fc.room_height_m:.2f} m (a crawl space, not a room)"
    return fc
