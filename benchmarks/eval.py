"""Closed-loop throughput of ``eval sim``: steps per second per worker, and where the time goes.

Builds a small procedural benchmark with ``synth --purpose benchmark`` (96x96 double-sphere frames), writes
randomly initialised run folders from the CPU recipes (``train/*-cpu.yaml``: the "small policies"), and runs,
on the same episodes and seeds:

- the harness alone: oracle policy + oracle scale, position and velocity control;
- a small NoMaD (8 samples, executes the first) + constant scale, velocity control;
- a small NoMaD + small MetricNet, position control;
- MetricNav (K = 40 samples twice, sim depth, cost map, guidance) with the small NoMaD + MetricNet;
- the NoMaD condition again with 2 worker processes (aggregate steps/s);
- the NoMaD condition again with the eager U-Net (``METRICNET_TRACE=0``, the naive way): the traced one's ratio;
- lockstep (``LoopConfig.batch_runs``): plain NoMaD and MetricNav K = 40 again, on ``--lockstep-episodes``
  episodes x ``--lockstep-seeds`` seeds, batch 1 and in lockstep (all those runs one group), their ratio, and how
  far apart the two modes' final positions are (the batched matmuls' rounding);
- the lockstep rows again with MetricNet per run (each run's ``predict`` at its own batch, the naive way),
  interleaved with the batched prediction (one ``predict_batch`` over the group) ``--repeats`` times (best of
  each): the batched prediction's ratio and how far apart the final positions are; the same for the harness
  (oracle policy + MetricNet, position control) in lockstep;
- the lockstep rows again with the plain U-Net (``METRICNET_FAST_UNET=0``: traced per batch size, no sampling
  form), interleaved with the sampling form ``--repeats`` times (best of each): the sampling form's ratio and how
  far apart the final positions are;
- the per-step encoding of a lockstep group on its own (``--encoding-runs`` runs, 128x96 frames): two policies
  sharing the stride-16 encoder (each run's 4 context frames, one new a step, and its goal) and MetricNet's trunk
  on every run's current frame, shared (one memo for both policies, frames keyed once per array, the trunk
  continued from the policies' stride-16 maps) against each call encoding its distinct frames afresh with the
  trunk from pixels (the naive way), interleaved ``--repeats`` times: ms per step, frames encoded, the ratio and
  whether the features are the same bits;
- MetricNav K = 40 and NaviDiffusor in lockstep with every run's guidance called on its own (one autograd graph a
  run and denoising step, the naive way), interleaved with the batched guidance (``guide_batch``: one graph a
  step over the runs) ``--repeats`` times (best of each): the batched guidance's ratio and how far apart the
  final positions are (the same bits: 0 m).

Prints steps/s (one core per worker: torch threads = 1) and the share of rendering, planning (policy, scale,
MetricNav) and control (kinematics + collision checks). It prints numbers; it asserts nothing.

    python benchmarks/eval.py [--episodes 3 --steps 60 --lockstep-seeds 4 --workdir DIR --keep --only-guidance]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


class _PerRun:
    """A MetricNet handle with ``predict`` only: the closed loop then asks it run by run, at each run's own batch."""

    def __init__(self, handle):
        self.handle = handle

    def predict(self, frame, waypoints_norm):
        return self.handle.predict(frame, waypoints_norm)


def _one_by_one(make):
    """A guidance factory whose callbacks lack the batched form: the policy then calls them run by run, each its
    own autograd graph a denoising step (the naive way)."""

    def build(*args, **kw):
        guidance = make(*args, **kw)
        return lambda wp, step_index, num_steps: guidance(wp, step_index, num_steps)

    return build


