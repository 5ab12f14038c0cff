"""``eval sim`` as a library function: :class:`EvalSimSpec` (the command's options, typed) and
:func:`run_eval_sim` (checks, the grid of conditions, the observation size, every mode, the report, the figures,
``failed.json`` and the exit status).

The command parses its options into an :class:`EvalSimSpec` and calls :func:`run_eval_sim`; a Python caller does
the same and gets the same checks: a bad option raises :class:`EvalSpecError` with the message the command
prints (exit status 2), and the return value is the command's exit status (0, or 3 when some episodes were
rejected or some (episode, seed) units failed: they are listed in ``failed.json`` and the report covers the rest).
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

from ..core.robot import METRICNAV_VELOCITY_TARGET_INDEX, RATE_HZ, TARGET_INDEX, V_MAX, W_MAX

EXIT_OK, EXIT_REJECTED = 0, 3
MODES = ("navigation", "exploration")
CONTEXTS = ("distance", "steps")
CONTROLS = ("position", "velocity")
EXECUTORS = ("local", "ray")


class EvalSpecError(ValueError):
    """An ``eval sim`` option that cannot be used as given (the message names the option and the fix)."""


@dataclass
class EvalSimSpec:
    """The options of ``metricnet-data eval sim`` (same names, same defaults; ``--trajectory-plots`` is ``plots``)."""

    episodes: Path
    policy: list[str] = field(default_factory=lambda: ["oracle"])
    scale: list[str] = field(default_factory=lambda: ["oracle"])
    control: list[str] = field(default_factory=lambda: ["position"])
    metricnav: bool = False
    guidance: list[str] = field(default_factory=list)
    depth_source: str = "model"
    weights_depth: Path | None = None
    target_index: int = TARGET_INDEX
    metricnav_velocity_tw: int = METRICNAV_VELOCITY_TARGET_INDEX
    goal_waypoint: int = 5
    budget: str = "time"
    budget_factor: float = 2.0
    context: str = "distance"
    seeds: int = 5
    max_steps: int | None = None
    workers: int = 1
    mode: list[str] = field(default_factory=lambda: ["navigation"])
    limit: int | None = None
    num_shards: int = 1
    shard_index: int = 0
    render_size: int = -1
    samples: int = 40
    scene_dir: Path | None = None
    policy_samples: int = 1
    select: str = "first"
    v_max: float = V_MAX
    w_max: float = W_MAX
    rate: float = RATE_HZ
    plots: int = 3
    executor: str = "local"
    batch_runs: int = 8

    def __post_init__(self) -> None:
        self.episodes = Path(self.episodes)
        self.weights_depth = Path(self.weights_depth) if self.weights_depth is not None else None
        self.scene_dir = Path(self.scene_dir) if self.scene_dir is not None else None
        for k in ("policy", "scale", "control", "guidance", "mode"):
            setattr(self, k, [getattr(self, k)] if isinstance(getattr(self, k), str) else list(getattr(self, k)))

    def guidances(self) -> list[str]:
        """``--guidance`` values, ``--metricnav`` folded in (none when neither is given)."""
        g = list(self.guidance) or (["metricnav"] if self.metricnav else ["none"])
        if self.metricnav and "metricnav" not in g:
            g.append("metricnav")
        return g


def fail(message: str):
    raise EvalSpecError(message)


def conditions(policies, scales, controls, guidance, depth="model", target_index=TARGET_INDEX,
               metricnav_velocity_tw=METRICNAV_VELOCITY_TARGET_INDEX):
    """The grid policy x guidance x scale x controller as Conditions, each value checked."""
    from .conditions import GUIDANCE, ORACLES, Condition, paper_target_index

    out = []
    for t in (target_index, metricnav_velocity_tw):
        if not 0 <= int(t) <= 7:
            fail(f"--target-index / --metricnav-velocity-target-index must be a waypoint index 0..7, got {t}")
    for p, g, s, c in itertools.product(policies, guidance, scales, controls):
        if c not in CONTROLS:
            fail(f"--control must be position or velocity, got {c!r}")
        if g not in GUIDANCE:
            fail(f"--guidance must be one of {', '.join(GUIDANCE)}, got {g!r}")
        if not (s in ("constant", "constant-renorm", "oracle") or s.startswith("constant:")
                or s.startswith("constant-renorm:") or s.startswith("scalenet:")):
            fail(f"--scale must be constant, constant:PHI, constant-renorm[:PHI], oracle or scalenet:RUN, got {s!r}")
        if s.startswith("scalenet:") and not Path(s.split(":", 1)[1]).exists():
            fail(f"--scale {s}: no such MetricNet run folder {s.split(':', 1)[1]!r} (train one with "
                 f"`metricnet-data train scalenet --out RUN`)")
        if p not in ORACLES and not Path(p).exists():
            fail(f"--policy {p}: no such run folder (a `metricnet-data train nomad|flownav --out RUN` folder, oracle or oracle-topomap)")
        tw = paper_target_index(g, c, target_index, metricnav_velocity_tw)
        out.append(Condition(policy=p, scale=s, control=c, guidance=g, target_index=tw,
                             depth="" if g == "none" else depth))
    return out


def check(spec: EvalSimSpec) -> list:
    """Every check of the options that needs no episode; returns the conditions of the grid."""
    from ..core.settings import BOUNDS
    from ..models.encoders.depth import NO_WEIGHTS
    from .conditions import BUDGETS, DEPTH_SOURCES, MAX_BATCH_RUNS, MAX_POLICY_SAMPLES, SELECTIONS

    s, g = spec, spec.guidances()
    if s.depth_source not in DEPTH_SOURCES:
        fail(f"--depth-source must be model or sim, got {s.depth_source!r}")
    if s.depth_source == "model" and any(x != "none" for x in g):
        if s.weights_depth is None:
            fail(NO_WEIGHTS)
        if not s.weights_depth.exists():
            fail(f"--weights-depth {s.weights_depth}: no such file or folder. {NO_WEIGHTS}")
    for m in s.mode:
        if m not in MODES:
            fail(f"--mode must be navigation or exploration, got {m!r}")
    if s.budget not in BUDGETS:
        fail(f"--budget must be {' or '.join(BUDGETS)}, got {s.budget!r}")
    if s.executor not in EXECUTORS:
        fail(f"--executor must be local or ray, got {s.executor!r}")
    if s.context not in CONTEXTS:
        fail(f"--context must be distance or steps, got {s.context!r}")
    if s.select not in SELECTIONS:
        fail(f"--select must be one of {', '.join(SELECTIONS)}, got {s.select!r}")
    if not 1 <= s.policy_samples <= MAX_POLICY_SAMPLES:
        fail(f"--policy-samples must be 1..{MAX_POLICY_SAMPLES} (NoMaD draws 8), got {s.policy_samples}")
    if not 1 <= s.batch_runs <= MAX_BATCH_RUNS:
        fail(f"--batch-runs must be 1..{MAX_BATCH_RUNS} (1: every run alone at batch 1), got {s.batch_runs}")
    if s.seeds < 1 or (s.max_steps is not None and s.max_steps < 1) or s.workers < 1 or s.budget_factor <= 0:
        fail("--seeds, --max-steps and --workers must be at least 1, --budget-factor positive")
    if s.seeds > BOUNDS["seeds"][1] or s.workers > BOUNDS["workers"][1] or (s.limit is not None and s.limit < 1):
        fail(f"--seeds must be at most {BOUNDS['seeds'][1]:,}, --workers at most {BOUNDS['workers'][1]:,}, "
             f"--limit at least 1 (got --seeds {s.seeds}, --workers {s.workers}, --limit {s.limit})")
    if not 0 <= s.goal_waypoint <= 7:
        fail(f"--goal-waypoint must be a waypoint index 0..7, got {s.goal_waypoint}")
    conds = conditions(s.policy, s.scale, s.control, g, s.depth_source, s.target_index, s.metricnav_velocity_tw)
    if s.select != "first" and s.policy_samples < 2 and any(c.guidance == "none" for c in conds):
        fail(f"--select {s.select} chooses among samples: give --policy-samples 2 or more (NoMaD draws 8)")
    if s.num_shards < 1 or not (0 <= s.shard_index < s.num_shards):
        fail(f"--shard-index must be in [0, {s.num_shards}) (got {s.shard_index})")
    if s.scene_dir is not None and not s.scene_dir.is_dir():
        fail(f"--scene-dir {s.scene_dir}: no such folder")
    return conds


def observations(spec: EvalSimSpec, camera: dict | None, conds: list):
    """The ObservationSpec of the run: the checkpoints' training frames unless ``--render-size`` overrides them
    (a warning then), the shorter side ``render_size`` with the episode camera's aspect kept."""
    from ..progress import console
    from .conditions import ORACLES
    from .sim_world import ObservationSpec, training_observations

    runs = sorted({c.policy for c in conds if c.policy not in ORACLES}
                  | {c.scale.split(":", 1)[1] for c in conds if c.scale.startswith("scalenet:")})
    trained, notes = training_observations(runs)
    for n in notes:
        console.print(f"[yellow]warning:[/yellow] {n}", highlight=False)
    if spec.render_size < 0:
        return trained or ObservationSpec(size=None, antialias=True, jpeg_quality=90)
    size = ObservationSpec(size=None, antialias=True, jpeg_quality=trained.jpeg_quality if trained else 90)
    if spec.render_size > 0:
        from ..sim.camera import Camera

        cam = Camera.from_dict(camera) if camera else Camera()
        f = float(spec.render_size) / min(cam.width, cam.height)
        size = ObservationSpec((max(1, round(cam.width * f)), max(1, round(cam.height * f))), True, size.jpeg_quality)
    if trained is not None and size != trained:
        console.print(f"[yellow]warning:[/yellow] --render-size {spec.render_size}: observations {size.describe()}, "
                      f"but the checkpoints trained on {trained.describe()}; results are not comparable "
                      "(leave --render-size out for parity)", highlight=False)
    return size


