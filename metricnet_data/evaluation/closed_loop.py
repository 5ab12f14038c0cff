"""The closed loop: render, localise against the topomap, sample the policy, scale, control, check collisions.

One episode = one topomap, one seed, one condition (policy x scale x controller [x guidance]). The loop follows
``specs/method.md`` ("Simulation benchmark"):

* the observation is rendered at the agent's pose with the episode's camera; the context is the last 4 frames
  (oldest first; the first frame repeated at the start);
* localisation uses the true pose: a node counts as reached within 0.5 m; the goal image is the node 3 ahead of
  the closest reached node (exploration mode passes no goal);
* the policy's normalised waypoints are made metric by the scale (MetricNet and the oracle: renormalised to mean
  step 1, then times phi; the constant scale: the raw output times v_max / f, the paper's tuned-scale equation),
  then executed by the controller up to waypoint T_W, checking the disc footprint (radius 0.17 m) along the motion;
* the score freezes at the first collision;
* the budget (``LoopConfig.budget``): by default simulated *time*, ``budget_factor`` x the episode's path length
  / v_max, with each position-control step taking its rotate-translate time (turn at w_max, drive at v_max) and
  each velocity step one control period, so both controllers could finish every episode; ``"steps"`` is the
  literal 500-step budget, under which velocity control (at most v_max / f = 0.05 m a step, 25 m in 500 steps)
  cannot finish long episodes at all. See ``docs/benchmark.md``.

Metrics: navigation = fraction of the topomap reached before the first collision, counted from the spawn: (highest
reached node - nodes already reached at the spawn) / (last node - nodes reached at the spawn), so a robot that
never moves scores 0 and one at the goal 1; exploration = metres travelled before the first collision.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Callable, Protocol

import numpy as np

from ..core.geometry import to_local
from .controllers import (
    ConstantScale,
    ControlConfig,
    NetworkScale,
    OracleScale,
    ScaleContext,
    apply_scale,
    execute,
)
from .metricnav import MetricNavConfig, NaviDiffusorConfig

ROBOT_RADIUS = 0.17  # TurtleBot 4
# "oracle": the privileged expert (plans on the simulator's navigable grid from wherever the robot is, keeping
# clear of the footprint limit, so its own waypoints never cut a corner); "oracle-topomap": the topomap polyline
# ahead as it is (its 0.25 m chords cut the corners of clearance-limit episodes: a harness-free lower bound).
ORACLES = ("oracle", "oracle-topomap")
SELECTIONS = ("first", "medoid", "mean")
GUIDANCE = ("none", "metricnav", "navidiffusor", "metricnav-no-goal")
DEPTH_SOURCES = ("model", "sim")
BUDGETS = ("time", "steps")
METRICNAV_VELOCITY_TW = 1  # the paper benchmarks MetricNav under velocity control with T_W = 1


def paper_target_index(guidance: str, control: str, default: int = 3, metricnav_velocity: int = METRICNAV_VELOCITY_TW):
    """T_W of a condition as the paper runs it: 3 everywhere, except MetricNav under velocity control (1)."""
    return int(metricnav_velocity) if (guidance == "metricnav" and control == "velocity") else int(default)


class World(Protocol):
    """What the loop needs from a simulator (see ``sim_world.SimWorld``)."""

    def render(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """(rgb uint8 (H, W, 3), depth float32 (H, W) metres, the camera's depth convention)."""

    def collides(self, x: float, y: float) -> bool:
        """Whether the robot footprint centred at (x, y) intersects the scene."""


class Policy(Protocol):
    def sample(self, context, goal, num_samples: int, guidance=None, generator=None) -> np.ndarray: ...


@dataclass(frozen=True)
class Condition:
    """One column/row cell of the results table."""

    policy: str = "oracle"  # "oracle" or a training run folder
    scale: str = "oracle"  # "constant", "constant-renorm", "oracle" or "scalenet:RUN"
    control: str = "position"  # "position" or "velocity"
    guidance: str = "none"  # "none", "metricnav", "navidiffusor" or "metricnav-no-goal"
    target_index: int | None = None  # T_W; None: LoopConfig.control.target_index (3)
    depth: str = ""  # guided conditions: "model" (Depth-Anything-V2) or "sim"; "": LoopConfig.depth_source

    @property
    def label(self) -> str:
        pol = "oracle" if self.policy == "oracle" else _short(self.policy)
        sc = "scalenet" if self.scale.startswith("scalenet") else self.scale
        g = "" if self.guidance == "none" else f"+{self.guidance}"
        if self.guidance != "none" and self.depth == "sim":
            g += "(sim depth)"
        paper = paper_target_index(self.guidance, self.control)
        tw = "" if self.target_index is None or self.target_index == paper else f"/T_W={self.target_index}"
        return f"{pol}{g}/{sc}/{self.control}{tw}"


def _short(path: str) -> str:
    from pathlib import Path

    p = Path(path)
    return p.name or str(p)


@dataclass
class LoopConfig:
    # the budget: "time" (default) = budget_factor x path length / v_max of simulated time; "steps" = max_steps
    budget: str = "time"
    budget_factor: float = 2.0
    max_steps: int | None = None  # a cap on steps (both budgets); None: 500 with the "steps" budget, none with time
    reach_radius: float = 0.5
    goal_offset: int = 3
    robot_radius: float = ROBOT_RADIUS
    mode: str = "navigation"  # or "exploration"
    # plain policies: NoMaD's deployment samples 8 and executes the first; the first of K i.i.d. samples has the
    # same distribution as a single sample, so 1 by default (8x less denoising work); set 8 to copy NoMaD exactly
    num_samples: int = 1
    # how a plain policy's num_samples samples become the executed plan: "first" (NoMaD's deployment), "medoid"
    # (the sample nearest the others: the policy's typical plan, robust to a stray sample and to a second mode) or
    # "mean" (the waypoint-wise mean); see docs/benchmark.md, section 13
    select: str = "first"
    window: int = 12  # localisation window: nodes progress-window..progress+window can be reached
    control: ControlConfig = field(default_factory=ControlConfig)
    metricnav: MetricNavConfig = field(default_factory=MetricNavConfig)
    navidiffusor: NaviDiffusorConfig = field(default_factory=NaviDiffusorConfig)
    constant_phi: float | None = None  # default: control.v_max / control.rate_hz
    # guided conditions' depth unless the condition names one: "model" (Depth-Anything-V2 metric, the paper's) or
    # "sim" (the renderer's ground truth: the ablation, labelled "sim depth" everywhere)
    depth_source: str = "model"
    record_path: bool = True
    # the context frames: "distance" (default) = the 4 frames the robot saw at the last step's waypoint spacing
    # apart along its path (training's context frames are spaced as its waypoints: t - c * stride), a frame
    # rendered at every executed waypoint; "steps" = the frames of the last 4 control steps (an ablation)
    context: str = "distance"
    # where mesh scenes may be read from (``eval sim --scene-dir``): a benchmark episode names its scene file, and a
    # crafted one could name any file; None: procedural scenes only
    scene_dir: str | None = None

    def to_dict(self) -> dict:
        return asdict(self)

    def step_cap(self) -> int | None:
        if self.max_steps is not None:
            return int(self.max_steps)
        return 500 if self.budget == "steps" else None

    def time_limit(self, path_length: float) -> float:
        """Simulated seconds an episode of ``path_length`` metres may take (inf with the step budget)."""
        if self.budget == "steps":
            return math.inf
        if self.budget != "time":
            raise ValueError(f"unknown budget {self.budget!r}: use {' or '.join(BUDGETS)}")
        return float(self.budget_factor) * float(path_length) / float(self.control.v_max)

    def budget_key(self) -> str:
        """Short form for result rows: ``time:2x`` (``,cap:N`` when capped) or ``steps:N``."""
        cap = self.step_cap()
        if self.budget == "steps":
            return f"steps:{cap}"
        return f"time:{self.budget_factor:g}x" + (f",cap:{cap}" if cap is not None else "")

    def describe_budget(self) -> str:
        cap = self.step_cap()
        capped = f", capped at {cap} steps" if cap is not None and self.budget == "time" else ""
        if self.budget == "steps":
            return f"step budget: {cap} steps per episode (one plan and one control period or motion per step)"
        return (f"time budget: {self.budget_factor:g} x the episode's path length / v_max ({self.control.v_max:g} m/s) "
                f"of simulated time; a position-control step takes its rotate-translate time, a velocity step one "
                f"control period (1/{self.control.rate_hz:g} s), so both controllers could finish every "
                f"episode{capped}")


@dataclass
class EpisodeResult:
    episode_id: str
    seed: int
    condition: Condition
    mode: str
    steps: int
    reached_index: int
    num_nodes: int
    fraction: float  # navigation score
    distance: float  # exploration score (metres before the first collision)
    collided: bool
    success: bool
    collision_step: int | None
    path: np.ndarray | None = None  # (M, 3) poses, for plots
    seconds: float = 0.0
    timings: dict = field(default_factory=dict)  # seconds spent in render / plan / control
    start_index: int = 0  # nodes already reached at the spawn (within the reach radius)
    target_index: int = 3  # T_W used
    depth: str = "none"  # depth behind the guidance: "model", "sim" or "none" (no guidance)
    policy_kind: str = ""  # "nomad", "flownav", "oracle", ... (from the run folder)
    sim_time: float = 0.0  # simulated seconds the episode took
    time_limit: float = math.inf  # the time budget (inf with the step budget)
    budget: str = ""  # LoopConfig.budget_key()
    plan: str = "first/1"  # plain policies: LoopConfig.select / num_samples; guided ones: guided / samples drawn

    def row(self) -> dict:
        d = {
            "episode": self.episode_id,
            "seed": self.seed,
            "policy": self.condition.policy,
            "policy_kind": self.policy_kind,
            "scale": self.condition.scale,
            "control": self.condition.control,
            "guidance": self.condition.guidance,
            "target_index": self.target_index,
            "depth": self.depth,
            "condition": self.condition.label,
            "mode": self.mode,
            "steps": self.steps,
            "sim_time": self.sim_time,
            "time_limit": self.time_limit if math.isfinite(self.time_limit) else -1.0,
            "budget": self.budget,
            "plan": self.plan,
            "protocol": 2,
            "start_index": self.start_index,
            "reached_index": self.reached_index,
            "num_nodes": self.num_nodes,
            "fraction": self.fraction,
            "distance": self.distance,
            "collided": self.collided,
            "success": self.success,
            "collision_step": -1 if self.collision_step is None else self.collision_step,
            "seconds": self.seconds,
        }
        return d


# ---------------------------------------------------------------------------------------------------------
# Localisation against the topomap and the true path ahead


class Localiser:
    """Tracks reached nodes (true pose within ``radius``) inside a window around the progress so far."""

    def __init__(self, nodes: np.ndarray, radius: float, window: int):
        self.nodes = np.asarray(nodes, dtype=np.float64)
        self.radius = float(radius)
        self.window = int(window)
        self.progress = 0  # highest reached node (node 0: the spawn)
        self.closest = 0

    def update(self, points: np.ndarray) -> None:
        """Points (M, 2) the robot passed through, in order."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        n = len(self.nodes)
        while True:  # the window follows the progress made along this motion
            lo = max(0, self.progress - self.window)
            hi = min(n, self.progress + self.window + 1)
            d = np.linalg.norm(self.nodes[None, lo:hi] - pts[:, None], axis=2)
            near = np.flatnonzero((d <= self.radius).any(axis=0))
            new = int(lo + near.max()) if near.size else self.progress
            if new <= self.progress:
                break
            self.progress = new
        # closest reached node to the final point
        p = pts[-1]
        lo = max(0, self.progress - self.window)
        hi = self.progress + 1
        d = np.linalg.norm(self.nodes[lo:hi] - p, axis=1)
        if d.size and d.min() <= self.radius:
            self.closest = int(lo + np.argmin(d))

    @property
    def done(self) -> bool:
        return self.progress >= len(self.nodes) - 1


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
    round a corner at 0.21 m clears the 0.17 m footprint."""

    robot_radius: float = ROBOT_RADIUS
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


def _free_cell_near(grid, cost: np.ndarray, xy: np.ndarray, reach: int = 3):
    ij = grid.to_cell(xy)
    best, best_d = None, math.inf
    for di in range(-reach, reach + 1):
        for dj in range(-reach, reach + 1):
            c = ij + np.array([di, dj])
            if not grid._inside(c) or not np.isfinite(cost[c[0], c[1]]):
                continue
            d = float(np.linalg.norm(grid.to_world(c) - xy))
            if d < best_d:
                best, best_d = c, d
    return best


def planned_path_ahead(
    grid, nodes: np.ndarray, progress: int, pose: np.ndarray, spacing: float, horizon: int = 8, window: int = 12,
    cfg: ExpertConfig = ExpertConfig(),
) -> np.ndarray | None:
    """The expert's path ahead in the robot frame, (horizon, 2) metres ``spacing`` apart, planned on ``grid`` (a
    ``sim.navgrid.NavGrid``) from the robot's pose; None when no plan exists (the caller falls back to the
    topomap polyline)."""
    from skimage.graph import MCP_Geometric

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
    m = MCP_Geometric(cost, fully_connected=True)
    cum, _ = m.find_costs([tuple(int(v) for v in s)], [tuple(int(v) for v in g)])
    if not np.isfinite(cum[g[0], g[1]]):
        return None
    cells = grid.to_world(np.array(m.traceback(tuple(int(v) for v in g))))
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


# ---------------------------------------------------------------------------------------------------------
# Building the pieces of a condition (inside worker processes)


MODEL_CACHE: dict = {}  # per worker process: model handles by run folder (ray_runner fills it from the object store)
_CACHE = MODEL_CACHE  # its old name


def make_policy(spec: str):
    if spec == "oracle":
        return OraclePolicy()
    if spec == "oracle-topomap":
        return OraclePolicy(name="oracle-topomap", planner=False)
    key = ("policy", spec)
    if key not in MODEL_CACHE:
        from ..models import load_policy

        MODEL_CACHE[key] = load_policy(spec)
    return MODEL_CACHE[key]


def make_scale(spec: str, cfg: LoopConfig):
    default_phi = cfg.constant_phi if cfg.constant_phi is not None else cfg.control.constant_phi
    if spec == "constant":
        return ConstantScale(default_phi)
    if spec.startswith("constant:"):
        return ConstantScale(float(spec.split(":", 1)[1]))
    if spec == "constant-renorm":
        return ConstantScale(default_phi, name="constant-renorm", renormalise=True)
    if spec.startswith("constant-renorm:"):
        return ConstantScale(float(spec.split(":", 1)[1]), name="constant-renorm", renormalise=True)
    if spec == "oracle":
        return OracleScale()
    if spec.startswith("scalenet:"):
        run = spec.split(":", 1)[1]
        key = ("scale", run)
        if key not in MODEL_CACHE:
            from ..models import load_scalenet

            MODEL_CACHE[key] = load_scalenet(run)
        return NetworkScale(MODEL_CACHE[key])
    raise ValueError(f"unknown scale {spec!r}: use constant, constant:PHI, constant-renorm[:PHI], oracle or scalenet:RUN")


def _as_generator(seed: int):
    import torch

    g = torch.Generator()
    g.manual_seed(int(seed) & ((1 << 63) - 1))
    return g


# ---------------------------------------------------------------------------------------------------------
# The loop


def plan_step(
    policy,
    scale,
    context: list[np.ndarray],
    goal: np.ndarray | None,
    frame_depth: np.ndarray | None,
    camera,
    cond: Condition,
    cfg: LoopConfig,
    sctx: ScaleContext,
    generator,
    depth_model=None,
    seed: int = 0,
) -> np.ndarray:
    """Metric waypoints (8, 2) to execute for this step."""
    if cond.guidance == "none":
        wp = np.asarray(policy.sample(context, goal, cfg.num_samples, None, generator), dtype=np.float64)
        return apply_scale(scale, select_plan(wp, cfg.select), sctx)[0]
    if cond.guidance not in GUIDANCE:
        raise ValueError(f"unknown guidance {cond.guidance!r}: use {', '.join(GUIDANCE)}")
    from . import metricnav as mn

    depth = frame_depth
    if (cond.depth or cfg.depth_source) == "model":
        if depth_model is None:
            raise ValueError("depth source 'model' needs the Depth-Anything-V2 model (--weights-depth)")
        depth = depth_model.predict(context[-1], camera)
    if cond.guidance == "navidiffusor":
        ncfg = cfg.navidiffusor
        pts = mn.points_from_depth(depth, camera, max_depth=ncfg.max_depth)
        guidance = mn.make_navidiffusor_guidance(mn.navidiffusor_cost_map(pts, ncfg, seed=seed), ncfg)
        wp = np.asarray(policy.sample(context, goal, ncfg.num_samples, guidance, generator), dtype=np.float64)
        return apply_scale(scale, wp[:1], sctx)[0]
    mcfg = cfg.metricnav if cond.guidance == "metricnav" else _replace(cfg.metricnav, variant="metricnav-no-goal")
    k = mcfg.num_samples
    first = np.asarray(policy.sample(context, goal, k, None, generator), dtype=np.float64)
    phi_first = np.asarray(scale(first, sctx), dtype=np.float64)
    phi = float(np.median(phi_first))
    goal_dir = mn.goal_direction(first, mcfg, seed=seed) if mcfg.variant == "metricnav" else None
    pts = mn.points_from_depth(depth, camera, max_depth=mcfg.max_depth)
    cmap = mn.cost_map_from_points(pts, mcfg, seed=seed)
    guidance = mn.make_guidance(cmap, goal_dir, phi, mcfg)
    guided = np.asarray(policy.sample(context, goal, k, guidance, generator), dtype=np.float64)
    metric = apply_scale(scale, guided, sctx)
    best, _ = mn.select(metric, cmap, goal_dir, mcfg)
    return metric[best]


MAX_POLICY_SAMPLES = 256  # --policy-samples: NoMaD draws 8, MetricNav 40; the medoid's distances grow as K^2


def select_plan(samples: np.ndarray, how: str = "first") -> np.ndarray:
    """(1, H, 2): the plan to execute out of K sampled trajectories (K, H, 2), normalised.

    ``first``: the first sample (NoMaD's deployment). ``medoid``: the sample with the least summed distance to the
    others (mean Euclidean distance over the waypoints; ties to the lowest index). ``mean``: the waypoint-wise mean
    (it can average two modes into a path between them; the medoid cannot). ``medoid`` and ``mean`` use the finite
    samples only (all of them non-finite: the first, which the controller then refuses like any other)."""
    if how not in SELECTIONS:
        raise ValueError(f"unknown plan selection {how!r}: use {', '.join(SELECTIONS)}")
    s = np.asarray(samples, dtype=np.float64)
    if s.ndim != 3 or s.shape[0] < 1 or s.shape[-1] != 2:
        raise ValueError(f"expected samples (K, H, 2), got {s.shape}")
    if s.shape[0] > MAX_POLICY_SAMPLES:
        raise ValueError(f"{s.shape[0]} samples: at most {MAX_POLICY_SAMPLES} to choose among")
    ok = np.isfinite(s).all(axis=(1, 2))
    if how == "first" or s.shape[0] == 1 or not ok.any():
        return s[:1]
    s = s[ok]
    if how == "mean":
        return s.mean(axis=0, keepdims=True)
    d = np.zeros(len(s))
    for i in range(len(s)):  # row by row: K^2 distances in memory at most, never K^2 x H x 2
        d[i] = np.linalg.norm(s - s[i], axis=-1).mean(axis=-1).sum()
    return s[int(np.argmin(d))][None]


def _plan_key(cond: Condition, cfg: LoopConfig) -> str:
    """A result row's ``plan``: ``select/K`` for a plain policy, ``guided/K`` (the samples the guidance drew)."""
    if cond.guidance == "none":
        return f"{cfg.select}/{cfg.num_samples}"
    k = cfg.navidiffusor.num_samples if cond.guidance == "navidiffusor" else cfg.metricnav.num_samples
    return f"guided/{k}"


def _replace(cfg, **kw):
    from dataclasses import replace

    return replace(cfg, **kw)


def _collider(world):
    """The world's collision test, with its vectorised form attached when it has one (``collides_many``)."""
    many = getattr(world, "collides_many", None)
    if many is None:
        return world.collides

    def collides(x: float, y: float) -> bool:
        return world.collides(x, y)

    collides.batch = many
    return collides


class FrameHistory:
    """Frames the robot saw, by distance travelled; ``context`` picks them ``spacing`` apart, as training did."""

    def __init__(self, keep: int = 64):
        self.d: list[float] = []
        self.f: list[np.ndarray] = []
        self.keep = int(keep)

    def add(self, distance: float, frame: np.ndarray) -> None:
        if self.d and distance <= self.d[-1] + 1e-9:  # no motion since the last frame: the newer view wins
            self.d[-1], self.f[-1] = max(self.d[-1], float(distance)), frame
        else:
            self.d.append(float(distance))
            self.f.append(frame)
        if len(self.d) > self.keep:
            del self.d[0], self.f[0]

    def context(self, now: float, spacing: float, n: int = 4) -> list[np.ndarray]:
        """n frames, oldest first, the current last: for each target distance now - k * spacing, the latest frame
        seen at or before it (the oldest kept one before the start)."""
        from bisect import bisect_right

        out = []
        for k in range(n - 1, -1, -1):
            i = bisect_right(self.d, now - k * spacing + 1e-6) - 1
            out.append(self.f[max(i, 0)])
        return out


def waypoint_poses(path: np.ndarray, steps: np.ndarray) -> list[tuple[float, np.ndarray]]:
    """(distance along the motion, pose) where a position-control motion passed its intermediate waypoints (their
    step lengths ``steps``): the first pose of ``path`` at or beyond each cumulative length."""
    path = np.asarray(path, dtype=np.float64)
    if len(path) < 2 or len(steps) == 0:
        return []
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path[:, :2], axis=0), axis=1))])
    out = []
    for d in np.cumsum(steps):
        i = int(np.searchsorted(along, d - 1e-6))
        if i >= len(path) - 1:
            break
        out.append((float(along[i]), path[i]))
    return out


