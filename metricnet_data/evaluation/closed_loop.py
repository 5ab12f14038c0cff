"""The closed loop: render, localise against the topomap, sample the policy, scale, control, check collisions.

One episode = one topomap, one seed, one condition (policy x scale x controller [x guidance]). The loop follows
``specs/method.md`` ("Simulation benchmark"):

* the observation is rendered at the agent's pose with the episode's camera; the context is the last 4 frames
  (oldest first; the first frame repeated at the start);
* localisation uses the true pose: a node counts as reached within 0.5 m; the goal image is the node 3 ahead of
  the closest reached node (exploration mode passes no goal);
* the policy's normalised waypoints are made metric by the scale (MetricNet and the oracle: renormalised to mean
  step 1, then times phi; the constant scale: the raw output times v_max / f, the paper's tuned-scale equation),
  then executed by the controller up to waypoint T_W, checking the disc footprint along the motion (the radius the
  episode was planned for: ``sim_world.episode_robot_radius``);
* the score freezes at the first collision;
* the budget (``LoopConfig.budget``): by default simulated *time*, ``budget_factor`` x the episode's path length
  / v_max, with each position-control step taking its rotate-translate time (turn at w_max, drive at v_max) and
  each velocity step one control period, so both controllers could finish every episode; ``"steps"`` is the
  literal 500-step budget, under which velocity control (at most v_max / f = 0.05 m a step, 25 m in 500 steps)
  cannot finish long episodes at all. See ``docs/benchmark.md``.

The conditions, the loop's settings and the result rows are ``conditions.py``; the privileged planners (the
oracle policies and the true path ahead the oracle scale reads) are ``experts.py``.

Metrics: navigation = fraction of the topomap reached before the first collision, counted from the spawn: (highest
reached node - nodes already reached at the spawn) / (last node - nodes reached at the spawn), so a robot that
never moves scores 0 and one at the goal 1; exploration = metres travelled before the first collision.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np

from .conditions import (GUIDANCE, MAX_POLICY_SAMPLES, SELECTIONS, Condition, EpisodeResult, LoopConfig, make_policy,
                         make_scale)
from .controllers import NetworkScale, ScaleContext, execute, metric_waypoints
from .experts import ExpertConfig, planned_path_ahead, true_path_ahead


class World(Protocol):
    """What the loop needs from a simulator (see ``sim_world.SimWorld``)."""

    robot_radius: float  # the disc ``collides`` checks: the radius the episode was planned for

    def render(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """(rgb uint8 (H, W, 3), depth float32 (H, W) metres, the camera's depth convention)."""

    def collides(self, x: float, y: float) -> bool:
        """Whether the robot footprint centred at (x, y) intersects the scene."""


class Policy(Protocol):
    def sample(self, context, goal, num_samples: int, guidance=None, generator=None) -> np.ndarray: ...


# ---------------------------------------------------------------------------------------------------------
# Localisation against the topomap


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
    """Metric waypoints (8, 2) to execute for this step (the policy sampled at batch 1)."""
    return _alone(_plan(policy, scale, context, goal, frame_depth, camera, cond, cfg, sctx, generator, depth_model,
                        seed), policy)


class _Waits:
    """Seconds a run spent suspended in lockstep, waiting on other runs' work (not its own time)."""

    __slots__ = ("off",)

    def __init__(self):
        self.off = 0.0


def _sample(policy, waits: _Waits | None, context, goal, k: int, guidance, generator):
    """The policy's samples. A policy that batches (``sample_batch``) is asked through the driver: the generator
    yields the request and receives (samples, its share of the batched call's seconds); any other is called."""
    if not hasattr(policy, "sample_batch"):
        return np.asarray(policy.sample(context, goal, k, guidance, generator), dtype=np.float64)
    from ..models.io.handles import SampleRequest

    t = time.perf_counter()
    out, share = yield SampleRequest(context, goal, int(k), guidance, generator)
    if waits is not None:
        waits.off += time.perf_counter() - t - share
    return np.asarray(out, dtype=np.float64)


@dataclass
class _ScaleRequest:
    """A run's MetricNet prediction, yielded to the driver: ``handle.predict`` alone, one ``predict_batch`` call
    per handle in lockstep."""

    handle: object
    request: object  # models.io.handles.PredictRequest


def _phi(scale, waits: _Waits | None, waypoints: np.ndarray, sctx: ScaleContext):
    """phi (K,) float64 of ``scale`` for normalised waypoints (K, H, 2). MetricNet (``NetworkScale`` over a handle
    with ``predict_batch``) is asked through the driver, like a batching policy; any other scale is called."""
    if not (isinstance(scale, NetworkScale) and hasattr(scale.handle, "predict_batch")):
        return np.asarray(scale(waypoints, sctx), dtype=np.float64)
    from ..models.io.handles import PredictRequest

    t = time.perf_counter()
    out, share = yield _ScaleRequest(scale.handle, PredictRequest(sctx.frame, np.asarray(waypoints, np.float32)))
    if waits is not None:
        waits.off += time.perf_counter() - t - share
    return np.maximum(np.asarray(out, dtype=np.float64).reshape(-1), scale.min_phi)  # NetworkScale's own floor


def _scaled(scale, waits: _Waits | None, waypoints: np.ndarray, sctx: ScaleContext):
    """``apply_scale`` as a generator (see ``_phi``): metric waypoints (K, H, 2)."""
    wp = np.asarray(waypoints, dtype=np.float64)
    phi = yield from _phi(scale, waits, wp, sctx)
    return metric_waypoints(wp, phi, bool(getattr(scale, "renormalise", True)))


def _alone(gen, policy):
    """Drive a planning or episode generator at batch 1 (``policy.sample``, the scale's ``handle.predict``);
    its return value."""
    try:
        req = next(gen)
        while True:
            t = time.perf_counter()
            if isinstance(req, _ScaleRequest):
                out = req.handle.predict(req.request.frame, req.request.waypoints_norm)
            else:
                out = policy.sample(req.context, req.goal, req.num_samples, req.guidance, req.generator)
            req = gen.send((out, time.perf_counter() - t))
    except StopIteration as e:
        return e.value


def _plan(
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
    waits: _Waits | None = None,
):
    """``plan_step`` as a generator: it yields the policy's sample requests (see ``_sample``) and MetricNet's
    prediction requests (see ``_phi``)."""
    if cond.guidance == "none":
        wp = yield from _sample(policy, waits, context, goal, cfg.num_samples, None, generator)
        return (yield from _scaled(scale, waits, select_plan(wp, cfg.select), sctx))[0]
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
        wp = yield from _sample(policy, waits, context, goal, ncfg.num_samples, guidance, generator)
        return (yield from _scaled(scale, waits, wp[:1], sctx))[0]
    mcfg = cfg.metricnav if cond.guidance == "metricnav" else replace(cfg.metricnav, variant="metricnav-no-goal")
    k = mcfg.num_samples
    first = yield from _sample(policy, waits, context, goal, k, None, generator)
    phi_first = yield from _phi(scale, waits, first, sctx)
    phi = float(np.median(phi_first))
    goal_dir = mn.goal_direction(first, mcfg, seed=seed) if mcfg.variant == "metricnav" else None
    pts = mn.points_from_depth(depth, camera, max_depth=mcfg.max_depth)
    cmap = mn.cost_map_from_points(pts, mcfg, seed=seed)
    guidance = mn.make_guidance(cmap, goal_dir, phi, mcfg)
    guided = yield from _sample(policy, waits, context, goal, k, guidance, generator)
    metric = yield from _scaled(scale, waits, guided, sctx)
    best, _ = mn.select(metric, cmap, goal_dir, mcfg)
    return metric[best]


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
    """One episode, one seed, one condition. Deterministic for the same (episode, seed, condition).

    Collisions are ``world.collides``: a ``SimWorld`` checks the disc of the radius the episode was planned for
    (``sim_world.episode_robot_radius``), and the expert oracle plans for the same disc. The policy runs at
    batch 1; ``run_lockstep`` runs several episodes with batched policy calls."""
    policy = policy if policy is not None else make_policy(cond.policy)  # loaded once per process (cached)
    return _alone(episode_steps(episode, world, topomap, cond, cfg, seed, camera, policy, scale, depth_model), policy)


def run_lockstep(jobs: list[tuple]) -> list[EpisodeResult]:
    """Several episodes advanced together: ``jobs`` holds the arguments of ``run_episode`` (episode, world,
    topomap, cond, cfg, seed[, camera, policy, scale, depth_model]) a run. Each round, every live run plans
    until it needs a network: the requests to one policy become one ``sample_batch`` call (runs x samples), the
    requests to one MetricNet one ``predict_batch`` call (every run's frame, runs x trajectories: MetricNav's K
    samples of every run), served in job order; finished runs drop out. Each run keeps its own generator (its
    noise), so its result is the one ``run_episode`` gives it alone, up to the rounding of the batched matmuls; the
    batch composition (which runs share a call) follows from ``jobs`` alone. A run's ``seconds`` and plan time
    count its own work plus its share (by samples or trajectories) of each batched call. Results in job order."""
    gens, pols, out, pending = [], [], [None] * len(jobs), {}
    for i, job in enumerate(jobs):
        job = list(job) + [None] * (10 - len(job))
        ep, world, topomap, cond, cfg, seed, camera, policy, scale, dm = job
        policy = policy if policy is not None else make_policy(cond.policy)
        gens.append(episode_steps(ep, world, topomap, cond, cfg, seed, camera, policy, scale, dm))
        pols.append(policy)

    def advance(i: int, value) -> None:
        try:
            pending[i] = next(gens[i]) if value is None else gens[i].send(value)
        except StopIteration as e:
            out[i] = e.value

    for i in range(len(jobs)):
        advance(i, None)
    while pending:
        groups: dict = {}
        for i in sorted(pending):
            r = pending[i]
            key = ("scale", id(r.handle)) if isinstance(r, _ScaleRequest) else ("policy", id(pols[i]))
            groups.setdefault(key, []).append(i)
        for (what, _), idx in groups.items():
            reqs = [pending.pop(i) for i in idx]
            t = time.perf_counter()
            if what == "scale":
                res = reqs[0].handle.predict_batch([r.request for r in reqs])
                sizes = [len(r.request.waypoints_norm) for r in reqs]
            else:
                res = pols[idx[0]].sample_batch(reqs)
                sizes = [r.num_samples for r in reqs]
            dt = time.perf_counter() - t
            total = max(sum(sizes), 1)
            for i, n, o in zip(idx, sizes, res):
                advance(i, (o, dt * n / total))
    return out


def episode_steps(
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
):
    """``run_episode`` as a generator: it yields a ``SampleRequest`` whenever it needs a batching policy's samples
    and is sent back (samples, seconds of the call it had a share in); its return value is the EpisodeResult."""
    from .episodes import episode_seed

    policy = policy if policy is not None else make_policy(cond.policy)  # loaded once per process (cached)
    scale = scale if scale is not None else make_scale(cond.scale, cfg)
    waits = _Waits()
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
    tw = cond.tw
    ctl = cfg.control if tw == cfg.control.target_index else replace(cfg.control, target_index=tw)
    depth_used = "none" if cond.guidance == "none" else (cond.depth or cfg.depth_source)
    time_limit = cfg.time_limit(episode.length)
    cap = cfg.step_cap()
    sim_time = 0.0
    collides = _collider(world)
    clock = time.perf_counter
    tm = {"render": 0.0, "plan": 0.0, "control": 0.0}
    # the oracle knows only the topomap's path: in exploration mode its episode ends where that path ends
    stop_at_end = nav or getattr(policy, "privileged", False)
    # the expert plans for the disc the world scores: the radius the episode was planned for
    expert = ExpertConfig(robot_radius=float(getattr(world, "robot_radius", ExpertConfig.robot_radius)))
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
            planned = None if grid is None else planned_path_ahead(
                grid, nodes, loc.progress, pose, spacing, 8, cfg.window, expert)
            policy.observe(ahead if planned is None else planned)
        sctx = ScaleContext(frame=rgb, true_path_ahead=ahead)
        off = waits.off
        metric = yield from _plan(policy, scale, ctx_frames, goal, depth, camera, cond, cfg, sctx, gen, depth_model,
                                  rng_seed % 100003, waits)
        t_c = clock()
        tm["plan"] += t_c - t_b - (waits.off - off)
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
        seconds=time.perf_counter() - t0 - waits.off,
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


def run_units(placed: list[tuple], conditions: list[Condition], cfg: LoopConfig, depth_model=None):
    """Every condition on every (unit, episode, world, topomap) of ``placed``: one by one (``batch_runs`` 1) or
    all of them in lockstep. Results by unit, then condition."""
    if cfg.batch_runs <= 1 or len(placed) * len(conditions) == 1:
        return [run_episode(ep, world, topomap, cond, cfg, u.seed, camera=world.camera, depth_model=depth_model)
                for u, ep, world, topomap in placed for cond in conditions]
    return run_lockstep([(ep, world, topomap, cond, cfg, u.seed, world.camera, None, None, depth_model)
                         for u, ep, world, topomap in placed for cond in conditions])
