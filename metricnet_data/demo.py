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

# Sizes chosen so the demo finishes in about 15 minutes on 2 cores; `--scale` multiplies the data sizes.
PROFILE = {
    "image_size": "128x96",
    "scalenet_trajectories": 24,
    "policy_trajectories": 24,
    "per_scene": 4,
    "bench_trajectories": 4,
    "bench_per_scene": 2,
    "seeds": 2,
    "max_steps": 120,
    "metricnav_samples": 8,
    "nomad_epochs": 12,
    "scalenet_epochs": 6,
}
# A minute-long run of the same stages (tests/test_demo.py, `metricnet-data demo --quick`).
QUICK = dict(PROFILE, image_size="64x48", scalenet_trajectories=4, policy_trajectories=4, per_scene=2,
             bench_trajectories=2, bench_per_scene=1, seeds=1, max_steps=15, metricnav_samples=4, nomad_epochs=1,
             scalenet_epochs=1)


@dataclass
class Stage:
    name: str
    args: list[str]
    done_when: Path | None = None
    seconds: float = 0.0
    status: str = "pending"
    outputs: list[Path] = field(default_factory=list)


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "metricnet_data.cli.main", *map(str, args)]


def plan(out: Path, workers: int, scale: float = 1.0, quick: bool = False) -> list[Stage]:
    p = dict(QUICK if quick else PROFILE)
    n = lambda k: max(2, int(round(p[k] * scale)))  # noqa: E731
    d, r, e, rep = out / "data", out / "runs", out / "eval", out / "reports"
    synth = ["synth", "--scenes", "procedural", "--image-size", p["image_size"], "--workers", workers]
    return [
        Stage("synth MetricNet data (0.10 m spacing)",
              synth + ["--purpose", "scalenet", "--trajectories", n("scalenet_trajectories"), "--per-scene", p["per_scene"],
                       "--seed", 0, "--out", d / "sim-scalenet"], d / "sim-scalenet" / "manifest.json"),
        Stage("synth policy data (0.25 m spacing)",
              synth + ["--purpose", "policy", "--trajectories", n("policy_trajectories"), "--per-scene", p["per_scene"],
                       "--seed", 1, "--out", d / "sim-policy"], d / "sim-policy" / "manifest.json"),
        Stage("synth benchmark episodes",
              synth + ["--purpose", "benchmark", "--trajectories", n("bench_trajectories"), "--per-scene", p["bench_per_scene"],
                       "--seed", 2, "--out", d / "sim-bench"], d / "sim-bench" / "manifest.json"),
        Stage("verify the datasets", ["verify", d / "sim-scalenet"], None),
        Stage("train MetricNet (CPU recipe)",
              ["train", "scalenet", "--config", "scalenet-cpu", "--set", f"train.epochs={p['scalenet_epochs']}",
               "--data", d / "sim-scalenet", "--out", r / "scalenet"],
              r / "scalenet" / "DONE"),
        Stage("train NoMaD (CPU recipe)",
              ["train", "nomad", "--config", "nomad-cpu", "--set", f"train.epochs={p['nomad_epochs']}",
               "--data", d / "sim-policy", "--out", r / "nomad"],
              r / "nomad" / "DONE"),
        Stage("eval: oracle policy with oracle / constant / MetricNet scale (the harness, and the scale alone)",
              ["eval", "sim", "--episodes", d / "sim-bench", "--policy", "oracle", "--scale", "oracle",
               "--scale", "constant", "--scale", f"scalenet:{r / 'scalenet'}",
               "--control", "position", "--control", "velocity", "--seeds", p["seeds"], "--max-steps", p["max_steps"],
               "--workers", workers, "--out", e / "oracle"], e / "oracle" / "results.csv"),
        Stage("eval: NoMaD, constant vs MetricNet vs oracle scale, velocity vs position control",
              ["eval", "sim", "--episodes", d / "sim-bench", "--policy", r / "nomad", "--scale", "constant",
               "--scale", f"scalenet:{r / 'scalenet'}", "--scale", "oracle", "--control", "velocity", "--control", "position",
               "--seeds", p["seeds"], "--max-steps", p["max_steps"], "--workers", workers, "--out", e / "nomad"],
              e / "nomad" / "results.csv"),
        Stage("eval: MetricNav (NoMaD + MetricNet + guidance, simulator depth)",
              ["eval", "sim", "--episodes", d / "sim-bench", "--policy", r / "nomad", "--scale", f"scalenet:{r / 'scalenet'}",
               "--control", "position", "--guidance", "metricnav", "--depth-source", "sim", "--samples", p["metricnav_samples"],
               "--seeds", p["seeds"], "--max-steps", p["max_steps"], "--workers", workers, "--out", e / "metricnav"],
              e / "metricnav" / "results.csv"),
        Stage("combine the evaluations into the paper's table",
              ["eval", "combine", e / "oracle", e / "nomad", e / "metricnav", "--out", e / "all"], None),
        Stage("report: MetricNet dataset", ["report", d / "sim-scalenet", "--out", rep / "dataset-scalenet"], None),
        Stage("report: benchmark episodes", ["report", d / "sim-bench", "--out", rep / "dataset-bench"], None),
        Stage("report: MetricNet run", ["report", r / "scalenet", "--out", rep / "run-scalenet"], None),
        Stage("report: NoMaD run", ["report", r / "nomad", "--out", rep / "run-nomad"], None),
    ]


