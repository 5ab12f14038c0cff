"""Controllers that turn a metric trajectory into robot motion, and the scale variants that make it metric.

Both controllers move a disc robot kinematically and check a collision predicate along the motion (not
only at its end), so a controller that cuts a corner through a wall is caught. Conventions follow
``specs/method.md``: waypoints are in the robot frame (x forward, y left), ``T_W`` is the 0-based index of the
executed waypoint (3: waypoints 0..3 are executed by position control, waypoint 3 is the target of
velocity control).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from ..core.geometry import to_world, wrap_angle
from ..core.labels import phi_from_waypoints
from ..core.robot import CONSTANT_PHI, RATE_HZ, TARGET_INDEX, V_MAX, W_MAX

CollisionFn = Callable[[float, float], bool]
"""``collides(x, y) -> bool``: whether the robot's footprint centred at world (x, y) hits an obstacle.

A collision function may also carry a vectorised form as its attribute ``batch``: ``(N, 2) points -> (N,) bool``;
the controllers then check all substeps of a motion in one call (same answer, fewer Python calls)."""


def first_hit(collides: CollisionFn, points: np.ndarray) -> int:
    """Index of the first colliding point of (N, 2) points, or -1."""
    batch = getattr(collides, "batch", None)
    if batch is not None:
        hits = np.flatnonzero(np.asarray(batch(points), dtype=bool))
        return int(hits[0]) if hits.size else -1
    for i, p in enumerate(points):
        if collides(float(p[0]), float(p[1])):
            return i
    return -1


@dataclass(frozen=True)
class ControlConfig:
    """Robot limits and control period. Defaults: NoMaD's deployment (0.2 m/s, 0.4 rad/s at 4 Hz, ``core.robot``).

    ``target_index`` is T_W; the closed loop sets it to each condition's (``conditions.Condition.tw``)."""

    rate_hz: float = RATE_HZ
    v_max: float = V_MAX
    w_max: float = W_MAX
    target_index: int = TARGET_INDEX  # T_W
    check_step: float = 0.02  # metres between collision checks along a translation
    check_angle: float = 0.2  # radians between collision checks along an in-place rotation

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def constant_phi(self) -> float:
        """The community's hand-tuned scale v_max / f (metres per normalised unit)."""
        return self.v_max / self.rate_hz


@dataclass
class Motion:
    """The result of executing one command: the poses passed through and whether (and where) it collided."""

    path: np.ndarray  # (M, 3) x, y, yaw from the start pose to the final (or last collision-free) pose
    distance: float  # metres travelled without collision
    collided: bool = False
    collision_point: tuple[float, float] | None = None
    duration: float = 0.0  # simulated seconds the motion took (at least one control period)

    @property
    def final(self) -> np.ndarray:
        return self.path[-1]


def _never(_x: float, _y: float) -> bool:
    return False


def unicycle_step(pose: np.ndarray, v: float, w: float, t: float) -> np.ndarray:
    """Exact unicycle integration of constant (v, w) for t seconds (an arc, or a line when w = 0)."""
    x, y, th = (float(p) for p in pose)
    if abs(w) < 1e-12:
        return np.array([x + v * t * math.cos(th), y + v * t * math.sin(th), th])
    th2 = th + w * t
    r = v / w
    return np.array([x + r * (math.sin(th2) - math.sin(th)), y - r * (math.cos(th2) - math.cos(th)), th2])


def velocity_command(waypoint: np.ndarray, cfg: ControlConfig) -> tuple[float, float]:
    """The paper's velocity controller: v = |a| / dt, w = atan2(y, x) / dt, each clipped to its limit."""
    x, y = float(waypoint[0]), float(waypoint[1])
    v = math.hypot(x, y) / cfg.dt
    w = math.atan2(y, x) / cfg.dt if (x != 0.0 or y != 0.0) else 0.0
    v = min(v, cfg.v_max)
    w = max(-cfg.w_max, min(cfg.w_max, w))
    return v, w