def run_episode(
    episode,
    world: World,
    topomap: list[np.ndarray],
    cond: Condition,
    cfg: LoopConfig,
    seed: int,
    camera=None,
    policy=None,
    scale=None,
    depth_model=None,
) -> EpisodeResult:
    """One episode, one seed, one condition. Deterministic for the same (episode, seed, condition)."""
    from .episodes import episode_seed

    policy = policy if policy is not None else make_policy(cond.policy)  # loaded once per process (cached)
    scale = scale if scale is not None else make_scale(cond.scale, cfg)
    t0 = time.perf_counter()  # the episode's time: model loading is set-up, not closed-loop work
    rng_seed = episode_seed(episode.episode_id, seed)
    gen = _as_generator(rng_seed)
    nodes = episode.positions
    loc = Localiser(nodes, cfg.reach_radius, cfg.window)
    pose = np.asarray(episode.start, dtype=np.float64).copy()
    loc.update(pose[None, :2])
    loc.progress = max(loc.progress, 0)
    start_index = loc.progress  # nodes within the reach radius of the spawn: not progress the robot made
    spacing = episode.spacing
    context: deque = deque(maxlen=4)
    seen = FrameHistory()  # frames by distance travelled, for context frames spaced like the training's
    ctx_spacing = float(spacing)  # until the first plan: the topomap's spacing
    by_distance = cfg.context == "distance" and not getattr(policy, "privileged", False)
    poses = [pose.copy()]
    distance, collided, collision_step, steps = 0.0, False, None, 0
    nav = cfg.mode == "navigation"
    tw = cfg.control.target_index if cond.target_index is None else int(cond.target_index)
    ctl = cfg.control if tw == cfg.control.target_index else _replace(cfg.control, target_index=tw)
    depth_used = "none" if cond.guidance == "none" else (cond.depth or cfg.depth_source)
    time_limit = cfg.time_limit(episode.length)
    cap = cfg.step_cap()
    sim_time = 0.0
    collides = _collider(world)
    clock = time.perf_counter
    tm = {"render": 0.0, "plan": 0.0, "control": 0.0}
    # the oracle knows only the topomap's path: in exploration mode its episode ends where that path ends
    stop_at_end = nav or getattr(policy, "privileged", False)
    step = -1
    while True:
        step += 1
        if (cap is not None and step >= cap) or sim_time >= time_limit:
            break
        if stop_at_end and loc.done:
            break
        t_a = clock()
        rgb, depth = world.render(float(pose[0]), float(pose[1]), float(pose[2]))
        t_b = clock()
        tm["render"] += t_b - t_a
        if not context:
            for _ in range(3):
                context.append(rgb)
        context.append(rgb)
        if by_distance:
            seen.add(distance, rgb)
            ctx_frames = seen.context(distance, ctx_spacing, 4)
        else:
            ctx_frames = list(context)
        goal = topomap[min(loc.closest + cfg.goal_offset, len(nodes) - 1)] if nav else None
        ahead = true_path_ahead(nodes, loc.progress, pose, spacing, 8, cfg.window)
        if getattr(policy, "privileged", False):
            grid = getattr(world, "grid", None) if getattr(policy, "planner", False) else None
            planned = None if grid is None else planned_path_ahead(grid, nodes, loc.progress, pose, spacing, 8, cfg.window)
            policy.observe(ahead if planned is None else planned)
        sctx = ScaleContext(frame=rgb, true_path_ahead=ahead)
        metric = plan_step(
            policy, scale, ctx_frames, goal, depth, camera, cond, cfg, sctx, gen, depth_model, seed=rng_seed % 100003
        )
        t_c = clock()
        tm["plan"] += t_c - t_b
        motion = execute(cond.control, pose, metric, ctl, collides)
        tm["control"] += clock() - t_c
        if by_distance:
            steps_m = np.linalg.norm(np.diff(np.vstack([[0.0, 0.0], metric[: ctl.target_index + 1]]), axis=0), axis=1)
            if steps_m.size and float(steps_m.mean()) > 1e-3:
                ctx_spacing = float(steps_m.mean())
            if cond.control == "position" and not motion.collided:  # a frame at each waypoint passed on the way
                t_r = clock()
                for d_at, p_at in waypoint_poses(motion.path, steps_m[:-1]):
                    seen.add(distance + d_at, world.render(float(p_at[0]), float(p_at[1]), float(p_at[2]))[0])
                tm["render"] += clock() - t_r
        steps = step + 1
        sim_time += motion.duration
        distance += motion.distance
        if cfg.record_path:
            poses.extend(motion.path[1:])
        loc.update(motion.path[:, :2])
        pose = motion.final.copy()
        if motion.collided:
            collided, collision_step = True, step
            break
    n = len(nodes)
    return EpisodeResult(
        episode_id=episode.episode_id,
        seed=int(seed),
        condition=cond,
        mode=cfg.mode,
        steps=steps,
        reached_index=loc.progress,
        num_nodes=n,
        fraction=(loc.progress - start_index) / max(n - 1 - start_index, 1),
        distance=float(distance),
        collided=collided,
        success=bool(loc.done),
        collision_step=collision_step,
        path=np.asarray(poses) if cfg.record_path else None,
        seconds=time.perf_counter() - t0,
        timings=tm,
        start_index=start_index,
        target_index=tw,
        depth=depth_used,
        policy_kind=str(getattr(policy, "kind", "oracle" if getattr(policy, "privileged", False) else "policy")),
        sim_time=float(sim_time),
        time_limit=float(time_limit),
        budget=cfg.budget_key(),
        plan=_plan_key(cond, cfg),
    )
