"""Roofline: every network stage's FLOPs, achieved GFLOP/s and fraction of this machine's own measured peak.

1. **Peak.** The GFLOP/s torch reaches on this CPU at each thread count the stages use (1: the feature cache and
   the closed loop, which run one thread per worker; all: training): a large fp32 matmul, a large dense 3x3
   conv2d, a bf16 matmul where the CPU has native bf16 (``avx512_bf16`` / ``amx_bf16`` in /proc/cpuinfo), and the
   memory bandwidth of a large tensor copy (bytes read + written).
2. **Stages**, on a dataset from the test fixture factory (128x96 JPEG frames) and randomly initialised CPU
   recipes (``train/*-cpu.yaml``; the arithmetic does not depend on the weights' values):

   - ``cache-trunk`` / ``cache-s16``: the feature-cache build, frozen Lite0 to its trunk (MetricNet) and to
     stride 16 (the policies), one frame at a time (item: a frame);
   - ``metricnet`` / ``nomad`` / ``flownav``: a training step of ``scalenet-cpu`` / ``nomad-cpu`` /
     ``flownav-cpu`` on cached features (item: a sample; the network is forward + backward);
   - ``loop-nomad`` / ``loop-flownav``: one closed-loop planning step of the policy (one new frame encoded, the
     context transformer, the recipe's denoising / Euler steps; 1 sample, the ``eval sim`` default);
   - ``loop-metricnav``: one MetricNav step (K = 40 samples drawn, MetricNet on all of them, K = 40 guided
     samples, MetricNet again; item: a step).

   For each: FLOPs per item (``torch.utils.flop_counter.FlopCounterMode``), the network alone's best time and
   GFLOP/s, the fraction of the peak at the stage's thread count, and from a real run of the stage (the cache
   build through ``build_cache``; training through the recipe's DataLoader with the optimizer, schedule and EMA;
   the closed loop through ``run_benchmark`` with rendering and control) the share of wall time that is not the
   network.
3. **Why**, for a stage under 30% of its peak: a histogram of FLOPs per op call, the arithmetic intensity
   (FLOPs / bytes the ops read and write, each op's inputs and outputs counted once: a lower bound on traffic)
   against the machine balance (peak / bandwidth), the share of op time in ops that count no FLOPs
   (elementwise, normalisation, copies), the time outside ops (Python and dispatch), and the top ops by self
   time from ``torch.profiler``.

``--variants`` also measures the training steps' samples/s with bf16 autocast (on native-bf16 CPUs), with
channels-last feature tensors, without the EMA update and with a foreach EMA update: the candidates for a faster
CPU step. Numbers only; it asserts nothing.

    python benchmarks/roofline.py [--quick] [--stages cache-trunk,cache-s16,metricnet,nomad,flownav,loop-nomad,
                                  loop-flownav,loop-metricnav] [--variants] [--reps 3] [--workdir DIR --keep]
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import shutil
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils import _pytree as pytree
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode, flop_registry

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

ALL_STAGES = ("cache-trunk", "cache-s16", "metricnet", "nomad", "flownav", "loop-nomad", "loop-flownav",
              "loop-metricnav")
TARGET = 0.30  # the goal for every network stage: this share of the measured peak


# ---------------------------------------------------------------------------------------------------------------
# measuring


def best_time(fn: Callable[[], object], reps: int, inner: int = 1) -> float:
    """The best of ``reps`` timings of ``inner`` calls of ``fn``, per call (seconds), after one warm-up call."""
    fn()
    best = math.inf
    for _ in range(reps):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - t) / inner)
    return best


@contextlib.contextmanager
def threads(n: int):
    old = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


@contextlib.contextmanager
def eager():
    """Counting sees the ops only in eager mode; the traced modules run the same kernels."""
    old = os.environ.get("METRICNET_TRACE")
    os.environ["METRICNET_TRACE"] = "0"
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("METRICNET_TRACE", None)
        else:
            os.environ["METRICNET_TRACE"] = old


def native_bf16() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


@dataclass
class Peak:
    threads: int
    gemm: float  # GFLOP/s, fp32
    conv: float
    gemm_bf16: float | None
    bandwidth: float  # GB/s, copy: read + write

    @property
    def flops(self) -> float:
        """The fp32 peak the stages are compared with: the better of GEMM and convolution."""
        return max(self.gemm, self.conv)

    @property
    def balance(self) -> float:
        """FLOPs per byte at which the roofline's memory slope meets the compute roof."""
        return self.flops / self.bandwidth


