"""What one closed-loop episode runs and what it returns: the condition, the loop's settings, the result row.

A condition is one cell of the results table: policy x scale x controller [x guidance] at one T_W
(``Condition``); ``LoopConfig`` holds what every condition of a benchmark shares (budget, localisation, the
controllers' limits, the guidance settings); ``EpisodeResult`` is one (episode, seed, condition) outcome and its
row of ``results.csv``. ``make_policy`` and ``make_scale`` build a condition's policy and scale inside a worker
process (model handles cached per process in ``MODEL_CACHE``).

T_W, the robot's limits and the constant scale come from ``core.robot``; the robot radius is the episode's own
(``sim_world.episode_robot_radius``), never a setting of the loop.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from ..core.robot import METRICNAV_VELOCITY_TARGET_INDEX, TARGET_INDEX
from .controllers import ConstantScale, ControlConfig, NetworkScale, OracleScale
from .experts import OraclePolicy
from .metricnav import MetricNavConfig, NaviDiffusorConfig

# "oracle": the privileged expert (plans on the simulator's navigable grid from wherever the robot is, keeping
# clear of the footprint limit, so its own waypoints never cut a corner); "oracle-topomap": the topomap polyline
# ahead as it is (its 0.25 m chords cut the corners of clearance-limit episodes: a harness-free lower bound).
ORACLES = ("oracle", "oracle-topomap")
SELECTIONS = ("first", "medoid", "mean")
GUIDANCE = ("none", "metricnav", "navidiffusor", "metricnav-no-goal")
DEPTH_SOURCES = ("model", "sim")
BUDGETS = ("time", "steps")
MAX_BATCH_RUNS = 64  # --batch-runs: a lockstep group holds this many (episode, seed) units' worlds at once
MAX_POLICY_SAMPLES = 256  # --policy-samples: NoMaD draws 8, MetricNav 40; the medoid's distances grow as K^2


def paper_target_index(guidance: str, control: str, default: int = TARGET_INDEX,
                       metricnav_velocity: int = METRICNAV_VELOCITY_TARGET_INDEX) -> int:
    """T_W of a condition as the paper runs it: ``core.robot.TARGET_INDEX`` (3) everywhere, except MetricNav under
    velocity control (``METRICNAV_VELOCITY_TARGET_INDEX``, 1)."""
    return int(metricnav_velocity) if (guidance == "metricnav" and control == "velocity") else int(default)


@dataclass(frozen=True)
class Condition:
    """One column/row cell of the results table."""

    policy: str = "oracle"  # "oracle" or a training run folder
    scale: str = "oracle"  # "constant", "constant-renorm", "oracle" or "scalenet:RUN"
    control: str = "position"  # "position" or "velocity"
    guidance: str = "none"  # "none", "metricnav", "navidiffusor" or "metricnav-no-goal"
    target_index: int | None = None  # T_W; None: the paper's for this guidance and control (paper_target_index)
    depth: str = ""  # guided conditions: "model" (Depth-Anything-V2) or "sim"; "": LoopConfig.depth_source

    @property
    def label(self) -> str:
        pol = "oracle" if self.policy == "oracle" else _short(self.policy)
        sc = "scalenet" if self.scale.startswith("scalenet") else self.scale
        g = "" if self.guidance == "none" else f"+{self.guidance}"
        if self.guidance != "none" and self.depth == "sim":
            g += "(sim depth)"
        tw = "" if self.tw == paper_target_index(self.guidance, self.control) else f"/T_W={self.tw}"
        return f"{pol}{g}/{sc}/{self.control}{tw}"

    @property
    def tw(self) -> int:
        """The T_W this condition runs with."""
        if self.target_index is None:
            return paper_target_index(self.guidance, self.control)
        return int(self.target_index)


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
    mode: str = "navigation"  # or "exploration"
    # plain policies: NoMaD's deployment samples 8 and executes the first; the first of K i.i.d. samples has the
    # same distribution as a single sample, so 1 by default (8x less denoising work); set 8 to copy NoMaD exactly
    num_samples: int = 1
    # how a plain policy's num_samples samples become the executed plan: "first" (NoMaD's deployment), "medoid"
    # (the sample nearest the others: the policy's typical plan, robust to a stray sample and to a second mode) or
    # "mean" (the waypoint-wise mean); see docs/benchmark.md, section 13
    select: str = "first"
    window: int = 12  # localisation window: nodes progress-window..progress+window can be reached
    # the robot's limits and control period; its ``target_index`` is each condition's T_W (``Condition.tw``)
    control: ControlConfig = field(default_factory=ControlConfig)
    metricnav: MetricNavConfig = field(default_factory=MetricNavConfig)
    navidiffusor: NaviDiffusorConfig = field(default_factory=NaviDiffusorConfig)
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
    # lockstep: runs of groups of this many consecutive (episode, seed) units, x conditions, advance together, each
    # step one batched policy call over the live runs (``runner``); 1: every run alone, its policy at batch 1
    batch_runs: int = 1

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
    target_index: int = TARGET_INDEX  # T_W used (the condition's)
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
# Building the pieces of a condition (inside worker processes)


MODEL_CACHE: dict = {}  # per worker process: model handles by run folder (ray_runner fills it from the object store)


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
    """A condition's scale. ``constant`` and ``constant-renorm``: v_max / f of ``cfg.control``
    (``ControlConfig.constant_phi``); ``constant:PHI`` and ``constant-renorm:PHI``: a hand-picked phi."""
    default_phi = cfg.control.constant_phi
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
            from ..models import load_metricnet

            MODEL_CACHE[key] = load_metricnet(run)
        return NetworkScale(MODEL_CACHE[key])
    raise ValueError(f"unknown scale {spec!r}: use constant, constant:PHI, constant-renorm[:PHI], oracle or scalenet:RUN")
