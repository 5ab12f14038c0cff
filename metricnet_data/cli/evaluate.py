"""``metricnet-data eval sim`` and ``metricnet-data eval combine``: the closed-loop simulation benchmark;
``metricnet-data eval scalenet`` (``cli/eval_scalenet.py``): MetricNet's figures on any dataset.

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

import json
from pathlib import Path
from typing import List, Optional

import typer

from ..core.robot import METRICNAV_VELOCITY_TARGET_INDEX, RATE_HZ, TARGET_INDEX, V_MAX, W_MAX
from ..evaluation.benchmark import EvalSimSpec, run_eval_sim
from .common import user_errors
from .eval_scalenet import scalenet

eval_app = typer.Typer(help="Closed-loop evaluation in simulation (navigation / exploration, MetricNav).",
                       no_args_is_help=True)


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
    target_index: int = typer.Option(TARGET_INDEX, "--target-index", help="T_W: the last executed waypoint (0-based; the paper: 3)."),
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
                                 "group of --batch-runs (episode, seed) units on the Ray runtime RAY_ADDRESS names, "
                                 "or a local one)."),
    batch_runs: int = typer.Option(8, "--batch-runs",
                                   help="Lockstep: groups of N consecutive (episode, seed) units run together, x "
                                        "every condition, each step one batched call of each policy over the live "
                                        "runs (the groups do not depend on --workers, so neither do the results). "
                                        "1: every run alone, its policy at batch 1."),
):
    """Run every policy x guidance x scale x controller on the same episodes and seeds; write one report."""
    spec = EvalSimSpec(**{k: v for k, v in locals().items() if k != "out"})
    code = run_eval_sim(spec, out)
    if code:
        raise typer.Exit(code)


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


eval_app.command("scalenet")(user_errors(scalenet))


def register(app: typer.Typer) -> None:
    app.add_typer(eval_app, name="eval")
