"""The whole mission in one command, on procedural scenes with no download: synth -> train -> eval -> reports.

Every stage runs the same ``metricnet-data`` command a user would type (printed before it runs), so the demo is
also a worked example. A stage whose output is already complete is skipped, so an interrupted demo resumes.
"""

from __future__ import annotations

import html
import json
import re
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from .progress import console

# `metricnet-data demo --profile small`: the sizes for a slow machine (14 min 24 s on 2 cores without AVX-512 at
# 06287e0; docs/results.md). Synthetic data is cheap, so the models see many distinct scenes: generalisation to
# unseen scenes is what the closed loop measures. Every model trains on cached, frozen EfficientNet-Lite0 features;
# `--scale` multiplies the data sizes.
SMALL = {
    "image_size": "128x96",
    "scalenet_trajectories": 120,
    "policy_trajectories": 120,
    "per_scene": 2,
    "bench_trajectories": 8,
    "bench_per_scene": 1,
    "bench_max_geodesic_m": 9.0,
    "seeds": 2,
    "guided_seeds": 1,  # NaviDiffusor and MetricNav sample K trajectories a step: the demo's costliest stage
    "max_steps": None,
    "metricnav_samples": 8,
    # lockstep groups of (episode, seed) units (`eval sim --batch-runs`): each closed-loop step is one network
    # call over a group's runs x conditions, and a bigger call costs less per row (the sampling U-Net at 32 rows
    # takes 0.8 ms a row, at 128 rows 0.4). A profile's constant, never the worker count, so the results do
    # not depend on --workers
    "batch_runs": 8,
    # each evaluation runs as this many slices of the benchmark episodes (`eval sim --num-shards`), one process of
    # one worker each, queued with the reports at most --workers at a time: a slice that ends early frees its core
    # for the next evaluation's, where two workers of one evaluation would wait for its slower group. A profile's
    # constant, so the lockstep groups (one a slice) and the results do not depend on --workers
    "eval_slices": 2,
    # the closed loop keeps improving with training long after the held-out action loss stops falling (about 8
    # epochs): on 8 unseen episodes x 2 seeds, NoMaD's mean goal fraction 0.15 at 8 epochs, 0.18 at 16, 0.24 at 32
    # (docs/experiments.md)
    "nomad_epochs": 12,
    "nomad_warmup_epochs": 1.0,  # the recipe's
    # MetricNet's held-out quality is the same after 1 epoch as after 3 (0.659 vs 0.662 of the mean-phi baseline on
    # 30 unseen scenes; the closed-loop harness 0.95 vs 0.92): the 2 epochs' core time goes to the policies
    "scalenet_epochs": 1,
    "scalenet_strides": "1-5",
}
# The default: 2x SMALL's MetricNet data and 4x its policy data (the scenes are what the models generalise from:
# each doubling of MetricNet's scenes takes about 0.05 off its held-out ratio, docs/cpu-recipes.md), 16 benchmark
# episodes x 3 seeds = 48 runs a cell, guided columns included (at 16 runs a cell the paper's ordering is within
# the noise). The policies take as many optimiser steps as SMALL's 12 epochs (3 epochs of 4x the data), MetricNet
# one epoch. About 15 minutes on 2 quiet cores (docs/results.md has the measured time per stage).
PROFILE = dict(SMALL, scalenet_trajectories=240, policy_trajectories=480, bench_trajectories=16, seeds=3,
               guided_seeds=3, nomad_epochs=3, nomad_warmup_epochs=0.25, batch_runs=24)
# `metricnet-data demo --profile full`: the default's data trained longer (10 policy epochs, 4 MetricNet epochs) and
# benchmark episodes up to 20 m (about 75 minutes on 2 cores, docs/results.md).
FULL = dict(PROFILE, bench_max_geodesic_m=20.0, nomad_epochs=10, nomad_warmup_epochs=1.0, scalenet_epochs=4)
# A minute-long run of the same stages (tests/test_demo.py, `metricnet-data demo --quick`).
QUICK = dict(SMALL, image_size="64x48", scalenet_trajectories=4, policy_trajectories=4, per_scene=2,
             bench_trajectories=2, bench_per_scene=1, seeds=1, guided_seeds=1, max_steps=15, metricnav_samples=4,
             nomad_epochs=1, scalenet_epochs=1, eval_slices=1)