def execute_velocity(
    pose: np.ndarray, waypoints: np.ndarray, cfg: ControlConfig, collides: CollisionFn = _never
) -> Motion:
    """Drive towards waypoint ``T_W`` with the clipped (v, w) for one control period, unicycle kinematics.

    The arc is cut into substeps no longer than ``cfg.check_step`` (and ``cfg.check_angle``); the robot stops
    at the last collision-free substep when one collides.
    """
    pose = np.asarray(pose, dtype=np.float64)
    v, w = velocity_command(np.asarray(waypoints)[cfg.target_index], cfg)
    length, turn = v * cfg.dt, abs(w) * cfg.dt
    n = max(1, int(math.ceil(max(length / cfg.check_step, turn / cfg.check_angle))))
    h = cfg.dt / n
    path = [pose.copy()]
    for k in range(1, n + 1):
        path.append(unicycle_step(pose, v, w, h * k))  # exact arc, evaluated at each substep from the start
    path = np.stack(path)
    hit = first_hit(collides, path[1:, :2])
    if hit >= 0:
        p = path[1 + hit]
        return Motion(path[: 1 + hit], v * h * hit, True, (float(p[0]), float(p[1])), duration=h * hit)
    path[-1, 2] = float(wrap_angle(path[-1, 2]))
    return Motion(path, length, False, duration=cfg.dt)


def _translate(pose: np.ndarray, goal_xy: np.ndarray, cfg: ControlConfig, collides: CollisionFn, path: list):
    """Straight line from pose to goal_xy keeping the heading; returns (pose, distance, collision point)."""
    start = pose[:2].copy()
    d = goal_xy - start
    length = float(np.hypot(d[0], d[1]))
    n = max(1, int(math.ceil(length / cfg.check_step)))
    t = np.arange(1, n + 1) / n
    pts = start[None] + t[:, None] * d[None]
    hit = first_hit(collides, pts)
    ok = n if hit < 0 else hit
    for i in range(ok):
        path.append(np.array([pts[i, 0], pts[i, 1], pose[2]]))
    if ok:
        pose = path[-1]
    if hit >= 0:
        return pose, length * ok / n, (float(pts[hit, 0]), float(pts[hit, 1]))
    return pose, length, None


def execute_position(
    pose: np.ndarray, waypoints: np.ndarray, cfg: ControlConfig, collides: CollisionFn = _never
) -> Motion:
    """Visit waypoints 0..T_W one after another: rotate in place towards the next one, then translate.

    Waypoints are in the frame of ``pose`` (the pose at planning time). The footprint is a disc, so an in-place
    rotation cannot collide; the position is still checked once per rotation in case the start is in contact.
    The motion's duration is the paper's rotate-translate timing (turn at w_max, drive at v_max), and at least
    one control period (a plan is made once per period).
    """
    pose = np.asarray(pose, dtype=np.float64).copy()
    world = to_world(np.asarray(waypoints, dtype=np.float64)[: cfg.target_index + 1], pose[:2], float(pose[2]))
    path = [pose.copy()]
    distance, seconds = 0.0, 0.0
    for target in world:
        d = target - pose[:2]
        if float(np.hypot(d[0], d[1])) < 1e-9:
            continue
        heading = float(wrap_angle(math.atan2(d[1], d[0])))
        seconds += abs(float(wrap_angle(heading - pose[2]))) / cfg.w_max
        pose = np.array([pose[0], pose[1], heading])
        path.append(pose)
        pose, done, hit = _translate(pose, target, cfg, collides, path)
        distance += done
        seconds += done / cfg.v_max
        if hit is not None:
            return Motion(np.stack(path), distance, True, hit, duration=max(seconds, cfg.dt))
    return Motion(np.stack(path), distance, False, duration=max(seconds, cfg.dt))


def execute(
    kind: str, pose: np.ndarray, waypoints: np.ndarray, cfg: ControlConfig, collides: CollisionFn = _never
) -> Motion:
    if kind == "velocity":
        return execute_velocity(pose, waypoints, cfg, collides)
    if kind == "position":
        return execute_position(pose, waypoints, cfg, collides)
    raise ValueError(f"unknown controller {kind!r}: use 'position' or 'velocity'")


