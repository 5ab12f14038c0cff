"""The closed loop: render, localise against the topomap, sample the policy, scale, control, check collisions.

One episode = one topomap, one seed, one condition (policy x scale x controller [x guidance]). The loop follows
``specs/method.md`` ("Simulation benchmark"):

* the observation is rendered at the agent's pose with the episode's camera; the context is the last 4 frames
  (oldest first; the first frame repeated at the start);
* localisation uses the true pose: a node counts as reached within 0.5 m; the goal image is the node 3 ahead of
  the closest reached node (exploration mode passes no goal);
* the policy's normalised waypoints are renormalised to mean step 1 and multiplied by the scale, then executed by
  the controller, which checks the disc footprint (radius 0.17 m) along the motion;
* the score freezes at the first collision; at most 500 steps.

Metrics: navigation = fraction of the topomap reached before the first collision (highest reached node index over
the last index, so 0 at the spawn and 1 at the goal); exploration = metres travelled before the first collision.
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
    execute,
    metric_waypoints,
)
from .metricnav import MetricNavConfig

ROBOT_RADIUS = 0.17  # TurtleBot 4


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
    scale: str = "oracle"  # "constant", "oracle" or "scalenet:RUN"
    control: str = "position"  # "position" or "velocity"
    guidance: str = "none"  # "none", "metricnav" or "navidiffusor"

    @property
    def label(self) -> str:
        pol = "oracle" if self.policy == "oracle" else _short(self.policy)
        sc = "scalenet" if self.scale.startswith("scalenet") else self.scale
        g = "" if self.guidance == "none" else f"+{self.guidance}"
        return f"{pol}{g}/{sc}/{self.control}"


def _short(path: str) -> str:
    from pathlib import Path

    p = Path(path)
    return p.name or str(p)


@dataclass
class LoopConfig:
    max_steps: int = 500
    reach_radius: float = 0.5
    goal_offset: int = 3
    robot_radius: float = ROBOT_RADIUS
    mode: str = "navigation"  # or "exploration"
    # plain policies: NoMaD's deployment samples 8 and executes the first; the first of K i.i.d. samples has the
    # same distribution as a single sample, so 1 by default (8x less denoising work); set 8 to copy NoMaD exactly
    num_samples: int = 1
    window: int = 12  # localisation window: nodes progress-window..progress+window can be reached
    control: ControlConfig = field(default_factory=ControlConfig)
    metricnav: MetricNavConfig = field(default_factory=MetricNavConfig)
    constant_phi: float | None = None  # default: control.v_max / control.rate_hz
    depth_source: str = "sim"  # MetricNav depth: "sim" (the renderer's) or "model" (Depth-Anything-V2)
    record_path: bool = True

    def to_dict(self) -> dict:
        return asdict(self)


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

    def row(self) -> dict:
        d = {
            "episode": self.episode_id,
            "seed": self.seed,
            "policy": self.condition.policy,
            "scale": self.condition.scale,
            "control": self.condition.control,
            "guidance": self.condition.guidance,
            "condition": self.condition.label,
            "mode": self.mode,
            "steps": self.steps,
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
    nxt = min(nxt, n - 1)
    poly = np.concatenate([p[None], nodes[nxt:]], axis=0)
    length = float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum()) if len(poly) > 1 else 0.0
    if length < 1e-9:
        pts = np.repeat(p[None], horizon, axis=0)
    else:
        step = spacing if length >= spacing * horizon else length / horizon
        pts = _resample(poly, step, horizon)
    return to_local(pts, p, float(pose[2]))


@dataclass
class OraclePolicy:
    """The true path ahead, normalised by its own phi (validates the harness; ignores images and guidance)."""

    name: str = "oracle"
    privileged: bool = True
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


_CACHE: dict = {}


def make_policy(spec: str):
    if spec == "oracle":
        return OraclePolicy()
    key = ("policy", spec)
    if key not in _CACHE:
        from ..models import load_policy

        _CACHE[key] = load_policy(spec)
    return _CACHE[key]


def make_scale(spec: str, cfg: LoopConfig):
    if spec == "constant":
        return ConstantScale(cfg.constant_phi if cfg.constant_phi is not None else cfg.control.constant_phi)
    if spec.startswith("constant:"):
        return ConstantScale(float(spec.split(":", 1)[1]))
    if spec == "oracle":
        return OracleScale()
    if spec.startswith("scalenet:"):
        run = spec.split(":", 1)[1]
        key = ("scale", run)
        if key not in _CACHE:
            from ..models import load_scalenet

            _CACHE[key] = load_scalenet(run)
        return NetworkScale(_CACHE[key])
    raise ValueError(f"unknown scale {spec!r}: use constant, constant:PHI, oracle or scalenet:RUN")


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
        wp = wp[:1]
        phi = scale(wp, sctx)
        return metric_waypoints(wp, phi)[0]
    from . import metricnav as mn

    mcfg = cfg.metricnav if cond.guidance == "metricnav" else _replace(cfg.metricnav, variant="navidiffusor")
    k = mcfg.num_samples
    first = np.asarray(policy.sample(context, goal, k, None, generator), dtype=np.float64)
    phi_first = np.asarray(scale(first, sctx), dtype=np.float64)
    phi = float(np.median(phi_first))
    goal_dir = mn.goal_direction(first, mcfg, seed=seed) if mcfg.variant == "metricnav" else None
    depth = frame_depth
    if cfg.depth_source == "model":
        depth = depth_model.predict(context[-1], camera)
    pts = mn.points_from_depth(depth, camera, max_depth=mcfg.max_depth)
    cmap = mn.cost_map_from_points(pts, mcfg, seed=seed)
    guidance = mn.make_guidance(cmap, goal_dir, phi, mcfg)
    guided = np.asarray(policy.sample(context, goal, k, guidance, generator), dtype=np.float64)
    metric = metric_waypoints(guided, np.asarray(scale(guided, sctx), dtype=np.float64))
    best, _ = mn.select(metric, cmap, goal_dir, mcfg)
    return metric[best]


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
    spacing = episode.spacing
    context: deque = deque(maxlen=4)
    poses = [pose.copy()]
    distance, collided, collision_step, steps = 0.0, False, None, 0
    nav = cfg.mode == "navigation"
    collides = _collider(world)
    clock = time.perf_counter
    tm = {"render": 0.0, "plan": 0.0, "control": 0.0}
    # the oracle knows only the topomap's path: in exploration mode its episode ends where that path ends
    stop_at_end = nav or getattr(policy, "privileged", False)
    for step in range(cfg.max_steps):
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
        ctx_frames = list(context)
        goal = topomap[min(loc.closest + cfg.goal_offset, len(nodes) - 1)] if nav else None
        ahead = true_path_ahead(nodes, loc.progress, pose, spacing, 8, cfg.window)
        if getattr(policy, "privileged", False):
            policy.observe(ahead)
        sctx = ScaleContext(frame=rgb, true_path_ahead=ahead)
        metric = plan_step(
            policy, scale, ctx_frames, goal, depth, camera, cond, cfg, sctx, gen, depth_model, seed=rng_seed % 100003
        )
        t_c = clock()
        tm["plan"] += t_c - t_b
        motion = execute(cond.control, pose, metric, cfg.control, collides)
        tm["control"] += clock() - t_c
        steps = step + 1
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
        fraction=loc.progress / max(n - 1, 1),
        distance=float(distance),
        collided=collided,
        success=bool(loc.done),
        collision_step=collision_step,
        path=np.asarray(poses) if cfg.record_path else None,
        seconds=time.perf_counter() - t0,
        timings=tm,
    )