PROFILES = {"default": PROFILE, "small": SMALL, "full": FULL, "quick": QUICK}

# What a demo run shows and what it does not (the README's "Limitations" says the same).
SHOWS = ("This run exercises every stage (synthetic data, feature caches, MetricNet, NoMaD and FlowNav training, "
         "closed-loop evaluation, reports) on a CPU without a download.")
DOES_NOT_SHOW = ("It is not a reproduction of the paper's numbers: CPU recipes trained for minutes on procedural "
                 "scenes give a MetricNet whose scale works (the oracle harness) and policies that rarely reach a "
                 "goal, and at 48 runs a cell a paired difference's standard error is about 0.03-0.05; see the "
                 "README's Limitations.")


@dataclass
class Stage:
    name: str
    args: list[str]
    done_when: Path | None = None
    seconds: float = 0.0
    status: str = "pending"
    outputs: list[Path] = field(default_factory=list)
    # consecutive stages of one group run at the same time, each on one thread (the three trainings: one core
    # each beats three processes fighting over every core, and the demo's wall time is the longest of them)
    group: str | None = None
    # at most this many stages of the group at once, started in plan order as others end (None: all at once)
    slots: int | None = None


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "metricnet_data.cli.main", *map(str, args)]


def plan(out: Path, workers: int, scale: float = 1.0, quick: bool = False, profile: str = "default") -> list[Stage]:
    p = dict(PROFILES["quick" if quick else profile])
    n = lambda k: max(2, int(round(p[k] * scale)))  # noqa: E731
    d, r, e, rep = out / "data", out / "runs", out / "eval", out / "reports"
    synth = ["synth", "--scenes", "procedural", "--image-size", p["image_size"], "--workers", workers]
    steps = ["--max-steps", p["max_steps"]] if p["max_steps"] else []
    ev = ["--seeds", p["seeds"], *steps, "--batch-runs", p["batch_runs"]]
    ev_guided = ["--seeds", p["guided_seeds"], *steps, "--batch-runs", p["batch_runs"]]
    slices = int(p["eval_slices"])
    slots = max(1, int(workers))

    def folders(name: str) -> list[str]:
        """An evaluation's output folders under eval/, one a slice."""
        return [f"{name}-{i}" for i in range(slices)] if slices > 1 else [name]

    def sliced(name: str, args: list, folder: str) -> list[Stage]:
        """An evaluation as ``slices`` slices of the episodes, each one process of one worker in the queue."""
        return [Stage(name + (f", slice {i + 1} of {slices}" if slices > 1 else ""),
                      args + ["--workers", 1, *(["--num-shards", slices, "--shard-index", i] if slices > 1 else []),
                              "--out", e / sub], e / sub / "DONE", group="queue", slots=slots)
                for i, sub in enumerate(folders(folder))]

    parts = [sub for f in ("oracle", "policies", "guided") for sub in folders(f)]
    sc = f"scalenet:{r / 'scalenet'}"
    train = lambda kind, epochs: ["train", kind, "--config", f"{kind}-cpu", "--set", f"train.epochs={epochs}"]  # noqa: E731
    # the policies' warm-up in epochs: with 4x the data a quarter epoch is the same number of steps as SMALL's one
    warmup = ["--set", f"train.warmup_epochs={p['nomad_warmup_epochs']:g}"]
    return [
        Stage("synth MetricNet data (0.10 m spacing)",
              synth + ["--purpose", "scalenet", "--trajectories", n("scalenet_trajectories"), "--per-scene", p["per_scene"],
                       # strides 1-5 (phi 0.1-0.5 m): the range the benchmark runs at (0.25 m between waypoints);
                       # with the paper's 1-10 the scale of ambiguous views regresses to ~0.5 m (docs/experiments.md)
                       "--set", f"labels.strides={p['scalenet_strides']}",
                       "--seed", 0, "--out", d / "sim-scalenet"], d / "sim-scalenet" / "manifest.json"),
        Stage("synth policy data (0.25 m spacing)",
              synth + ["--purpose", "policy", "--trajectories", n("policy_trajectories"), "--per-scene", p["per_scene"],
                       "--seed", 1, "--out", d / "sim-policy"], d / "sim-policy" / "manifest.json"),
        Stage("synth benchmark episodes (unseen scenes: another seed)",
              synth + ["--purpose", "benchmark", "--trajectories", n("bench_trajectories"), "--per-scene", p["bench_per_scene"],
                       "--set", f"nav.max_geodesic_m={p['bench_max_geodesic_m']}",
                       "--seed", 2, "--out", d / "sim-bench"], d / "sim-bench" / "manifest.json"),
        Stage("cache frozen EfficientNet-Lite0 features for MetricNet (each frame encoded once)",
              ["features", d / "sim-scalenet", "--workers", workers], None),
        Stage("cache the policies' stride-16 Lite0 features",
              ["features", d / "sim-policy", "--layer", "stride16", "--workers", workers], None),
        Stage("train MetricNet (CPU recipe, Lite0 features)",
              train("scalenet", p["scalenet_epochs"]) + ["--data", d / "sim-scalenet", "--out", r / "scalenet"],
              r / "scalenet" / "DONE", group="train"),
        Stage("train NoMaD (CPU recipe, Lite0 features)",
              train("nomad", p["nomad_epochs"]) + warmup + ["--data", d / "sim-policy", "--out", r / "nomad"], r / "nomad" / "DONE",
              group="train"),
        Stage("train FlowNav (CPU recipe, Lite0 features)",
              train("flownav", p["nomad_epochs"]) + warmup + ["--data", d / "sim-policy", "--out", r / "flownav"],
              r / "flownav" / "DONE", group="train"),
        # the queue: the costliest evaluation first, so the cheap ones and the reports fill the cores at the end
        *sliced("eval: NaviDiffusor and MetricNav (NoMaD + guidance; simulator depth, no depth weights here)",
                ["eval", "sim", "--episodes", d / "sim-bench", "--policy", r / "nomad", "--scale", sc,
                 "--guidance", "navidiffusor", "--guidance", "metricnav", "--control", "velocity", "--control",
                 "position", "--depth-source", "sim", "--samples", p["metricnav_samples"], *ev_guided], "guided"),
        *sliced("eval: NoMaD and FlowNav, constant vs MetricNet scale, velocity vs position control",
                ["eval", "sim", "--episodes", d / "sim-bench", "--policy", r / "nomad", "--policy", r / "flownav",
                 "--scale", "constant", "--scale", sc, "--control", "velocity", "--control", "position", *ev],
                "policies"),
        *sliced("eval: oracle policy with oracle / constant / MetricNet scale (the harness, and the scale alone)",
                ["eval", "sim", "--episodes", d / "sim-bench", "--policy", "oracle", "--scale", "oracle",
                 "--scale", "constant", "--scale", sc, "--control", "position", "--control", "velocity", *ev],
                "oracle"),
        *[Stage(name, args, None, group="queue", slots=slots) for name, args in [
            # nothing waits for it: the integrity check fills a core at the end
            ("verify the datasets", ["verify", d / "sim-scalenet"]),
            ("report: MetricNet dataset", ["report", d / "sim-scalenet", "--out", rep / "dataset-scalenet"]),
            ("report: benchmark episodes", ["report", d / "sim-bench", "--out", rep / "dataset-bench"]),
            ("report: MetricNet run", ["report", r / "scalenet", "--out", rep / "run-scalenet"]),
            ("report: NoMaD run", ["report", r / "nomad", "--out", rep / "run-nomad"]),
            ("report: FlowNav run", ["report", r / "flownav", "--out", rep / "run-flownav"])]],
        Stage("combine the evaluations into the paper's table",
              ["eval", "combine", *[e / f for f in parts], "--out", e / "all"], None),
    ]