def loop_config(spec: EvalSimSpec):
    """The LoopConfig every mode runs under (``mode`` set per mode)."""
    from .conditions import LoopConfig
    from .controllers import ControlConfig
    from .metricnav import MetricNavConfig

    return LoopConfig(
        budget=spec.budget,
        budget_factor=spec.budget_factor,
        max_steps=spec.max_steps,
        num_samples=spec.policy_samples,
        select=spec.select,
        control=ControlConfig(rate_hz=spec.rate, v_max=spec.v_max, w_max=spec.w_max),  # T_W: each condition's
        metricnav=MetricNavConfig(num_samples=spec.samples, goal_waypoint=spec.goal_waypoint),
        depth_source=spec.depth_source,
        context=spec.context,
        scene_dir=str(spec.scene_dir.resolve()) if spec.scene_dir is not None else None,
        batch_runs=spec.batch_runs,
    )


def run_eval_sim(spec: EvalSimSpec, out: Path | str) -> int:
    """Run every policy x guidance x scale x controller of ``spec`` on the same episodes and seeds, in every mode,
    and write one report to ``out``; returns the exit status (0, or 3 with ``out/failed.json``)."""
    from ..progress import bar, console
    from .episodes import load_episodes
    from .report import write_report
    from .runner import run_benchmark, steps_per_second

    out = Path(out)
    conds = check(spec)
    rejected: list = []
    eps = load_episodes(spec.episodes, limit=spec.limit, scene_dir=spec.scene_dir,
                        rejected=rejected)[spec.shard_index::spec.num_shards]
    for r in rejected:
        console.print(f"REJECTED {r}", style="red", highlight=False, markup=False)
    if not eps:
        fail(f"{spec.episodes}: slice {spec.shard_index} of {spec.num_shards} holds no episode")
    ids = [e.episode_id for e in eps]
    size = observations(spec, eps[0].camera, conds)
    console.print(f"observations: {size.describe()}", highlight=False)
    base = loop_config(spec)
    console.print(f"{len(eps)} episodes x {spec.seeds} seeds x {len(conds)} conditions x {len(spec.mode)} mode(s), "
                  + ("Ray tasks" if spec.executor == "ray" else f"{spec.workers} worker(s)")
                  + f"; {base.describe_budget()}")
    rows, results_all, rates, failed = [], [], {}, []
    dw = str(spec.weights_depth) if spec.weights_depth else None
    for m in spec.mode:
        cfg = replace(base, mode=m)
        bad: list = []
        with bar(f"eval {m}", len(ids) * spec.seeds) as b:
            res = run_benchmark(spec.episodes, ids, list(range(spec.seeds)), conds, cfg, workers=spec.workers,
                                render_size=size, depth_weights=dw, progress=b.advance, failed=bad,
                                executor=spec.executor)
        failed.extend(dict(f, mode=m) for f in bad)
        results_all.extend(res)
        rows.extend(r.row() for r in res)
        rates[m] = steps_per_second(res)
    figs = trajectory_figures(out, eps[: max(0, spec.plots)], results_all, size, base)
    settings = {
        "episodes": str(spec.episodes), "episode_ids": ids, "seeds": spec.seeds,
        "conditions": [c.__dict__ for c in conds], "modes": list(spec.mode), "loop": base.to_dict(),
        "observations": {"size": list(size.size) if size.size else None, "antialias": size.antialias,
                         "jpeg_quality": size.jpeg_quality},
        "weights_depth": dw, "budget": base.describe_budget(),
    }
    tables = write_report(out, rows, settings, figs, timing={"steps_per_second_per_worker": rates})
    for m, t in tables.items():
        console.print(f"[bold]{m}[/bold]")
        console.print(json.dumps(t, indent=1))
    console.print(f"closed-loop steps/s per worker: {json.dumps({k: round(v, 1) for k, v in rates.items()})}")
    console.print(f"report: {out}/index.html")
    if not (failed or rejected):
        return EXIT_OK
    # the table holds the units that ran; a rerun with the same options repeats the grid
    from ..store.layout import atomic_write_json

    atomic_write_json(out / "failed.json", failed + [{"rejected": str(r)} for r in rejected])
    for r in rejected:
        console.print(f"REJECTED {r}", style="red", highlight=False, markup=False)
    for f in failed:
        console.print(f"FAILED {f['mode']} episode {f['episode_id']} seed {f['seed']}: {f['reason']}",
                      style="red", highlight=False, markup=False)
    if not rows:
        fail(f"nothing could be evaluated: {len(rejected)} episode(s) or shard(s) rejected, {len(failed)} unit(s) "
             f"failed (listed in {out}/failed.json)")
    console.print(f"{len(rejected)} episode(s) or shard(s) rejected, {len(failed)} unit(s) failed (listed in "
                  f"{out}/failed.json); the report covers the rest", style="red", highlight=False)
    return EXIT_REJECTED