def encoding_row(runs: int, steps: int, repeats: int) -> None:
    """The per-step encoding of a lockstep group, shared against afresh (see the module docstring)."""
    import torch

    from metricnet_data.models.encoders.frame_encoder import FrameEncoder
    from metricnet_data.models.io.handles import _FeatureFrames

    specs = [FrameEncoder("lite0", (128, 96), layer=layer).spec.to_dict() for layer in ("stride16", "trunk")]
    rng = np.random.default_rng(0)
    seq = [[rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for _ in range(steps)] for _ in range(runs)]
    goals = [[rng.integers(0, 256, (96, 128, 3), dtype=np.uint8) for _ in range(steps // 5 + 1)]
             for _ in range(runs)]
    halves = (range(0, runs // 2), range(runs // 2, runs))  # two policies of one feature spec (NoMaD, FlowNav)

    def one(shared: bool):
        count = {"whole": 0, "continued": 0}

        def counting(ff):
            for name in ("encode_rgbs", "encode_rgbs_float32"):
                orig = getattr(ff.encoder, name)

                def counted(frames, _orig=orig):
                    count["whole"] += len(frames)
                    return _orig(frames)

                setattr(ff.encoder, name, counted)
            for i, (src, cont) in enumerate(ff.sources):
                class Counted:
                    def run(self, maps, _cont=cont):
                        count["continued"] += len(maps)
                        return _cont.run(maps)

                ff.sources[i] = (src, Counted())
            return ff

        pol, met = _FeatureFrames(specs[0], "benchmark"), _FeatureFrames(specs[1], "benchmark")
        if shared:
            met.link(pol)
        counting(pol), counting(met)

        def fresh(ff):
            ff._memo.clear()  # the naive way: nothing kept from the calls before
            return ff

        feats = []
        t = time.perf_counter()
        for step in range(steps):
            for half in halves:
                ctx = [seq[r][max(0, step - k)] for r in half for k in (3, 2, 1, 0)] + [goals[r][step // 5]
                                                                                      for r in half]
                feats.append((pol if shared else fresh(pol)).features(ctx))
            feats.append((met if shared else fresh(met)).features([seq[r][step] for r in range(runs)]))
        return time.perf_counter() - t, count, feats

    best: dict = {}
    torch.set_num_threads(1)
    one(True)  # warm: the runtimes' sessions and the continuation check
    for _ in range(max(1, repeats)):
        for shared in (False, True):
            got = one(shared)
            if shared not in best or got[0] < best[shared][0]:
                best[shared] = got
    same = all(torch.equal(x, y) for a, b in zip(best[False][2], best[True][2]) for x, y in zip(a, b))
    (naive, nc, _), (fast, fc, _) = best[False], best[True]
    print(f"per-step encoding, {runs} runs x {steps} steps (2 policies on stride 16 + MetricNet's trunk), best of "
          f"{max(1, repeats)} interleaved: afresh {1e3 * naive / steps:.1f} ms/step ({nc['whole'] / steps:.1f} "
          f"frames/step), shared {1e3 * fast / steps:.1f} ms/step ({fc['whole'] / steps:.1f} frames/step whole + "
          f"{fc['continued'] / steps:.1f} trunks continued from stride 16): {naive / fast:.2f}x; the same "
          f"features bit for bit: {same}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=3)
    ap.add_argument("--steps", type=int, default=60, help="max steps per episode")
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--keep", action="store_true")
    ap.add_argument("--lockstep-seeds", type=int, default=4, help="seeds of the lockstep rows (x every episode)")
    ap.add_argument("--skip-base", action="store_true", help="only the lockstep rows")
    ap.add_argument("--repeats", type=int, default=2, help="sampling form vs plain U-Net: interleaved repeats")
    ap.add_argument("--only-guidance", action="store_true",
                    help="only the batched guidance vs run by run (MetricNav K = 40, NaviDiffusor; lockstep)")
    ap.add_argument("--encoding-runs", type=int, default=24, help="runs of the per-step encoding row")
    ap.add_argument("--only-encoding", action="store_true", help="only the per-step encoding row")
    a = ap.parse_args()
    encoding_row(a.encoding_runs, 20, a.repeats)
    if a.only_encoding:
        return

    import torch
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app
    from metricnet_data.evaluation.conditions import MODEL_CACHE, Condition, LoopConfig, make_scale
    from metricnet_data.evaluation import metricnav as mn
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.runner import run_benchmark
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # test support: untrained run folders
    from untrained_runs import make_untrained_run

    torch.set_num_threads(1)
    work = a.workdir or Path(tempfile.mkdtemp(prefix="eval-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    bench = work / "bench"
    if not (bench / "manifest.json").exists():
        r = CliRunner().invoke(app, ["synth", "--scenes", "procedural", "--purpose", "benchmark", "--trajectories",
                                     str(a.episodes), "--per-scene", "1", "--image-size", f"{a.size}x{a.size}",
                                     "--out", str(bench)])
        assert r.exit_code == 0, r.output
    nomad = work / "nomad"
    scalenet = work / "scalenet"
    if not (nomad / "last").exists():
        make_untrained_run("nomad", nomad)
    if not (scalenet / "last").exists():
        make_untrained_run("scalenet", scalenet)
    ids = [e.episode_id for e in load_episodes(bench)]
    make_scale(f"scalenet:{scalenet}", LoopConfig())  # loads the handle into this process's MODEL_CACHE
    size = a.size  # shorter side; the episode camera is square here
    print(f"benchmark: {len(ids)} episodes, {a.size}x{a.size} frames, max {a.steps} steps, 1 seed")
    cases = [
        ("harness: oracle/oracle/position", [Condition("oracle", "oracle", "position")], 1, {}),
        ("harness: oracle/constant/velocity", [Condition("oracle", "constant", "velocity")], 1, {}),
        ("small NoMaD/constant/velocity", [Condition(str(nomad), "constant", "velocity")], 1, {}),
        ("small NoMaD/MetricNet/position", [Condition(str(nomad), f"scalenet:{scalenet}", "position")], 1, {}),
        ("MetricNav K=40 (sim depth)", [Condition(str(nomad), f"scalenet:{scalenet}", "position", "metricnav",
                                                   depth="sim")],
         1, {}),
        ("small NoMaD/constant/velocity, 2 workers", [Condition(str(nomad), "constant", "velocity")], 2, {}),
        # the naive way: every denoising step through the eager U-Net (METRICNET_TRACE=0)
        ("small NoMaD/constant/velocity, eager U-Net", [Condition(str(nomad), "constant", "velocity")], 1,
         {"_eager": True}),
    ]
    print(f"{'condition':44s} {'steps':>6s} {'wall s':>7s} {'steps/s':>8s} {'per worker':>10s}  render/plan/control")
    per_worker, finals = {}, {}

    def row(name, conds, workers, kw, seeds=(0,)):
        kw = dict(kw)
        if kw.pop("_eager", False):
            os.environ["METRICNET_TRACE"] = "0"  # read at every call: the loaded models need no reload
        if kw.pop("_plain", False):
            os.environ["METRICNET_FAST_UNET"] = "0"  # the plain U-Net, traced per batch size
        per_run = kw.pop("_per_run", False)
        one_by_one = kw.pop("_one_by_one", False)
        made = (mn.make_guidance, mn.make_navidiffusor_guidance)
        if one_by_one:  # the closed loop looks the factories up at each plan
            mn.make_guidance, mn.make_navidiffusor_guidance = (_one_by_one(m) for m in made)
        key = ("scale", str(scalenet))
        batched = MODEL_CACHE[key]
        if per_run:  # the naive way: a handle without predict_batch, so every run calls predict on its own
            MODEL_CACHE[key] = _PerRun(batched)
        cfg = LoopConfig(max_steps=a.steps, **kw)
        t = time.perf_counter()
        res = run_benchmark(bench, ids, list(seeds), conds, cfg, workers=workers, render_size=size)
        wall = time.perf_counter() - t
        MODEL_CACHE[key] = batched
        mn.make_guidance, mn.make_navidiffusor_guidance = made
        os.environ.pop("METRICNET_TRACE", None)
        os.environ.pop("METRICNET_FAST_UNET", None)
        steps = sum(r.steps for r in res)
        busy = sum(r.seconds for r in res)
        tm = {k: sum(r.timings.get(k, 0.0) for r in res) for k in ("render", "plan", "control")}
        tot = max(sum(tm.values()), 1e-9)
        share = "/".join(f"{100 * v / tot:.0f}%" for v in tm.values())
        per_worker[name] = max(per_worker.get(name, 0.0), steps / max(busy, 1e-9))  # best of the repeats
        finals[name] = res
        print(f"{name:44s} {steps:6d} {wall:7.2f} {steps / wall:8.1f} {per_worker[name]:10.1f}  {share}", flush=True)

    if not (a.skip_base or a.only_guidance):
        for name, conds, workers, kw in cases:
            row(name, conds, workers, kw)
        fast = per_worker["small NoMaD/constant/velocity"]
        slow = per_worker["small NoMaD/constant/velocity, eager U-Net"]
        print(f"traced U-Net sampling vs eager (the same numbers): {fast / slow:.2f}x steps/s per worker (the traced "
              "run pays its one-off traces, about 0.5 s a batch size: below about 100 steps that cost dominates)")
    seeds = list(range(a.lockstep_seeds))
    g = len(ids) * len(seeds)
    print(f"lockstep: {len(ids)} episodes x {len(seeds)} seeds = {g} runs a condition, one group (batch_runs {g})")
    lock = [("small NoMaD/constant/velocity", [Condition(str(nomad), "constant", "velocity")]),
            ("MetricNav K=40 (sim depth)", [Condition(str(nomad), f"scalenet:{scalenet}", "position", "metricnav",
                                                      depth="sim")])]
    if not a.only_guidance:
        for name, conds in lock:
            row(f"{name}, batch 1", conds, 1, {}, seeds)
            row(f"{name}, lockstep", conds, 1, {"batch_runs": g}, seeds)

    def compare(name: str, base: str, new: str, what: str) -> None:
        """The ratio of two rows' steps/s per worker, and how far apart their runs ended."""
        one, many = finals[f"{name}, {base}"], finals[f"{name}, {new}"]
        gap = max(float(np.abs(x.path[-1][:2] - y.path[-1][:2]).max()) for x, y in zip(one, many))
        dscore = max(abs(x.fraction - y.fraction) for x, y in zip(one, many))
        same = sum(x.steps == y.steps and x.fraction == y.fraction for x, y in zip(one, many))
        print(f"{name}: {what} {per_worker[f'{name}, {new}'] / per_worker[f'{name}, {base}']:.2f}x steps/s per "
              f"worker; final positions at most {gap:.3g} m apart, scores at most {dscore:.3g} apart, "
              f"{same}/{len(one)} runs with the same steps and score")

    if not a.only_guidance:
        for name, _ in lock:
            compare(name, "batch 1", "lockstep", "lockstep over batch 1:")

    def interleaved(title: str, cases, base: str, base_opts: dict, what: str) -> None:
        """Each case in a variant and in plain lockstep, alternated ``--repeats`` times (best of each), compared."""
        print(f"{title}, lockstep, {a.repeats} interleaved repeats (best of each):")
        for _ in range(a.repeats):
            for name, conds in cases:
                row(f"{name}, lockstep, {base}", conds, 1, {"batch_runs": g, **base_opts}, seeds)
                row(f"{name}, lockstep", conds, 1, {"batch_runs": g}, seeds)
        for name, _ in cases:
            compare(name, f"lockstep, {base}", "lockstep", what)

    if not a.only_guidance:
        scaled = [lock[1], ("harness: oracle/MetricNet/position", [Condition("oracle", f"scalenet:{scalenet}",
                                                                             "position")])]
        interleaved("MetricNet batched over the group vs per run", scaled, "MetricNet per run", {"_per_run": True},
                    "batched MetricNet over MetricNet per run:")
        interleaved("sampling form vs plain U-Net", lock, "plain U-Net", {"_plain": True},
                    "sampling form over the plain U-Net:")
    guided = [lock[1], ("NaviDiffusor (sim depth)", [Condition(str(nomad), f"scalenet:{scalenet}", "position",
                                                               "navidiffusor", depth="sim")])]
    interleaved("guidance batched over the runs vs run by run", guided, "guidance run by run", {"_one_by_one": True},
                "batched guidance over guidance run by run:")
    print("steps/s = steps over wall time (includes worker start-up and episode set-up); per worker = steps over "
          "the time spent inside the loop")
    if not a.keep and a.workdir is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