def run_demo(out: str | Path = "demo-out", workers: int = 2, fresh: bool = False, scale: float = 1.0,
             quick: bool = False, profile: str = "default") -> int:
    if profile not in PROFILES:
        raise ValueError(f"unknown demo profile {profile!r}; choose one of {', '.join(PROFILES)}")
    out = Path(out)
    if fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = plan(out, workers, scale, quick, profile)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.setdefault("METRICNET_PROGRESS", "1")
    t_all = time.perf_counter()
    i = 0
    while i < len(stages):
        batch = [stages[i]]
        while stages[i].group and i + len(batch) < len(stages) and stages[i + len(batch)].group == stages[i].group:
            batch.append(stages[i + len(batch)])
        run = []
        for k, st in enumerate(batch, i + 1):
            console.rule(f"[bold]{k}/{len(stages)} {st.name}")
            if st.done_when is not None and st.done_when.exists():
                st.status = "reused"
                console.print(f"already done ({st.done_when}); skipping", highlight=False)
                continue
            if st.args[0] == "train" and "--resume" not in st.args:
                folder = Path(st.args[st.args.index("--out") + 1])
                if (folder / "last").exists():  # an interrupted training: continue from its last checkpoint
                    st.args = st.args + ["--resume"]
            console.print(f"$ {_shown(st)}", highlight=False, soft_wrap=True)
            run.append(st)
        i += len(batch)
        if not run:
            continue
        rc = _run_stages(run, env)
        if rc:
            _write_index(out, stages, time.perf_counter() - t_all)
            return rc
    total = time.perf_counter() - t_all
    page = _write_index(out, stages, total)
    console.rule("[bold green]demo finished")
    console.print(f"{total / 60:.1f} min in all. Start here: {page}", highlight=False)
    for label, path in _where(out):
        console.print(f"  {label:<34} {path}", highlight=False)
    console.print(f"{SHOWS} {DOES_NOT_SHOW}", highlight=False)
    return 0


