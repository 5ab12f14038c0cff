"""Ray against the process pool, for synth and eval sim, in one run; and paper-sized projections.

Both executors get the same 2 workers on this machine: ``--workers 2`` (process pool) and a local Ray runtime
with 2 CPUs (one task per scene / per episode x seed). It prints wall-clock seconds, the Ray / pool ratio, the
per-unit costs it measured (CPU-seconds per synthesised frame, per closed-loop run), and from them the time of
the paper-sized jobs on N machines:

* synth: 16 000 trajectories, about 2 M frames at 224 x 224 (``--paper-frames``);
* the benchmark: 400 episodes x 5 seeds = 2 000 runs per condition (``--paper-runs``).

    python benchmarks/scaleout.py [--trajectories 8] [--size 96] [--episodes 4] [--seeds 2] [--cores 32]

It prints numbers; it asserts nothing. The machine may be shared: compare the two executors within one run.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


def synth_pair(work: Path, trajectories: int, size: int):
    from metricnet_data.sim.synth import synthesize

    kw = dict(trajectories=trajectories, per_scene=1, purpose="scalenet", image_size=(size, size), seed=1)
    pool, t_pool = _timed(lambda: synthesize(work / "pool", workers=2, **kw))
    ray_, t_ray = _timed(lambda: synthesize(work / "ray", executor="ray", **kw))
    same = all((work / "pool" / "shards" / p.name).read_bytes() == p.read_bytes()
               for p in (work / "ray" / "shards").glob("*.h5"))
    frames = pool.manifest["totals"]["frames"]
    return t_pool, t_ray, frames, same


def eval_pair(work: Path, episodes: int, seeds: int, size: int):
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app
    from metricnet_data.evaluation.conditions import Condition, LoopConfig
    from metricnet_data.evaluation.runner import run_benchmark

    bench = work / "bench"
    r = CliRunner().invoke(app, ["synth", "--scenes", "procedural", "--purpose", "benchmark", "--trajectories",
                                 str(episodes), "--per-scene", "1", "--image-size", f"{size}x{size}", "--out",
                                 str(bench)])
    assert r.exit_code == 0, r.output
    from metricnet_data.evaluation.episodes import load_episodes

    ids = [e.episode_id for e in load_episodes(bench)]
    conds = [Condition("oracle", "constant", "position"), Condition("oracle", "oracle", "velocity")]
    cfg = LoopConfig(max_steps=200)
    pool, t_pool = _timed(lambda: run_benchmark(bench, ids, list(range(seeds)), conds, cfg, workers=2,
                                                render_size=size))
    failed: list = []
    ray_, t_ray = _timed(lambda: run_benchmark(bench, ids, list(range(seeds)), conds, cfg, render_size=size,
                                               executor="ray", failed=failed))
    same = [(r.episode_id, r.seed, r.steps, r.fraction) for r in pool] == \
           [(r.episode_id, r.seed, r.steps, r.fraction) for r in ray_]
    steps = sum(r.steps for r in pool)
    return t_pool, t_ray, len(pool), steps, same and not failed


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trajectories", type=int, default=8)
    ap.add_argument("--size", type=int, default=224, help="synth image size (the paper's 224)")
    ap.add_argument("--eval-size", type=int, default=96, help="eval sim --render-size (its default 96)")
    ap.add_argument("--policy-steps-per-s", type=float, default=24.0,
                    help="closed-loop steps/s per core of a network policy (benchmarks/eval.py) for the projection")
    ap.add_argument("--episodes", type=int, default=4)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--cores", type=int, default=32, help="cores per machine in the projection")
    ap.add_argument("--paper-frames", type=float, default=2.0e6)
    ap.add_argument("--paper-runs", type=float, default=2000)
    ap.add_argument("--workdir", type=Path, default=None)
    a = ap.parse_args()
    import ray

    work = Path(a.workdir or tempfile.mkdtemp(prefix="scaleout-"))
    os.environ.setdefault("PYTHONPATH", str(Path(__file__).resolve().parents[1]))
    t0 = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    t_start = time.perf_counter() - t0
    try:
        sp, sr, frames, s_same = synth_pair(work, a.trajectories, a.size)
        ep, er, runs, steps, e_same = eval_pair(work, a.episodes, a.seeds, a.eval_size)
    finally:
        ray.shutdown()
        if a.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    print(f"local Ray runtime start: {t_start:.1f} s (once per command, not counted below)")
    print(f"synth {a.trajectories} trajectories ({frames} frames, {a.size}x{a.size}): pool(2) {sp:.1f} s, "
          f"Ray(2) {sr:.1f} s, Ray/pool {sr / sp:.2f}, same bytes: {s_same}")
    print(f"eval {runs} runs ({steps} steps): pool(2) {ep:.1f} s, Ray(2) {er:.1f} s, Ray/pool {er / ep:.2f}, "
          f"same results: {e_same}")
    # per-unit costs in core-seconds (2 workers busy for the pool's wall time)
    frame_cost = 2 * sp / frames
    step_cost = 2 * ep / steps
    print(f"measured: {frame_cost * 1000:.1f} core-ms per synthesised frame at {a.size}x{a.size} (planning, "
          f"rendering, JPEG, depth, shards); {step_cost * 1000:.2f} core-ms per closed-loop step with the oracle "
          f"policy at {a.eval_size} px ({steps / runs:.0f} steps per run)")
    pol_cost = step_cost + 1.0 / a.policy_steps_per_s
    print(f"projection, {a.cores} cores per machine; the benchmark at the 500-step cap (an upper bound), oracle "
          f"policy / a network policy at {a.policy_steps_per_s:g} steps/s per core:")
    print("| machines | synth 16 k trajectories (2 M frames) | 2 k runs, oracle | 2 k runs, network policy |")
    print("|---|---|---|---|")
    for n in (1, 4, 16, 64):
        cores = n * a.cores
        ts = a.paper_frames * frame_cost / cores
        to = a.paper_runs * 500 * step_cost / cores
        tp = a.paper_runs * 500 * pol_cost / cores
        print(f"| {n} | {ts / 3600:.2f} h | {to / 60:.1f} min | {tp / 60:.1f} min |")

if __name__ == "__main__":
    main()
