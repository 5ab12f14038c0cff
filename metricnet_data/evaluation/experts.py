"""The privileged planners: the true path ahead along the topomap, and the expert that plans on the navigable grid.

``--policy oracle-topomap`` follows ``true_path_ahead`` (the topomap polyline ahead of the robot, as it is);
``--policy oracle`` follows ``planned_path_ahead``: a shortest path on the simulator's grid for the episode's robot
radius, keeping a few centimetres clear of the footprint limit where there is room, so its own waypoints never cut
a corner. Both give metric waypoints in the robot frame; ``OraclePolicy`` hands them to the loop normalised, as a
policy's output would be. The oracle scale (``controllers.OracleScale``) reads ``true_path_ahead``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.geometry import to_local
from ..core.robot import ROBOT_RADIUS_M


def _resample(poly: np.ndarray, spacing: float, count: int) -> np.ndarray:
    """``count`` points at arc lengths spacing, 2*spacing, ... along poly (clamped at its end)."""
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    want = np.minimum(spacing * np.arange(1, count + 1), s[-1])
    x = np.interp(want, s, poly[:, 0])
    y = np.interp(want, s, poly[:, 1])
    return np.stack([x, y], axis=1)


def _next_node(nodes: np.ndarray, progress: int, p: np.ndarray, window: int) -> int:
    """The topomap node after the robot's projection onto the polyline near its progress."""
    n = len(nodes)
    lo = max(0, progress - window)
    hi = min(n - 1, progress + window)
    best_i, best_d, best_t = lo, math.inf, 0.0
    for i in range(lo, max(hi, lo + 1)):
        if i + 1 >= n:
            break
        a, b = nodes[i], nodes[i + 1]
        ab = b - a
        L2 = float(ab @ ab)
        t = 0.0 if L2 < 1e-12 else float(np.clip((p - a) @ ab / L2, 0.0, 1.0))
        d = float(np.linalg.norm(a + t * ab - p))
        if d < best_d - 1e-12:
            best_i, best_d, best_t = i, d, t
    nxt = best_i + 1 if best_t > 0.0 or best_i + 1 < n else best_i
    return min(nxt, n - 1)


def _waypoints_along(poly: np.ndarray, p: np.ndarray, yaw: float, spacing: float, horizon: int) -> np.ndarray:
    length = float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum()) if len(poly) > 1 else 0.0
    if length < 1e-9:
        pts = np.repeat(p[None], horizon, axis=0)
    else:
        step = spacing if length >= spacing * horizon else length / horizon
        pts = _resample(poly, step, horizon)
    return to_local(pts, p, float(yaw))


def true_path_ahead(
    nodes: np.ndarray, progress: int, pose: np.ndarray, spacing: float, horizon: int = 8, window: int = 12
) -> np.ndarray:
    """The topomap path ahead of the robot, in the robot frame: (horizon, 2) metric waypoints ``spacing`` apart.

    The robot's position is projected onto the topomap polyline near its progress; the path runs from the robot
    to the next node after the projection and then along the topomap to the goal. Near the goal the remaining
    length is split into ``horizon`` equal steps (phi shrinks), and at the goal all waypoints are the goal.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    p = np.asarray(pose[:2], dtype=np.float64)
    nxt = _next_node(nodes, progress, p, window)
    poly = np.concatenate([p[None], nodes[nxt:]], axis=0)
    return _waypoints_along(poly, p, float(pose[2]), spacing, horizon)


@dataclass(frozen=True)
class ExpertConfig:
    """The privileged expert's planner (``--policy oracle``).

    A shortest path on the navigable grid (cells where the footprint fits) from the robot to the topomap node
    ``horizon`` steps ahead, then the topomap onwards. Cells within ``prefer_m`` of the footprint limit cost up to
    ``1 + weight`` times their length, so the path keeps a few centimetres where there is room: a 0.25 m chord
    round a corner at 0.21 m clears a 0.17 m footprint. ``robot_radius``: the episode's (the loop passes the
    world's)."""

    robot_radius: float = ROBOT_RADIUS_M
    prefer_m: float = 0.1
    weight: float = 8.0
    smoothing_m: float = 0.15


def _expert_cost(grid, cfg: ExpertConfig) -> np.ndarray:
    key = (cfg.robot_radius, cfg.prefer_m, cfg.weight)
    cached = getattr(grid, "_expert_cost_cache", None)
    if cached is not None and cached[0] == key:
        return cached[1]
    free = grid.free & (grid.cell_clearance >= cfg.robot_radius)
    room = grid.cell_clearance - cfg.robot_radius
    cost = np.where(free, 1.0 + cfg.weight * np.clip((cfg.prefer_m - room) / cfg.prefer_m, 0.0, 1.0), np.inf)
    grid._expert_cost_cache = (key, cost)
    return cost


def _expert_mcp(grid, cfg: ExpertConfig, cost: np.ndarray):
    """The minimum-cost-path search over the expert's cost, built once per grid and settings: building it walks
    the whole grid, and ``find_costs`` resets its state on every call, so one object serves every plan. A search
    stopped at its goal leaves entries in skimage's queue (its reset keeps their count); they hold infinite
    costs ahead of every new entry, so a later search that reaches its goal pops the cells a new object would, in
    the same order, and one that runs out of reachable cells finds no plan either way: every plan is the one a new
    object gives, whatever the plans before it (and whichever of them ``_expert_plan`` remembered)."""
    from skimage.graph import MCP_Geometric

    key = (cfg.robot_radius, cfg.prefer_m, cfg.weight)
    cached = getattr(grid, "_expert_mcp_cache", None)
    if cached is not None and cached[0] == key and cached[1] is cost:
        return cached[2]
    m = MCP_Geometric(cost, fully_connected=True)
    grid._expert_mcp_cache = (key, cost, m)
    return m


