"""``metricnet-data eval sim`` and ``metricnet-data eval combine``: the closed-loop simulation benchmark;
``metricnet-data eval scalenet``: MetricNet's figures on any dataset (overall, turning, straight, per stride).

One invocation runs the grid policy x guidance x scale x controller on the same episodes and seeds::

    metricnet-data synth --scenes procedural --purpose benchmark --trajectories 20 --per-scene 1 --out bench
    # validate the harness: the oracle policy with the true scale should reach (almost) every goal
    metricnet-data eval sim --episodes bench --policy oracle --scale oracle --scale constant \
        --control position --control velocity --workers 2 --out eval/oracle
    # NoMaD / FlowNav with the constant v_max/f scale and MetricNet, both controllers, both modes (the box plots)
    metricnet-data eval sim --episodes bench --policy runs/nomad --policy runs/flownav \
        --scale constant --scale scalenet:runs/scalenet --control velocity --control position \
        --mode navigation --mode exploration --out eval/policies
    # NaviDiffusor (NoMaD + its collision guidance) and MetricNav (NoMaD + MetricNet + guidance; T_W = 1 under
    # velocity control, as the paper runs it), depth from Depth-Anything-V2 metric
    metricnet-data eval sim --episodes bench --policy runs/nomad --scale scalenet:runs/scalenet \
        --guidance navidiffusor --guidance metricnav --control velocity --control position \
        --weights-depth Depth-Anything-V2-Metric-Indoor-Base-hf --out eval/guided
    # one table from several runs, or from slices run on different machines (--num-shards K --shard-index I)
    metricnet-data eval combine eval/oracle eval/policies eval/guided --out eval/all
    # MetricNet alone on scenes it never saw (another synth seed): MAE against the mean-phi baseline, turning and
    # straight segments, the scatter
    metricnet-data synth --scenes procedural --purpose scalenet --trajectories 60 --seed 7 --out heldout
    metricnet-data eval scalenet runs/scalenet --data heldout --out eval/scalenet-heldout

``--metricnav`` is short for ``--guidance metricnav``; ``metricnav-no-goal`` is MetricNav without its goal terms
(an ablation). ``--depth-source sim`` replaces Depth-Anything-V2 by the renderer's depth (an ablation: every label
says "sim depth"). ``--mode exploration`` masks the goal and scores the distance travelled before the first
collision. The budget is simulated time by default (``--budget time``); ``--budget steps`` is the literal 500
steps. Report files: see ``evaluation/report.py``; the protocol's choices: ``docs/benchmark.md``.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import List, Optional

import typer

from ..core.robot import METRICNAV_VELOCITY_TARGET_INDEX, RATE_HZ, TARGET_INDEX, V_MAX, W_MAX
from .common import fail, user_errors

eval_app = typer.Typer(help="Closed-loop evaluation in simulation (navigation / exploration, MetricNav).",
                       no_args_is_help=True)


def _conditions(policies, scales, controls, guidance, depth="model", target_index=TARGET_INDEX,
                metricnav_velocity_tw=METRICNAV_VELOCITY_TARGET_INDEX):
    from ..evaluation.conditions import GUIDANCE, ORACLES, Condition, paper_target_index

    out = []
    for t in (target_index, metricnav_velocity_tw):
        if not 0 <= int(t) <= 7:
            fail(f"--target-index / --metricnav-velocity-target-index must be a waypoint index 0..7, got {t}")
    for p, g, s, c in itertools.product(policies, guidance, scales, controls):
        if c not in ("position", "velocity"):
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


@eval_app.command("sim")
@user_errors
def sim(
    episodes: Path = typer.Option(..., "--episodes", help="Benchmark dataset written by `synth --purpose benchmark`."),
    policy: List[str] = typer.Option(["oracle"], "--policy", help="Policy run folder, 'oracle' (the privileged planner) or 'oracle-topomap' (the topomap's polyline) (repeatable)."),
    scale: List[str] = typer.Option(["oracle"], "--scale",
                                    help="constant | constant:PHI | constant-renorm[:PHI] | oracle | scalenet:RUN (repeatable)."),
    control: List[str] = typer.Option(["position"], "--control", help="position | velocity (repeatable)."),
    metricnav: bool = typer.Option(False, "--metricnav", help="Run with MetricNav guidance (same as --guidance metricnav)."),
    guidance: List[str] = typer.Option([], "--guidance",
                                       help="none | metricnav | navidiffusor | metricnav-no-goal (repeatable; "
                                            "default none)."),
    depth_source: str = typer.Option("model", "--depth-source",
                                     help="Depth for MetricNav / NaviDiffusor: model (Depth-Anything-V2 metric, the "
                                          "paper's; needs --weights-depth) or sim (the renderer's: an ablation, "
                                          "labelled 'sim depth')."),
    weights_depth: Optional[Path] = typer.Option(None, "--weights-depth",
                                                 help="Depth-Anything-V2 metric weights: a transformers folder, e.g. "
                                                      "Depth-Anything-V2-Metric-Indoor-Base-hf, or a state-dict file."),
    target_index: int = typer.Option(TARGET_INDEX, "--target-index",
                                     help="T_W: the last executed waypoint (0-based; the paper: 3)."),
    metricnav_velocity_tw: int = typer.Option(METRICNAV_VELOCITY_TARGET_INDEX, "--metricnav-velocity-target-index",
                                              help="T_W of MetricNav under velocity control (the paper: 1)."),
    goal_waypoint: int = typer.Option(5, "--goal-waypoint",
                                      help="MetricNav: 0-based index of waypoint N for the goal direction (5)."),
    budget: str = typer.Option("time", "--budget",
                               help="time: --budget-factor x path length / v_max of simulated time (both controllers "
                                    "could finish); steps: --max-steps (500) steps."),
    budget_factor: float = typer.Option(2.0, "--budget-factor", help="Time budget in units of path length / v_max."),
    context: str = typer.Option("distance", "--context",
                                help="Policy context frames: distance (spaced like the waypoints, as in training; a "
                                     "frame at every executed waypoint) or steps (the last 4 control steps)."),
    seeds: int = typer.Option(5, "--seeds", help="Seeds per episode (0..N-1)."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps",
                                            help="Step cap (default: 500 with --budget steps, none with time)."),
    workers: int = typer.Option(1, "--workers", help="Worker processes over (episode, seed)."),
    mode: List[str] = typer.Option(["navigation"], "--mode", help="navigation | exploration (repeatable)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N episodes."),
    num_shards: int = typer.Option(1, "--num-shards", help="Split the episodes into K slices (for a cluster) ..."),
    shard_index: int = typer.Option(0, "--shard-index", help="... and run slice I; merge with `eval combine`."),
    render_size: int = typer.Option(-1, "--render-size",
                                    help="Shorter side of the observation in pixels, the episode camera's aspect kept "
                                         "(0 = the camera's own size). Default: the size, anti-aliasing and JPEG "
                                         "quality of the checkpoints' training frames (a warning when overridden)."),
    samples: int = typer.Option(40, "--samples", help="MetricNav samples K."),
    scene_dir: Optional[Path] = typer.Option(None, "--scene-dir",
                                             help="The folder of the mesh scenes (mp3d / hm3d) the episodes were made "
                                                  "in: an episode's mesh is read only from inside it."),
    policy_samples: int = typer.Option(1, "--policy-samples",
                                       help="Samples per step without guidance (--select picks the executed one)."),
    select: str = typer.Option("first", "--select",
                               help="Which of the --policy-samples samples a plain policy executes: first (NoMaD's "
                                    "deployment), medoid (the one nearest the others) or mean (waypoint-wise)."),
    v_max: float = typer.Option(V_MAX, "--v-max", help="m/s"),
    w_max: float = typer.Option(W_MAX, "--w-max", help="rad/s"),
    rate: float = typer.Option(RATE_HZ, "--rate", help="Control frequency f (Hz); constant scale = v_max / f."),
    plots: int = typer.Option(3, "--trajectory-plots", help="Top-down trajectory plots for the first N episodes."),
    out: Path = typer.Option(..., "--out", help="Report folder."),
    executor: str = typer.Option("local", "--executor", help="local (--workers processes) or ray (a task per "
                                 "episode x seed on the Ray runtime RAY_ADDRESS names, or a local one)."),
):
    """Run every policy x guidance x scale x controller on the same episodes and seeds; write one report."""
    from dataclasses import replace

    from ..evaluation.conditions import LoopConfig
    from ..evaluation.controllers import ControlConfig
    from ..evaluation.episodes import load_episodes
    from ..evaluation.metricnav import MetricNavConfig
    from ..evaluation.report import write_report
    from ..evaluation.runner import run_benchmark, steps_per_second
    from ..progress import bar, console

    g = list(guidance) or (["metricnav"] if metricnav else ["none"])
    if metricnav and "metricnav" not in g:
        g.append("metricnav")
    from ..evaluation.conditions import BUDGETS, DEPTH_SOURCES, ORACLES
    from ..models.encoders.depth import NO_WEIGHTS

    if depth_source not in DEPTH_SOURCES:
        fail(f"--depth-source must be model or sim, got {depth_source!r}")
    if depth_source == "model" and any(x != "none" for x in g):
        if weights_depth is None:
            fail(NO_WEIGHTS)
        if not weights_depth.exists():
            fail(f"--weights-depth {weights_depth}: no such file or folder. {NO_WEIGHTS}")
    for m in mode:
        if m not in ("navigation", "exploration"):
            fail(f"--mode must be navigation or exploration, got {m!r}")
    if budget not in BUDGETS:
        fail(f"--budget must be {' or '.join(BUDGETS)}, got {budget!r}")
    if executor not in ("local", "ray"):
        fail(f"--executor must be local or ray, got {executor!r}")
    if context not in ("distance", "steps"):
        fail(f"--context must be distance or steps, got {context!r}")
    from ..evaluation.conditions import MAX_POLICY_SAMPLES, SELECTIONS

    if select not in SELECTIONS:
        fail(f"--select must be one of {', '.join(SELECTIONS)}, got {select!r}")
    if not 1 <= policy_samples <= MAX_POLICY_SAMPLES:
        fail(f"--policy-samples must be 1..{MAX_POLICY_SAMPLES} (NoMaD draws 8), got {policy_samples}")
    from ..core.settings import BOUNDS

    if seeds < 1 or (max_steps is not None and max_steps < 1) or workers < 1 or budget_factor <= 0:
        fail("--seeds, --max-steps and --workers must be at least 1, --budget-factor positive")
    if seeds > BOUNDS["seeds"][1] or workers > BOUNDS["workers"][1] or (limit is not None and limit < 1):
        fail(f"--seeds must be at most {BOUNDS['seeds'][1]:,}, --workers at most {BOUNDS['workers'][1]:,}, "
             f"--limit at least 1 (got --seeds {seeds}, --workers {workers}, --limit {limit})")
    if not 0 <= goal_waypoint <= 7:
        fail(f"--goal-waypoint must be a waypoint index 0..7, got {goal_waypoint}")
    conds = _conditions(policy, scale, control, g, depth_source, target_index, metricnav_velocity_tw)
    if select != "first" and policy_samples < 2 and any(c.guidance == "none" for c in conds):
        fail(f"--select {select} chooses among samples: give --policy-samples 2 or more (NoMaD draws 8)")
    if num_shards < 1 or not (0 <= shard_index < num_shards):
        fail(f"--shard-index must be in [0, {num_shards}) (got {shard_index})")
    if scene_dir is not None and not scene_dir.is_dir():
        fail(f"--scene-dir {scene_dir}: no such folder")
    rejected: list = []
    eps = load_episodes(episodes, limit=limit, scene_dir=scene_dir, rejected=rejected)[shard_index::num_shards]
    for r in rejected:
        console.print(f"REJECTED {r}", style="red", highlight=False, markup=False)
    if not eps:
        fail(f"{episodes}: slice {shard_index} of {num_shards} holds no episode")
    ids = [e.episode_id for e in eps]
    from ..evaluation.sim_world import ObservationSpec, training_observations

    runs = sorted({c.policy for c in conds if c.policy not in ORACLES}
                  | {c.scale.split(":", 1)[1] for c in conds if c.scale.startswith("scalenet:")})
    trained, notes = training_observations(runs)
    for n in notes:
        console.print(f"[yellow]warning:[/yellow] {n}", highlight=False)
    if render_size < 0:
        size = trained or ObservationSpec(size=None, antialias=True, jpeg_quality=90)
    else:
        size = ObservationSpec(size=None if render_size == 0 else None, antialias=True,
                               jpeg_quality=trained.jpeg_quality if trained else 90)
        if render_size > 0:
            from ..sim.camera import Camera

            cam = Camera.from_dict(eps[0].camera) if eps[0].camera else Camera()
            f = float(render_size) / min(cam.width, cam.height)
            size = ObservationSpec((max(1, round(cam.width * f)), max(1, round(cam.height * f))), True,
                                   size.jpeg_quality)
        if trained is not None and size != trained:
            console.print(f"[yellow]warning:[/yellow] --render-size {render_size}: observations {size.describe()}, "
                          f"but the checkpoints trained on {trained.describe()}; results are not comparable "
                          "(leave --render-size out for parity)", highlight=False)
    console.print(f"observations: {size.describe()}", highlight=False)
    base = LoopConfig(
        budget=budget,
        budget_factor=budget_factor,
        max_steps=max_steps,
        num_samples=policy_samples,
        select=select,
        control=ControlConfig(rate_hz=rate, v_max=v_max, w_max=w_max),  # T_W: each condition's
        metricnav=MetricNavConfig(num_samples=samples, goal_waypoint=goal_waypoint),
        depth_source=depth_source,
        context=context,
        scene_dir=str(scene_dir.resolve()) if scene_dir is not None else None,
    )
    console.print(f"{len(eps)} episodes x {seeds} seeds x {len(conds)} conditions x {len(mode)} mode(s), "
                  + ("Ray tasks" if executor == "ray" else f"{workers} worker(s)") + f"; {base.describe_budget()}")
    rows, results_all, rates, failed = [], [], {}, []
    for m in mode:
        cfg = replace(base, mode=m)
        dw = str(weights_depth) if weights_depth else None
        with bar(f"eval {m}", len(ids) * seeds) as b:
            if executor == "ray":
                from ..evaluation.ray_runner import run_benchmark_ray

                res, bad = run_benchmark_ray(episodes, ids, list(range(seeds)), conds, cfg, render_size=size,
                                             depth_weights=dw, progress=b.advance)
                failed.extend(dict(f, mode=m) for f in bad)
            else:
                bad: list = []
                res = run_benchmark(episodes, ids, list(range(seeds)), conds, cfg, workers=workers,
                                    render_size=size, depth_weights=dw, progress=b.advance, failed=bad)
                failed.extend(dict(f, mode=m) for f in bad)
        results_all.extend(res)
        rows.extend(r.row() for r in res)
        rates[m] = steps_per_second(res)
    figs = _trajectory_figures(out, episodes, eps[: max(0, plots)], results_all, size, base)
    settings = {
        "episodes": str(episodes), "episode_ids": ids, "seeds": seeds, "conditions": [c.__dict__ for c in conds],
        "modes": list(mode), "loop": base.to_dict(),
        "observations": {"size": list(size.size) if size.size else None, "antialias": size.antialias,
                         "jpeg_quality": size.jpeg_quality},
        "weights_depth": str(weights_depth) if weights_depth else None, "budget": base.describe_budget(),
    }
    tables = write_report(out, rows, settings, figs, timing={"steps_per_second_per_worker": rates})
    for m, t in tables.items():
        console.print(f"[bold]{m}[/bold]")
        console.print(json.dumps(t, indent=1))
    console.print(f"closed-loop steps/s per worker: {json.dumps({k: round(v, 1) for k, v in rates.items()})}")
    console.print(f"report: {out}/index.html")
    if failed or rejected:  # the table holds the units that ran; a rerun with the same options repeats the grid
        from ..store.layout import atomic_write_json

        atomic_write_json(Path(out) / "failed.json", failed + [{"rejected": str(r)} for r in rejected])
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
        raise typer.Exit(3)


def _trajectory_figures(out: Path, root: Path, eps, results, size, cfg) -> list[str]:
    from ..evaluation.report import trajectory_plot
    from ..evaluation.sim_world import SimWorld

    import hashlib
    import re

    from ..progress import console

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


@eval_app.command("combine")
@user_errors
def combine(
    reports: List[Path] = typer.Argument(..., help="Report folders written by `eval sim --out`."),
    out: Path = typer.Option(..., "--out", help="Combined report folder."),
):
    """Merge several reports (e.g. one run per policy or per machine) into one table and box plots."""
    from ..evaluation.report import combine_reports
    from ..progress import console

    tables = combine_reports(list(reports), out)
    console.print(json.dumps(tables, indent=1))
    console.print(f"report: {out}/index.html")


@eval_app.command("scalenet")
@user_errors
def scalenet(
    run: Path = typer.Argument(..., help="A `metricnet-data train scalenet --out RUN` folder (its latest checkpoint)."),
    data: List[Path] = typer.Option(..., "--data", help="Dataset folder(s) to score on (repeatable)."),
    split: str = typer.Option("all", "--split", help="all | train | test: which segments of the datasets."),
    out: Path = typer.Option(..., "--out", help="Report folder (metrics.json, predictions.csv, index.html)."),
    batch_size: int = typer.Option(256, "--batch-size"),
    workers: int = typer.Option(0, "--workers", help="DataLoader worker processes."),
):
    """Score MetricNet on datasets (e.g. scenes it never trained on): MAE and relative error against the mean-phi and
    constant baselines, overall, on turning and on straight segments, per stride, with the scatter."""
    from ..evaluation.scale_eval import check_out_folder, score_scalenet, write_scale_report
    from ..progress import console

    if split not in ("all", "train", "test"):
        fail(f"--split {split!r}: use all, train or test")
    check_out_folder(out)
    for d in data:
        if not (Path(d) / "manifest.json").is_file():
            fail(f"--data {d}: not a dataset folder (no manifest.json)")
    fig, pred = score_scalenet(run, list(data), split, batch_size, workers, say=console.print)
    page = write_scale_report(out, fig, pred)
    t, st = fig["turning"], fig["straight"]
    ratio = fig["mae_over_mean_baseline"]
    console.print(f"{fig['samples']} segments: MAE {fig['mae_m']:.4f} m, {ratio if ratio is None else round(ratio, 3)}x the "
                  f"mean-phi baseline ({fig['baseline_mean_mae_m']:.4f} m); relative error {fig['rel_err']:.3f} "
                  f"(turning {t.get('rel_err', float('nan')):.3f} over {t['samples']}, straight "
                  f"{st.get('rel_err', float('nan')):.3f} over {st['samples']})")
    console.print(f"report: {page}")


def register(app: typer.Typer) -> None:
    app.add_typer(eval_app, name="eval")