def measure_peak(n_threads: int, quick: bool, reps: int) -> Peak:
    with threads(n_threads):
        n = 1024 if quick else 2048
        a, b = torch.randn(n, n), torch.randn(n, n)
        gemm = 2 * n ** 3 / best_time(lambda: a @ b, reps) / 1e9
        bf = None
        if native_bf16():
            ab, bb = a.bfloat16(), b.bfloat16()
            bf = 2 * n ** 3 / best_time(lambda: ab @ bb, reps) / 1e9
        nb, c, hw = (2, 128, 28) if quick else (8, 128, 56)
        x = torch.randn(nb, c, hw, hw)
        conv = torch.nn.Conv2d(c, c, 3, padding=1, bias=False).eval()
        with torch.no_grad():
            t = best_time(lambda: conv(x), reps)
        conv_g = 2 * nb * c * hw * hw * c * 9 / t / 1e9
        m = (64 if quick else 256) * 2 ** 20 // 4  # float32 elements: far beyond the last-level cache
        src, dst = torch.randn(m), torch.empty(m)
        bw = 2 * m * 4 / best_time(lambda: dst.copy_(src), reps) / 1e9
    return Peak(n_threads, gemm, conv_g, bf, bw)


class OpRecorder(TorchDispatchMode):
    """Every aten op call: (name, FLOPs by torch's flop formulas, bytes of its tensor inputs and outputs).

    Views move no bytes and are left out; each distinct tensor is counted once per call."""

    def __init__(self):
        super().__init__()
        self.calls: list[tuple[str, int, int]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        packet = func._overloadpacket
        if getattr(func, "is_view", False):
            return out
        flops = 0
        if packet in flop_registry:
            flops = int(flop_registry[packet](*args, **kwargs, out_val=out))
        seen, nbytes = set(), 0
        for t in pytree.tree_leaves((args, kwargs, out)):
            if isinstance(t, torch.Tensor) and id(t) not in seen:
                seen.add(id(t))
                nbytes += t.numel() * t.element_size()
        self.calls.append((packet.__name__.split(".")[-1], flops, nbytes))
        return out


@dataclass
class Stage:
    name: str
    unit: str  # what one item is: frame, sample, step
    threads: int
    per_call: int  # items one call of ``net`` processes
    net: Callable[[], object]  # the network alone, one call
    real: Callable[[], tuple[int, float, dict]] | None = None  # a real run: (items, wall seconds, extra shares)
    note: str = ""
    extra: dict = field(default_factory=dict)


def count_flops(fn) -> int:
    with eager(), FlopCounterMode(display=False) as fc:
        fn()
    return int(fc.get_total_flops())


def record_ops(fn) -> list[tuple[str, int, int]]:
    with eager():
        rec = OpRecorder()
        with rec:
            fn()
    return rec.calls


@contextlib.contextmanager
def quiet_stderr():
    """The profiler's C++ side logs its start and stop on file descriptor 2: keep them out of the report."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 2)
        yield
    finally:
        os.dup2(saved, 2)
        os.close(saved)


# kernels that carry the FLOPs, by their profiler names (the dispatch-level op and the backend kernel it calls)
FLOP_KERNEL = re.compile(r"conv|mm$|mm_|addmm|bmm|matmul|linear|scaled_dot_product|attention")


def profile_ops(fn, calls: int) -> tuple[list[tuple[str, float, int]], float, float]:
    """(top ops as (name, self seconds, calls), total op self seconds, wall seconds) over ``calls`` calls."""
    from torch.profiler import ProfilerActivity, profile

    fn()
    with quiet_stderr(), profile(activities=[ProfilerActivity.CPU]) as prof:
        t = time.perf_counter()
        for _ in range(calls):
            fn()
        wall = time.perf_counter() - t
    ev = [e for e in prof.key_averages() if e.key.startswith("aten::")]
    ev.sort(key=lambda e: -e.self_cpu_time_total)
    total = sum(e.self_cpu_time_total for e in ev) / 1e6
    return [(e.key, e.self_cpu_time_total / 1e6, e.count) for e in ev], total, wall


def explain(stage: Stage, peak: Peak, calls: list, top: list, op_s: float, wall: float, reps: int) -> list[str]:
    """The evidence for a stage's distance from the peak, as printable lines."""
    out = []
    fl = np.array([c[1] for c in calls if c[1] > 0], dtype=np.float64)
    total_f = float(fl.sum()) or 1.0
    bins = [0, 1e4, 1e5, 1e6, 1e7, 1e8, math.inf]
    labels = ["<10K", "10K-100K", "100K-1M", "1M-10M", "10M-100M", ">=100M"]
    hist = []
    for lo, hi, lab in zip(bins[:-1], bins[1:], labels):
        m = (fl >= lo) & (fl < hi)
        if m.any():
            hist.append(f"{lab}: {int(m.sum())} calls {100 * fl[m].sum() / total_f:.0f}% of FLOPs")
    n_all = len(calls)
    out.append(f"op calls per network call: {n_all} ({len(fl)} with FLOPs, median {np.median(fl) if len(fl) else 0:.3g}"
               f" FLOPs); FLOPs per op call: " + "; ".join(hist))
    bytes_ = sum(c[2] for c in calls)
    ai = total_f / max(bytes_, 1)
    attain = min(peak.flops, ai * peak.bandwidth)
    out.append(f"arithmetic intensity {ai:.2f} FLOP/B (ops' inputs+outputs {bytes_ / 1e6:.1f} MB a call) vs machine "
               f"balance {peak.balance:.1f} FLOP/B: {'memory-bound' if ai < peak.balance else 'compute-bound'} "
               f"by the roofline, attainable {attain:.1f} GFLOP/s = {100 * attain / peak.flops:.0f}% of peak")
    t_flop = sum(t for name, t, _ in top if FLOP_KERNEL.search(name.split("::")[-1]))
    kern = total_f * reps / max(t_flop, 1e-12) / 1e9
    out.append(f"under torch.profiler: ops hold {100 * op_s / max(wall, 1e-12):.0f}% of wall time (the rest: Python "
               f"and dispatch outside the kernels, {1e6 * max(wall - op_s, 0) / max(n_all * reps, 1):.1f} us an op "
               f"call); FLOP-bearing ops {100 * t_flop / max(op_s, 1e-12):.0f}% of op time, ops that count no "
               f"FLOPs (elementwise, norms, copies) {100 * (1 - t_flop / max(op_s, 1e-12)):.0f}%")
    out.append(f"the FLOP-bearing kernels alone run at {kern:.1f} GFLOP/s = {100 * kern / peak.flops:.0f}% of peak "
               "(under the profiler)")
    out.append("top ops by self time: " + ", ".join(f"{n.split('::')[-1]} {100 * t / max(op_s, 1e-12):.0f}% "
                                                     f"({c // reps} calls)" for n, t, c in top[:6]))
    why = []
    if len(fl) and np.median(fl) < 1e6:
        why.append(f"the ops are small (median {np.median(fl) / 1e3:.0f} KFLOP a call: fixed per-call costs dominate)")
    if ai < peak.balance:
        why.append(f"memory-bound (intensity {ai:.1f} < balance {peak.balance:.1f} FLOP/B)")
    if op_s < 0.6 * wall:
        why.append(f"{100 * (1 - op_s / wall):.0f}% of the time is outside the ops (Python, dispatch)")
    if t_flop < 0.7 * op_s:
        why.append(f"{100 * (1 - t_flop / op_s):.0f}% of op time goes to ops without FLOPs")
    if kern < TARGET * peak.flops:
        small = float(fl[fl < 1e7].sum()) / total_f if len(fl) else 0.0
        why.append(f"the matmul/conv kernels themselves reach only {100 * kern / peak.flops:.0f}% of peak at these "
                   f"shapes ({100 * small:.0f}% of FLOPs in calls under 10 MFLOP)")
    out.append("why under 30%: " + ("; ".join(why) if why else "no single cause stands out in these counters"))
    return out


# ---------------------------------------------------------------------------------------------------------------
# the stages


class Trunk(torch.nn.Module):
    """Lite0 up to a cached layer as one module, as the feature encoder runs it."""

    def __init__(self, net, layer):
        super().__init__()
        self.net, self.layer = net, layer

    def forward(self, x):
        from metricnet_data.models.encoders.lite0 import lite0_trunk

        return lite0_trunk(self.net, x, self.layer)


def cache_stage(name: str, layer: str, root: Path) -> Stage:
    from metricnet_data.models.tracing import TracedPerSignature
    from metricnet_data.models.encoders.frame_encoder import FrameEncoder
    from metricnet_data.training.features import build_cache

    enc = FrameEncoder("lite0", (128, 96), layer=layer)
    trunk = TracedPerSignature(Trunk(enc.net, layer).eval())
    frame = np.random.default_rng(0).integers(0, 256, (96, 128, 3), dtype=np.uint8)
    from metricnet_data.models.encoders.lite0 import normalise_lite0

    x = normalise_lite0(torch.from_numpy(np.ascontiguousarray(frame.transpose(2, 0, 1)))[None])

    def net():
        with torch.no_grad():
            return trunk(x)

    def real():
        from metricnet_data.store.dataset import open_dataset

        frames = sum(int(s.get("frames", 0)) for s in open_dataset(root).manifest.get("shards", []))
        t = time.perf_counter()
        build_cache(root, enc, progress=False, force=True)
        return frames, time.perf_counter() - t, {}

    return Stage(name, "frame", 1, 1, net, real, note=f"Lite0 to {layer}, 128x96, batch 1 (traced)")


def train_stage(name: str, recipe: str, root: Path, batch: int | None, steps: int, variants: bool) -> Stage:
    from metricnet_data.training.ema import EMA
    from metricnet_data.training.metrics import to_device
    from metricnet_data.training.model_setup import build_model
    from metricnet_data.training.recipe import resolve_config
    from metricnet_data.training.run_data import (action_stats_of, build_datasets, epoch_batches, make_loader,
                                                   prepare_features)
    from metricnet_data.training.distributed import Dist

    kind = recipe.split("-")[0]
    cfg = resolve_config(kind, recipe)
    if batch:
        cfg["train"]["batch_size"] = int(batch)
    bs = int(cfg["train"]["batch_size"])
    fspec = prepare_features([str(root)], cfg, say=lambda _m: None)
    train_ds, _ = build_datasets(kind, [str(root)], cfg, fspec)
    stats = None if kind == "scalenet" else action_stats_of(train_ds)
    torch.manual_seed(0)
    model = build_model(kind, cfg, stats).train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4, weight_decay=0.01, fused=True)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    ema = EMA(model, power=float(model.cfg.ema_power), max_decay=float(model.cfg.ema_max_decay)) \
        if kind != "scalenet" else None
    gen = torch.Generator().manual_seed(17)
    noise = float(cfg["train"].get("waypoint_noise") or 0.0)
    batches = epoch_batches(len(train_ds), bs, 0, 0, Dist())
    if not batches:
        raise SystemExit(f"{root}: too few samples ({len(train_ds)}) for a batch of {bs}")
    while len(batches) < steps + 1:
        batches += batches
    batches = batches[: steps + 1]
    held = to_device(next(iter(make_loader(train_ds, batches[:1], 0, 0, 0, False))), torch.device("cpu"))
    from metricnet_data.training.loop import autocast_context

    as_trained = autocast_context(torch.device("cpu"), cfg["train"], say=lambda _m: None)  # train.autocast
    bf16 = as_trained is not contextlib.nullcontext

    def loss_of(b, amp=as_trained):
        with amp():
            if kind == "scalenet":
                wp = b["waypoints"]
                if noise > 0:
                    sig = torch.rand(wp.shape[0], 1, 1, generator=gen) * noise
                    wp = wp + sig * torch.randn(wp.shape, generator=gen)
                return model.loss(model(b["feat"], wp), b["phi"])
            return model(b, gen=gen, train=True)["loss"]

    def fwd_bwd(b=held, amp=as_trained):
        loss = loss_of(b, amp)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        return loss

    def full(b=held, amp=as_trained, use_ema=True):
        loss = fwd_bwd(b, amp)
        opt.step()
        sched.step()
        if ema is not None and use_ema:
            ema.update(model)
        return float(loss.detach())

    def real():
        it = iter(make_loader(train_ds, batches, 0, 0, 0, False))
        full(to_device(next(it), torch.device("cpu")))  # warm-up
        t = time.perf_counter()
        t_load = 0.0
        n = 0
        while True:
            t0 = time.perf_counter()
            try:
                b = next(it)
            except StopIteration:
                break
            b = to_device(b, torch.device("cpu"))
            t_load += time.perf_counter() - t0
            full(b)
            n += 1
        wall = time.perf_counter() - t
        return n * bs, wall, {"loading": t_load / wall}

    st = Stage(name, "sample", torch.get_num_threads(), bs, fwd_bwd, real,
               note=f"{recipe}, batch {bs}, forward + backward, {'bf16 autocast' if bf16 else 'fp32'}")
    st.extra["bf16"] = bf16  # its fraction of peak is against the bf16 GEMM peak
    # the step's parts, each on the held batch: what the non-network share is made of
    t_fb = best_time(fwd_bwd, 3)

    def opt_only():
        opt.step()
        sched.step()

    st.extra["parts"] = {"fwd+bwd": t_fb, "optimizer": best_time(opt_only, 3)}
    if ema is not None:
        st.extra["parts"]["EMA"] = best_time(lambda: ema.update(model), 3)
    if variants:
        st.extra["variants"] = train_variants(kind, model, ema, full, held, steps, bf16)
    return st


