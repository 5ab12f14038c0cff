"""``metricnet-data eval sim`` and ``metricnet-data eval combine``: the closed-loop simulation benchmark.

One invocation runs the grid policy x guidance x scale x controller on the same episodes and seeds::

    metricnet-data synth --scenes procedural --purpose benchmark --trajectories 20 --per-scene 1 --out bench
    # validate the harness: the oracle policy with the true scale should reach (almost) every goal
    metricnet-data eval sim --episodes bench --policy oracle --scale oracle --scale constant \
        --control position --control velocity --workers 2 --out eval/oracle
    # the paper's table: NoMaD / FlowNav with the constant v_max/f scale and MetricNet, both controllers
    metricnet-data eval sim --episodes bench --policy runs/nomad --policy runs/flownav \
        --scale constant --scale scalenet:runs/scalenet --control velocity --control position --out eval/policies
    # MetricNav (guided NoMaD + MetricNet) and the NaviDiffusor-style variant (collision guidance only)
    metricnet-data eval sim --episodes bench --policy runs/nomad --scale scalenet:runs/scalenet \
        --guidance metricnav --guidance navidiffusor --control position --control velocity \
        --depth-source model --weights-depth Depth-Anything-V2-Metric-Indoor-Base-hf --out eval/metricnav
    # one table from several runs, or from slices run on different machines (--num-shards K --shard-index I)
    metricnet-data eval combine eval/oracle eval/policies eval/metricnav --out eval/all

``--metricnav`` is short for ``--guidance metricnav``. ``--mode exploration`` masks the goal and scores the
distance travelled before the first collision. Report files: see ``evaluation/report.py``.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import List, Optional

import typer

from .common import fail, user_errors

eval_app = typer.Typer(help="Closed-loop evaluation in simulation (navigation / exploration, MetricNav).",
                       no_args_is_help=True)


def _conditions(policies, scales, controls, guidance):
    from ..evaluation.closed_loop import Condition

    out = []
    for p, g, s, c in itertools.product(policies, guidance, scales, controls):
        if c not in ("position", "velocity"):
            fail(f"--control must be position or velocity, got {c!r}")
        if g not in ("none", "metricnav", "navidiffusor"):
            fail(f"--guidance must be none, metricnav or navidiffusor, got {g!r}")
        if not (s in ("constant", "oracle") or s.startswith("constant:") or s.startswith("scalenet:")):
            fail(f"--scale must be constant, constant:PHI, oracle or scalenet:RUN, got {s!r}")
        if s.startswith("scalenet:") and not Path(s.split(":", 1)[1]).exists():
            fail(f"--scale {s}: no such MetricNet run folder {s.split(':', 1)[1]!r} (train one with "
                 f"`metricnet-data train scalenet --out RUN`)")
        if p != "oracle" and not Path(p).exists():
            fail(f"--policy {p}: no such run folder (a `metricnet-data train nomad|flownav --out RUN` folder, or oracle)")
        out.append(Condition(policy=p, scale=s, control=c, guidance=g))
    return out


@eval_app.command("sim")
@user_errors
def sim(
    episodes: Path = typer.Option(..., "--episodes", help="Benchmark dataset written by `synth --purpose benchmark`."),
    policy: List[str] = typer.Option(["oracle"], "--policy", help="Policy run folder, or 'oracle' (repeatable)."),
    scale: List[str] = typer.Option(["oracle"], "--scale",
                                    help="constant | constant:PHI | oracle | scalenet:RUN (repeatable)."),
    control: List[str] = typer.Option(["position"], "--control", help="position | velocity (repeatable)."),
    metricnav: bool = typer.Option(False, "--metricnav", help="Run with MetricNav guidance (same as --guidance metricnav)."),
    guidance: List[str] = typer.Option([], "--guidance",
                                       help="none | metricnav | navidiffusor (repeatable; default none)."),
    depth_source: str = typer.Option("sim", "--depth-source", help="MetricNav depth: sim (renderer) or model."),
    weights_depth: Optional[Path] = typer.Option(None, "--weights-depth",
                                                 help="Depth-Anything-V2 metric weights (folder or file)."),
    seeds: int = typer.Option(5, "--seeds", help="Seeds per episode (0..N-1)."),
    max_steps: int = typer.Option(500, "--max-steps"),
    workers: int = typer.Option(1, "--workers", help="Worker processes over (episode, seed)."),
    mode: List[str] = typer.Option(["navigation"], "--mode", help="navigation | exploration (repeatable)."),
    limit: Optional[int] = typer.Option(None, "--limit", help="Only the first N episodes."),
    num_shards: int = typer.Option(1, "--num-shards", help="Split the episodes into K slices (for a cluster) ..."),
    shard_index: int = typer.Option(0, "--shard-index", help="... and run slice I; merge with `eval combine`."),
    render_size: int = typer.Option(96, "--render-size",
                                    help="Shorter side of the observation in pixels, the episode camera's aspect kept "
                                         "(0 = the camera's own size)."),
    samples: int = typer.Option(40, "--samples", help="MetricNav samples K."),
    policy_samples: int = typer.Option(1, "--policy-samples",
                                       help="Samples per step without guidance (the first is executed)."),
    v_max: float = typer.Option(0.2, "--v-max", help="m/s"),
    w_max: float = typer.Option(0.4, "--w-max", help="rad/s"),
    rate: float = typer.Option(4.0, "--rate", help="Control frequency f (Hz); constant scale = v_max / f."),
    plots: int = typer.Option(3, "--trajectory-plots", help="Top-down trajectory plots for the first N episodes."),
    out: Path = typer.Option(..., "--out", help="Report folder."),
    executor: str = typer.Option("local", "--executor", help="local (--workers processes) or ray (a task per "
                                 "episode x seed on the Ray runtime RAY_ADDRESS names, or a local one)."),
):
    """Run every policy x guidance x scale x controller on the same episodes and seeds; write one report."""
    from dataclasses import replace

    from ..evaluation.closed_loop import LoopConfig
    from ..evaluation.controllers import ControlConfig
    from ..evaluation.episodes import load_episodes
    from ..evaluation.metricnav import MetricNavConfig
    from ..evaluation.report import write_report
    from ..evaluation.runner import run_benchmark, steps_per_second
    from ..progress import bar, console

    g = list(guidance) or (["metricnav"] if metricnav else ["none"])
    if metricnav and "metricnav" not in g:
        g.append("metricnav")
    if depth_source not in ("sim", "model"):
        fail(f"--depth-source must be sim or model, got {depth_source!r}")
    if depth_source == "model" and weights_depth is None and any(x != "none" for x in g):
        fail("--depth-source model needs --weights-depth FILE (a local Depth-Anything-V2 metric checkpoint)")
    for m in mode:
        if m not in ("navigation", "exploration"):
            fail(f"--mode must be navigation or exploration, got {m!r}")
    if executor not in ("local", "ray"):
        fail(f"--executor must be local or ray, got {executor!r}")
    if seeds < 1 or max_steps < 1 or workers < 1:
        fail("--seeds, --max-steps and --workers must be at least 1")
    conds = _conditions(policy, scale, control, g)
    if num_shards < 1 or not (0 <= shard_index < num_shards):
        fail(f"--shard-index must be in [0, {num_shards}) (got {shard_index})")
    eps = load_episodes(episodes, limit=limit)[shard_index::num_shards]
    if not eps:
        fail(f"{episodes}: slice {shard_index} of {num_shards} holds no episode")
    ids = [e.episode_id for e in eps]
    size = None if render_size <= 0 else int(render_size)
    base = LoopConfig(
        max_steps=max_steps,
        num_samples=policy_samples,
        control=ControlConfig(rate_hz=rate, v_max=v_max, w_max=w_max),
        metricnav=MetricNavConfig(num_samples=samples),
        depth_source=depth_source,
    )
    console.print(f"{len(eps)} episodes x {seeds} seeds x {len(conds)} conditions x {len(mode)} mode(s), "
                  + ("Ray tasks" if executor == "ray" else f"{workers} worker(s)"))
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
                res = run_benchmark(episodes, ids, list(range(seeds)), conds, cfg, workers=workers,
                                    render_size=size, depth_weights=dw, progress=b.advance)
        results_all.extend(res)
        rows.extend(r.row() for r in res)
        rates[m] = steps_per_second(res)
    figs = _trajectory_figures(out, episodes, eps[: max(0, plots)], results_all, size, base)
    settings = {
        "episodes": str(episodes), "episode_ids": ids, "seeds": seeds, "conditions": [c.__dict__ for c in conds],
        "modes": list(mode), "loop": base.to_dict(), "render_size": size, "steps_per_second_per_worker": rates,
        "weights_depth": str(weights_depth) if weights_depth else None,
    }
    tables = write_report(out, rows, settings, figs)
    for m, t in tables.items():
        console.print(f"[bold]{m}[/bold]")
        console.print(json.dumps(t, indent=1))
    console.print(f"closed-loop steps/s per worker: {json.dumps({k: round(v, 1) for k, v in rates.items()})}")
    console.print(f"report: {out}/index.html")
    if failed:  # the table holds the units that ran; a rerun with the same options repeats the whole grid
        from ..store.layout import atomic_write_json

        atomic_write_json(Path(out) / "failed.json", failed)
        for f in failed:
            console.print(f"FAILED {f['mode']} episode {f['episode_id']} seed {f['seed']}: {f['reason']}",
                          style="red", highlight=False)
        console.print(f"{len(failed)} unit(s) failed (listed in {out}/failed.json); the report covers the rest",
                      style="red", highlight=False)
        raise typer.Exit(3)


def _trajectory_figures(out: Path, root: Path, eps, results, size, cfg) -> list[str]:
    from ..evaluation.report import trajectory_plot
    from ..evaluation.sim_world import SimWorld

    figs = []
    for ep in eps:
        world = SimWorld(ep, render_size=size, robot_radius=cfg.robot_radius)
        paths = {}
        for r in results:
            if r.episode_id == ep.episode_id and r.seed == 0 and r.path is not None:
                tag = f"{r.condition.label} {r.mode[:3]} {r.fraction:.2f}" + (" [collided]" if r.collided else "")
                paths[tag] = r.path
        name = f"trajectories/{ep.episode_id}.png"
        trajectory_plot(world.occupancy(), ep.positions, paths, f"episode {ep.episode_id} (seed 0)", Path(out) / name)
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


def register(app: typer.Typer) -> None:
    app.add_typer(eval_app, name="eval")