def _shown(st: Stage) -> str:
    return "metricnet-data " + " ".join(shlex.quote(str(a)) for a in st.args)


def _finish(st: Stage, rc: int) -> int:
    if rc not in (0, 3):
        st.status = f"failed (exit {rc})"
        console.print(f"[red]stage failed with exit status {rc}[/red]: {_shown(st)}", highlight=False)
        return rc
    st.status = "ok" if rc == 0 else "ok (some sources rejected)"
    if st.args[0] == "train" or st.args[:2] == ["eval", "sim"]:
        # the resume marker, written once the command has written everything (an interrupted one leaves none)
        (Path(st.args[st.args.index("--out") + 1]) / "DONE").write_text("finished\n")
    return 0


def _run_stages(run: list[Stage], env: dict) -> int:
    """Run one stage, or a group (one thread each, their output to a log beside the run; at most the group's
    ``slots`` at once, started in order as others end); the first failure's exit status, else 0. After a failure
    no further stage of the group starts: a rerun resumes from what finished."""
    if len(run) == 1 and run[0].group is None:
        st = run[0]
        t0 = time.perf_counter()
        rc = subprocess.run(_cli(*st.args), env=env).returncode
        st.seconds = time.perf_counter() - t0
        return _finish(st, rc)
    one = {**env, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "METRICNET_PROGRESS": "0"}
    slots = run[0].slots or len(run)
    pending, live, first = list(run), [], 0

    def start(st: Stage):
        out = Path(st.args[st.args.index("--out") + 1]) if "--out" in st.args else None
        log_path = (out.parent / f"{out.name}.log") if out is not None else None
        if log_path is not None:
            log_path.parent.mkdir(parents=True, exist_ok=True)
        fh = open(log_path, "w") if log_path is not None else None
        console.print(f"started: {st.name}" + (f" (log: {log_path})" if log_path else ""), highlight=False)
        live.append((st, subprocess.Popen(_cli(*st.args), env=one, stdout=fh, stderr=subprocess.STDOUT), fh,
                     time.perf_counter(), log_path))

    try:
        while live or (pending and not first):
            while pending and not first and len(live) < slots:
                start(pending.pop(0))
            ended = [x for x in live if x[1].poll() is not None]
            if not ended:
                time.sleep(0.05)
                continue
            for item in ended:
                live.remove(item)
                st, proc, fh, t0, log_path = item
                rc = proc.returncode
                st.seconds = time.perf_counter() - t0
                if fh is not None:
                    fh.close()
                if rc not in (0, 3) and log_path is not None:
                    tail = log_path.read_text(errors="replace").splitlines()[-15:]
                    console.print("\n".join(tail), highlight=False, markup=False)
                status = _finish(st, rc)  # every stage's own status, also after another failed
                first = first or status
                if not status:
                    console.print(f"finished in {st.seconds:.0f} s: {st.name}", highlight=False)
    finally:  # interrupted (Ctrl-C, a signal): no stage of the group outlives the demo
        for st, proc, fh, _, _ in live:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            if fh is not None:
                fh.close()
    return first