def trajectory_figures(out: Path, eps, results, size, cfg) -> list[str]:
    """Top-down plots of seed 0 of every condition for the episodes ``eps``; the report-relative file names."""
    from ..progress import console
    from .report import trajectory_plot
    from .sim_world import SimWorld

    figs = []
    for ep in eps:
        paths = {}
        for r in results:
            if r.episode_id == ep.episode_id and r.seed == 0 and r.path is not None:
                tag = f"{r.condition.label} {r.mode[:3]} {r.fraction:.2f}" + (" [collided]" if r.collided else "")
                paths[tag] = r.path
        if not paths:  # the episode's units failed: nothing to draw
            continue
        safe = re.sub(r"[^A-Za-z0-9._-]", "_", ep.episode_id).strip(".")[:80] or "episode"
        if safe != ep.episode_id:  # a name that is not a plain file name keeps a hash of the original
            safe += "-" + hashlib.sha256(ep.episode_id.encode()).hexdigest()[:8]
        name = f"trajectories/{safe}.png"
        try:
            world = SimWorld(ep, render_size=size)
            trajectory_plot(world.occupancy(), ep.positions, paths, f"episode {ep.episode_id[:80]} (seed 0)",
                            Path(out) / name, robot_radius=world.robot_radius)
        except (ValueError, OSError, MemoryError) as e:
            console.print(f"[yellow]warning:[/yellow] no trajectory plot for episode {ep.episode_id[:80]!r}: {e}",
                          highlight=False)
            continue
        figs.append(name)
    return figs