def run_demo(out: str | Path = "demo-out", workers: int = 2, fresh: bool = False, scale: float = 1.0,
             quick: bool = False) -> int:
    out = Path(out)
    if fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    stages = plan(out, workers, scale, quick)
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.setdefault("METRICNET_PROGRESS", "1")
    t_all = time.perf_counter()
    for i, st in enumerate(stages, 1):
        cmd = _cli(*st.args)
        shown = "metricnet-data " + " ".join(shlex.quote(str(a)) for a in st.args)
        console.rule(f"[bold]{i}/{len(stages)} {st.name}")
        if st.done_when is not None and st.done_when.exists():
            st.status = "reused"
            console.print(f"already done ({st.done_when}); skipping", highlight=False)
            continue
        console.print(f"$ {shown}", highlight=False, soft_wrap=True)
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, env=env).returncode
        st.seconds = time.perf_counter() - t0
        if rc not in (0, 3):
            st.status = f"failed (exit {rc})"
            console.print(f"[red]stage failed with exit status {rc}[/red]: {shown}", highlight=False)
            _write_index(out, stages, time.perf_counter() - t_all)
            return rc
        st.status = "ok" if rc == 0 else "ok (some sources rejected)"
        if st.args[0] == "train":
            (Path(st.args[st.args.index("--out") + 1]) / "DONE").write_text("finished\n")
    total = time.perf_counter() - t_all
    page = _write_index(out, stages, total)
    console.rule("[bold green]demo finished")
    console.print(f"{total / 60:.1f} min in all. Start here: {page}", highlight=False)
    for label, path in _where(out):
        console.print(f"  {label:<34} {path}", highlight=False)
    return 0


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
                "reports/run-scalenet/index.html", "reports/run-nomad/index.html"]:
        if (out / rel).exists():
            links.append(f'<li><a href="{rel}">{rel}</a></li>')
    page = out / "index.html"
    page.write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>metricnet-data demo</title>"
        "<style>body{font-family:system-ui,sans-serif;max-width:1000px;margin:2em auto}td,th{border:1px solid #ccc;"
        "padding:4px 8px}table{border-collapse:collapse}</style></head><body><h1>metricnet-data demo</h1>"
        f"<p>Total {total / 60:.1f} min.</p><table><tr><th>stage</th><th>status</th><th>time</th></tr>{rows}</table>"
        f"{table}<h2>Reports</h2><ul>{''.join(links)}</ul></body></html>"
    )
    (out / "demo.json").write_text(json.dumps([{"stage": s.name, "status": s.status, "seconds": round(s.seconds, 1),
                                                 "command": "metricnet-data " + " ".join(map(str, s.args))} for s in stages],
                                               indent=1))
    return page