PLAN_MEMO = 2048
"""Plans a grid remembers (``_expert_plan``; a plan is a few dozen cells, about 1 kB); beyond that many it forgets
them all and starts again."""


def _expert_plan(grid, cfg: ExpertConfig, cost: np.ndarray, s: np.ndarray, g: np.ndarray) -> np.ndarray | None:
    """The cells (M, 2) of the minimum-cost path from cell ``s`` to cell ``g`` over ``cost`` (None: unreachable).

    A plan depends only on the cost array and the two cells, and the search is deterministic, so each grid keeps
    the plans it has made: the runs of one episode (its seeds, scales and controls) start from the same cells and
    often retrace one another's poses, and a repeated query returns the same cells without a search."""
    key = (cfg.robot_radius, cfg.prefer_m, cfg.weight, int(s[0]), int(s[1]), int(g[0]), int(g[1]))
    memo = getattr(grid, "_expert_plan_memo", None)
    if memo is None or memo[0] is not cost:
        memo = (cost, {})
        grid._expert_plan_memo = memo
    plans = memo[1]
    if key in plans:
        return plans[key]
    m = _expert_mcp(grid, cfg, cost)
    cum, _ = m.find_costs([(key[3], key[4])], [(key[5], key[6])])
    ij = np.array(m.traceback((key[5], key[6])), dtype=np.int64) if np.isfinite(cum[key[5], key[6]]) else None
    if ij is not None:
        ij.setflags(write=False)
    if len(plans) >= PLAN_MEMO:
        plans.clear()
    plans[key] = ij
    return ij


def _free_cell_near(grid, cost: np.ndarray, xy: np.ndarray, reach: int = 3):
    """The finite-cost cell within ``reach`` cells of ``xy``'s cell nearest to ``xy`` (ties: the first in row-major
    order of the offsets), or None."""
    ij = grid.to_cell(xy)
    off = np.arange(-reach, reach + 1)
    cells = ij + np.stack(np.meshgrid(off, off, indexing="ij"), axis=-1).reshape(-1, 2)
    cells = cells[grid._inside(cells)]
    cells = cells[np.isfinite(cost[cells[:, 0], cells[:, 1]])]
    if not len(cells):
        return None
    d = np.linalg.norm(grid.to_world(cells) - np.asarray(xy, dtype=np.float64), axis=1)
    return cells[int(np.argmin(d))]


def planned_path_ahead(
    grid, nodes: np.ndarray, progress: int, pose: np.ndarray, spacing: float, horizon: int = 8, window: int = 12,
    cfg: ExpertConfig = ExpertConfig(),
) -> np.ndarray | None:
    """The expert's path ahead in the robot frame, (horizon, 2) metres ``spacing`` apart, planned on ``grid`` (a
    ``sim.navgrid.NavGrid``) from the robot's pose; None when no plan exists (the caller falls back to the
    topomap polyline)."""
    nodes = np.asarray(nodes, dtype=np.float64)
    p = np.asarray(pose[:2], dtype=np.float64)
    n = len(nodes)
    # the node ``horizon`` + 1 past the progress (not past the projection onto the polyline, which can jump to a
    # later pass of a folded path: nodes beyond the localiser's window would never count as reached)
    target = min(int(progress) + horizon + 1, n - 1)
    cost = _expert_cost(grid, cfg)
    s = _free_cell_near(grid, cost, p)
    g = _free_cell_near(grid, cost, nodes[target])
    if s is None or g is None:
        return None
    ij = _expert_plan(grid, cfg, cost, s, g)
    if ij is None:
        return None
    cells = grid.to_world(ij)
    path = np.concatenate([p[None], cells[1:], nodes[target + 1:]], axis=0)
    w = max(1, int(round(cfg.smoothing_m / grid.cell)))
    if len(path) > 2 * w + 1:  # the grid's 8-connected staircase, smoothed where that keeps the clearance
        from ..sim.navgrid import moving_average_path

        sm = moving_average_path(path, w)
        keep = grid.clearance(sm[:, 0], sm[:, 1]) >= np.minimum(
            grid.clearance(path[:, 0], path[:, 1]), cfg.robot_radius + 0.5 * cfg.prefer_m)
        path = np.where(keep[:, None], sm, path)
    return _waypoints_along(path, p, float(pose[2]), spacing, horizon)


@dataclass
class OraclePolicy:
    """A privileged policy: the path ahead, normalised by its own phi (validates the harness; ignores images and
    guidance). ``planner=True`` (``--policy oracle``): the expert's plan on the simulator's grid
    (``planned_path_ahead``); ``planner=False`` (``--policy oracle-topomap``): the topomap polyline ahead."""

    name: str = "oracle"
    privileged: bool = True
    planner: bool = True
    _path: np.ndarray | None = None

    def observe(self, path_ahead: np.ndarray) -> None:
        self._path = np.asarray(path_ahead, dtype=np.float64)

    def sample(self, context, goal, num_samples: int, guidance=None, generator=None) -> np.ndarray:
        from ..core.labels import phi_from_waypoints

        if self._path is None:
            raise RuntimeError("the oracle policy needs observe(path_ahead) before sample()")
        phi = float(phi_from_waypoints(self._path))
        wp = self._path / phi if phi > 1e-9 else np.tile(np.array([[1.0, 0.0]]), (len(self._path), 1)) * np.arange(
            1, len(self._path) + 1
        )[:, None] * 1e-6
        return np.repeat(wp[None].astype(np.float32), int(num_samples), axis=0)