def train_variants(kind, model, ema, full, held, steps, bf16: bool = False) -> dict:
    """samples/s of the full step (fwd + bwd + optimizer + EMA) on the held batch under candidate changes."""
    bs = held["phi"].shape[0] if "phi" in held else next(v for v in held.values() if torch.is_tensor(v)).shape[0]
    out = {}
    reps = max(3, steps)
    out[("bf16 autocast" if bf16 else "fp32") + " (as trained)"] = bs / best_time(full, reps)
    if bf16:
        out["fp32"] = bs / best_time(lambda: full(held, contextlib.nullcontext), reps)
    elif native_bf16():
        amp = lambda: torch.autocast("cpu", dtype=torch.bfloat16)  # noqa: E731
        out["bf16 autocast"] = bs / best_time(lambda: full(held, amp), reps)
    cl = {k: (v.contiguous(memory_format=torch.channels_last) if torch.is_tensor(v) and v.ndim == 4 else v)
          for k, v in held.items()}
    if any(torch.is_tensor(v) and v.ndim == 4 for v in held.values()):
        m_cl = model.to(memory_format=torch.channels_last)
        out["channels-last features + model"] = bs / best_time(lambda: full(cl), reps)
        m_cl.to(memory_format=torch.contiguous_format)
    if ema is not None:
        out["no EMA update"] = bs / best_time(lambda: full(held, use_ema=False), reps)
        shadow = [p for p in ema.model.parameters()]
        live = [p for p, q in zip(model.parameters(), shadow) if p.requires_grad]
        sh = [q for p, q in zip(model.parameters(), shadow) if p.requires_grad]

        def foreach_step():
            full(held, use_ema=False)
            with torch.no_grad():
                torch._foreach_lerp_(sh, live, 1.0 - ema.decay())

        out["foreach EMA (one lerp over all params)"] = bs / best_time(foreach_step, reps)
    return out