# ---------------------------------------------------------------------------------------------------------
# Scales: normalised waypoints (mean step ~1) -> metres


@dataclass
class ScaleContext:
    """What a scale may look at: the current frame and, for the oracle, the true path ahead (robot frame)."""

    frame: np.ndarray | None = None
    true_path_ahead: np.ndarray | None = None  # (8, 2) metric waypoints of the true path ahead


class Scale(Protocol):
    name: str

    def __call__(self, waypoints_norm: np.ndarray, ctx: ScaleContext) -> np.ndarray:  # (K,) metres
        ...


@dataclass
class ConstantScale:
    """The hand-tuned v_max / f (0.05 m for NoMaD at 0.2 m/s and 4 Hz).

    The paper's tuned-scale equation ``A = phi_tuned * A~`` multiplies the policy's raw output
    (``renormalise=False``, the default, ``--scale constant``). ``--scale constant-renorm`` first rescales the
    output to mean step 1, as MetricNet's scale is applied, so the two scales differ only in phi."""

    phi: float = CONSTANT_PHI
    name: str = "constant"
    renormalise: bool = False

    def __call__(self, waypoints_norm: np.ndarray, ctx: ScaleContext) -> np.ndarray:
        return np.full(len(waypoints_norm), float(self.phi))


@dataclass
class OracleScale:
    """Ground truth: phi (mean step length) of the true path ahead of the robot."""

    name: str = "oracle"
    fallback: float = 0.25
    renormalise: bool = True  # phi is the true path's mean step: applied to the output at mean step 1

    def __call__(self, waypoints_norm: np.ndarray, ctx: ScaleContext) -> np.ndarray:
        if ctx.true_path_ahead is None:
            return np.full(len(waypoints_norm), self.fallback)
        phi = float(phi_from_waypoints(ctx.true_path_ahead))
        return np.full(len(waypoints_norm), phi if phi > 1e-6 else self.fallback)


@dataclass
class NetworkScale:
    """MetricNet: ``handle.predict(frame, waypoints_norm (K, 8, 2)) -> (K,)`` metres."""

    handle: object
    name: str = "scalenet"
    min_phi: float = 1e-3
    renormalise: bool = True  # MetricNet predicts the mean step of the trajectory renormalised to mean step 1

    def __call__(self, waypoints_norm: np.ndarray, ctx: ScaleContext) -> np.ndarray:
        phi = np.asarray(self.handle.predict(ctx.frame, np.asarray(waypoints_norm, dtype=np.float32)), dtype=np.float64)
        return np.maximum(phi.reshape(-1), self.min_phi)


def metric_waypoints(waypoints_norm: np.ndarray, phi: np.ndarray, renormalise: bool = True) -> np.ndarray:
    """(K, H, 2) metres: ``phi * waypoints``, after renormalising each trajectory to mean step 1 when
    ``renormalise`` (what MetricNet was trained on; the oracle's phi is defined the same way). Without it the raw
    output is multiplied, the paper's ``A = phi_tuned * A~`` for the constant scale."""
    wp = np.asarray(waypoints_norm, dtype=np.float64)
    phi = np.asarray(phi, dtype=np.float64)[..., None, None]
    if not renormalise:
        return wp * phi
    own = np.maximum(phi_from_waypoints(wp), 1e-9)
    return wp / own[..., None, None] * phi


def apply_scale(scale, waypoints_norm: np.ndarray, ctx: "ScaleContext") -> np.ndarray:
    """The scale's metric waypoints (K, H, 2) for normalised ones (K, H, 2), honouring ``scale.renormalise``."""
    wp = np.asarray(waypoints_norm, dtype=np.float64)
    phi = np.asarray(scale(wp, ctx), dtype=np.float64)
    return metric_waypoints(wp, phi, bool(getattr(scale, "renormalise", True)))