def _where(out: Path) -> list[tuple[str, Path]]:
    return [
        ("datasets (format v1)", out / "data"),
        ("training runs (checkpoints, logs)", out / "runs"),
        ("evaluation (CSV/JSON, table, plots)", out / "eval" / "all"),
        ("reports (HTML)", out / "reports"),
    ]


def _write_index(out: Path, stages: list[Stage], total: float) -> Path:
    rows = "".join(
        f"<tr><td>{html.escape(s.name)}</td><td>{html.escape(s.status)}</td><td>{s.seconds:.0f} s</td></tr>" for s in stages
    )
    table = ""
    tpath = out / "eval" / "all" / "table.html"
    if tpath.exists():  # the evaluation's own tables, and its box plot, on the summary page
        tables = re.findall(r"<table.*?</table>", tpath.read_text(), flags=re.S)
        box = out / "eval" / "all" / "boxplot_navigation.png"
        table = ("<h2>Closed-loop results (fraction of the topomap reached)</h2>" + "".join(tables)
                 + (f"<p><img src='eval/all/{box.name}' style='max-width:100%'></p>" if box.exists() else ""))
    links = []
    for rel in ["eval/all/index.html", "reports/dataset-scalenet/index.html", "reports/dataset-bench/index.html",
                "reports/run-scalenet/index.html", "reports/run-nomad/index.html", "reports/run-flownav/index.html"]:
        if (out / rel).exists():
            links.append(f'<li><a href="{rel}">{rel}</a></li>')
    from .report.html import CSS

    page = out / "index.html"
    page.write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>metricnet-data demo</title>"
        f"<style>{CSS}</style></head><body><h1>metricnet-data demo</h1>"
        f"<p>{html.escape(SHOWS)} {html.escape(DOES_NOT_SHOW)}</p>"
        f"<p>Total {total / 60:.1f} min. The trainings run side by side, and the evaluation slices, verify and the "
        "reports in a queue, as many at once as there are workers: their times overlap.</p>"
        f"<table><tr><th>stage</th><th>status</th><th>time</th></tr>{rows}</table>"
        f"{table}<h2>Reports</h2><ul>{''.join(links)}</ul></body></html>"
    )
    (out / "demo.json").write_text(json.dumps([{"stage": s.name, "status": s.status, "seconds": round(s.seconds, 1),
                                                 "command": "metricnet-data " + " ".join(map(str, s.args))} for s in stages],
                                               indent=1))
    return page