def loop_stages(names: list[str], work: Path, size: int, loop_steps: int) -> list[Stage]:
    from typer.testing import CliRunner

    from metricnet_data.cli.main import app
    from metricnet_data.evaluation import metricnav as mn
    from metricnet_data.evaluation.conditions import Condition, LoopConfig, make_policy
    from metricnet_data.evaluation.episodes import load_episodes
    from metricnet_data.evaluation.runner import run_benchmark
    from untrained_runs import make_untrained_run
    from metricnet_data.models import load_metricnet

    bench = work / "bench"
    if not (bench / "manifest.json").exists():
        r = CliRunner().invoke(app, ["synth", "--scenes", "procedural", "--purpose", "benchmark", "--trajectories",
                                     "1", "--per-scene", "1", "--image-size", f"{size}x{size}", "--out", str(bench)])
        if r.exit_code != 0:
            raise SystemExit(f"synth of the benchmark failed: {r.output}")
    runs = {}
    for kind in ("nomad", "flownav", "scalenet"):
        runs[kind] = work / f"run-{kind}"
        if not (runs[kind] / "last").exists():
            make_untrained_run(kind, runs[kind])
    ids = [e.episode_id for e in load_episodes(bench)][:1]
    rng = np.random.default_rng(0)
    goal = rng.integers(0, 256, (size, size, 3), dtype=np.uint8)

    def history(state):
        """The context of the next step: the 3 newest frames of the last one and one new frame (as in the loop,
        where the handles encode each distinct frame once)."""
        h = state.setdefault("h", [rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for _ in range(4)])
        h[:] = h[1:] + [rng.integers(0, 256, (size, size, 3), dtype=np.uint8)]
        return list(h)

    cfg = LoopConfig(max_steps=loop_steps)
    out = []

    def real_of(cond):
        def real():
            res = run_benchmark(bench, ids, [0], [cond], cfg, workers=1, render_size=(size, size))
            steps = sum(r.steps for r in res)
            busy = sum(r.seconds for r in res)
            tm = {k: sum(r.timings.get(k, 0.0) for r in res) for k in ("render", "plan", "control")}
            return steps, busy, {k: v / max(busy, 1e-12) for k, v in tm.items()}
        return real

    for kind in ("nomad", "flownav"):
        if f"loop-{kind}" not in names:
            continue
        pol = make_policy(str(runs[kind]))
        state: dict = {}

        def net(pol=pol, state=state):
            ctx = history(state)
            return pol.sample(ctx, goal, cfg.num_samples, None, torch.Generator().manual_seed(0))

        out.append(Stage(f"loop-{kind}", "step", 1, 1, net,
                         real_of(Condition(str(runs[kind]), "constant", "velocity")),
                         note=f"{kind}-cpu, {pol.num_steps} steps, {cfg.num_samples} sample, 1 new frame"))
    if "loop-metricnav" in names:
        pol = make_policy(str(runs["nomad"]))
        sc = load_metricnet(str(runs["scalenet"]))
        mcfg = cfg.metricnav
        k = mcfg.num_samples
        pts = np.concatenate([rng.uniform(0.3, 4.0, (400, 1)), rng.uniform(-2, 2, (400, 1)),
                              rng.uniform(0.0, 1.0, (400, 1))], axis=1)
        cmap = mn.cost_map_from_points(pts, mcfg)
        state: dict = {}

        def net(state=state):
            ctx = history(state)
            g = torch.Generator().manual_seed(0)
            first = pol.sample(ctx, goal, k, None, g)
            phi = float(np.median(sc.predict(ctx[-1], first)))
            guid = mn.make_guidance(cmap, mn.goal_direction(first, mcfg), phi, mcfg)
            guided = pol.sample(ctx, goal, k, guid, g)
            return sc.predict(ctx[-1], guided)

        cond = Condition(str(runs["nomad"]), f"scalenet:{runs['scalenet']}", "position", "metricnav", depth="sim")
        out.append(Stage("loop-metricnav", "step", 1, 1, net, real_of(cond),
                         note=f"K={k} twice, {pol.num_steps} steps, MetricNet on 2x{k}, 1 new frame"))
    return out


# ---------------------------------------------------------------------------------------------------------------


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small peak problems, a small dataset, few repetitions")
    ap.add_argument("--stages", default=",".join(ALL_STAGES), help="comma-separated: " + ",".join(ALL_STAGES))
    ap.add_argument("--variants", action="store_true",
                    help="also time the training steps with bf16 autocast, channels-last, without / with foreach EMA")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch threads of the training stages (default: torch's, one per core); 1 on a shared "
                         "machine, where multi-threaded kernels stall on busy cores")
    ap.add_argument("--reps", type=int, default=None, help="timings per measurement (the best is kept)")
    ap.add_argument("--trajectories", type=int, default=None, help="fixture trajectories (128x96 frames)")
    ap.add_argument("--frames", type=int, default=None, help="frames per fixture trajectory")
    ap.add_argument("--batch", type=int, default=None, help="training batch (default: the recipe's)")
    ap.add_argument("--train-steps", type=int, default=None, help="batches in the real training run")
    ap.add_argument("--loop-steps", type=int, default=None, help="closed-loop steps in the real run")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--keep", action="store_true")
    a = ap.parse_args()
    q = a.quick
    reps = a.reps or (2 if q else 5)
    n_traj = a.trajectories or (3 if q else 8)
    n_frames = a.frames or (60 if q else 200)
    train_steps = a.train_steps or (3 if q else 12)
    loop_steps = a.loop_steps or (10 if q else 40)
    names = [s.strip() for s in a.stages.split(",") if s.strip()]
    bad = [s for s in names if s not in ALL_STAGES]
    if bad:
        ap.error(f"unknown stage(s) {', '.join(bad)}; choose from {', '.join(ALL_STAGES)}")
    warnings.filterwarnings("ignore", message=".*no test segments.*")
    warnings.filterwarnings("ignore", message=".*no weight file given.*")
    warnings.filterwarnings("ignore", category=UserWarning, module="torch")
    work = a.workdir or Path(tempfile.mkdtemp(prefix="roofline-"))
    work.mkdir(parents=True, exist_ok=True)
    if a.threads:
        torch.set_num_threads(a.threads)
    n_all = torch.get_num_threads()
    try:
        peaks = {t: measure_peak(t, q, reps) for t in sorted({1, n_all})}
        print(f"torch {torch.__version__}, {os.cpu_count()} cores, torch threads {n_all}, native bf16 "
              f"{'yes' if native_bf16() else 'no'}")
        print(f"{'peak':<10}{'threads':>8}{'GEMM fp32':>11}{'conv fp32':>11}{'GEMM bf16':>11}{'copy GB/s':>11}"
              f"{'balance':>9}")
        for p in peaks.values():
            bf = f"{p.gemm_bf16:.1f}" if p.gemm_bf16 else "-"
            print(f"{'':<10}{p.threads:>8}{p.gemm:>11.1f}{p.conv:>11.1f}{bf:>11}{p.bandwidth:>11.1f}"
                  f"{p.balance:>8.1f}F/B")
        print("(GFLOP/s; the fraction of peak below is against the better of fp32 GEMM and conv at the stage's "
              "thread count, or the bf16 GEMM for a training step under bf16 autocast)")

        from dataset_factory import make_dataset

        root = work / "data"
        if not (root / "manifest.json").exists():
            make_dataset(root, n_traj=n_traj, frames=n_frames, image_size=(128, 96), strides=(1, 2, 3))
        stages: list[Stage] = []
        for s, layer in (("cache-trunk", "trunk"), ("cache-s16", "stride16")):
            if s in names:
                stages.append(cache_stage(s, layer, root))
        for s, recipe in (("metricnet", "scalenet-cpu"), ("nomad", "nomad-cpu"), ("flownav", "flownav-cpu")):
            if s in names:
                stages.append(train_stage(s, recipe, root, a.batch, train_steps, a.variants))
        loops = [s for s in names if s.startswith("loop-")]
        if loops:
            with threads(1):
                stages += loop_stages(loops, work, 96, loop_steps)

        print(f"\n{'stage':<16}{'unit':>7}{'thr':>4}{'MFLOP/item':>12}{'net ms/item':>12}{'GFLOP/s':>9}"
              f"{'of peak':>8}{'real items/s':>13}{'not network':>12}")
        reports = []
        for st in stages:
            with threads(st.threads):
                st.net()  # warm: the loop stages' first call encodes the whole context and the goal
                flops = count_flops(st.net) / st.per_call
                t_call = best_time(st.net, reps)
                t_item = t_call / st.per_call
                gf = flops / t_item / 1e9
                pk = peaks[st.threads]
                frac = gf / (pk.gemm_bf16 if st.extra.get("bf16") and pk.gemm_bf16 else pk.flops)
                items, wall, shares = st.real() if st.real else (0, 0.0, {})
                not_net = max(0.0, 1.0 - items * t_item / wall) if wall else float("nan")
            print(f"{st.name:<16}{st.unit:>7}{st.threads:>4}{flops / 1e6:>12.2f}{1e3 * t_item:>12.3f}{gf:>9.2f}"
                  f"{100 * frac:>7.1f}%{items / wall if wall else 0:>13.1f}{100 * not_net:>11.0f}%", flush=True)
            reports.append((st, frac, shares, t_call))
        for st, frac, shares, t_call in reports:
            print(f"\n== {st.name}: {st.note}")
            if shares:
                print("real run, shares of wall time: " + ", ".join(f"{k} {100 * v:.0f}%" for k, v in shares.items()))
            if "parts" in st.extra:
                print("the step's parts on a held batch (ms): " + ", ".join(
                    f"{k} {1e3 * v:.1f}" for k, v in st.extra["parts"].items()))
            if "variants" in st.extra:
                base = next(iter(st.extra["variants"].values()))
                print("full step samples/s: " + "; ".join(f"{k} {v:.0f} ({v / base:.2f}x)"
                                                           for k, v in st.extra["variants"].items()))
            if frac < TARGET:
                with threads(st.threads):
                    calls = record_ops(st.net)
                    top, op_s, wall = profile_ops(st.net, reps)
                for line in explain(st, peaks[st.threads], calls, top, op_s, wall, reps):
                    print("  " + line)
            else:
                print(f"  at {100 * frac:.0f}% of peak: meets the {100 * TARGET:.0f}% goal")
    finally:
        if not a.keep and a.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
