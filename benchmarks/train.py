"""Training throughput: samples/s of each model's training step, of its data loader, and whether the loader keeps up.

Builds a format-v1 dataset with the test fixture factory (JPEG frames, strides 1-5, written through the store; the
CPU recipes' frozen Lite0 features cached as training caches them), then for each recipe (``train/*-cpu.yaml`` and
the paper recipes ``train/{scalenet,nomad,flownav}.yaml``):

- **step**: forward + backward + AdamW step on one batch held in memory (the model alone), samples/s, in fp32 and
  with the recipe's precision (``train.autocast: bf16`` on CPU, bf16 autocast on CUDA), interleaved, the best of
  ``--repeats`` repeats of ``--steps`` steps each, and their ratio;
- **loader**: the recipe's torch ``Dataset`` (``MetricNetDataset`` / ``PolicyDataset``) through a ``DataLoader``
  with ``--workers`` processes, samples/s (loading alone): sample by sample with the default collation (``per
  sample``) and through the batched fetch training uses (``get_batch``), interleaved, best of the repeats;
- **pipelined**: the real thing, the training loader feeding the step at the recipe's precision, samples/s, the
  starvation ``1 - pipelined / step`` (0 when the loader never makes the step wait), and its ratio to the plain
  way (sample-by-sample loading with the default collation feeding an fp32 step), interleaved, best of the repeats.

On a machine with CUDA (``--device cuda``) the same rows are measured on the GPU, and the share of wall time the
GPU is busy (CUDA events around each step's device work over the step's wall time, data loading included).

With ``--workers 0`` the loader and the step take turns on one core; with workers they share the cores. The
pipelined row is the honest one. Paper recipes run at ``--paper-batch`` on CPU (samples/s barely depends on the
batch there). It prints numbers, and the load average they ran under; it asserts nothing.

    python benchmarks/train.py [--recipes scalenet-cpu,nomad-cpu,flownav-cpu,scalenet,nomad,flownav]
                               [--workers 0 --steps 20 --repeats 5 --device cpu --workdir DIR --keep]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from dataset_factory import make_dataset  # noqa: E402

from metricnet_data.training.loop import autocast_context
from metricnet_data.training.run_data import action_stats_of, build_datasets, make_loader, prepare_features
from metricnet_data.training.model_setup import build_model
from metricnet_data.training.recipe import resolve_config
from metricnet_data.training.metrics import to_device
from metricnet_data.training.kinds import training_of

ALL = "scalenet-cpu,nomad-cpu,flownav-cpu,scalenet,nomad,flownav"




def _step_fn(kind: str, model, opt, gen, waypoint_noise: float):
    mk = training_of(kind).model

    def step(batch, amp):
        with amp():
            loss, _ = mk.loss(model, model, batch, gen, True, waypoint_noise=waypoint_noise)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss

    return step


def _best_rates(runs: dict, repeats: int, items: int) -> dict:
    """Items/s of each callable in ``runs`` (each does ``items`` items), interleaved, the best of ``repeats``."""
    best = {k: float("inf") for k in runs}
    for _ in range(repeats):
        for k, f in runs.items():
            t0 = time.perf_counter()
            f()
            best[k] = min(best[k], time.perf_counter() - t0)
    return {k: items / v for k, v in best.items()}


def bench_recipe(name: str, root: Path, a) -> dict:
    import contextlib

    cfg = resolve_config(name.split("-")[0], name)
    kind = cfg["kind"]
    paper = not name.endswith("-cpu")
    dev = torch.device(a.device)
    on_cuda = dev.type == "cuda"
    batch = int(cfg["train"]["batch_size"])
    if not on_cuda:
        batch = min(batch, a.paper_batch if paper else batch)
    fspec = prepare_features([str(root)], cfg, say=lambda m: None)
    train_ds, _ = build_datasets(kind, [str(root)], cfg, fspec)
    stats = None if kind == "scalenet" else action_stats_of(train_ds)
    torch.manual_seed(0)
    model = build_model(kind, cfg, stats).to(dev).train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4, fused=True)
    gen = torch.Generator(device=dev).manual_seed(0)
    amp = autocast_context(dev, cfg["train"], say=print)
    precision = "bf16" if amp is not contextlib.nullcontext else "fp32"
    step = _step_fn(kind, model, opt, gen, float(cfg["train"].get("waypoint_noise") or 0.0))
    n = len(train_ds)
    nb = a.steps
    g = torch.Generator().manual_seed(1)
    order = torch.randperm(n, generator=g).tolist()
    while len(order) < (nb + 1) * batch:
        order += order
    batches = [order[i * batch:(i + 1) * batch] for i in range(nb + 1)]

    # the loader alone: sample by sample (default collation) and the batched fetch, interleaved
    from torch.utils.data import DataLoader

    def drain(loader):
        for _ in loader:
            pass

    def per_sample():
        drain(DataLoader(train_ds, batch_sampler=batches[1:], num_workers=a.workers))

    def batched():
        drain(make_loader(train_ds, batches[1:], a.workers, 0, 0, on_cuda))

    loads = _best_rates({"per_sample": per_sample, "batched": batched}, a.repeats, nb * batch)

    # the step alone, on one batch held on the device: fp32 and the recipe's precision, interleaved
    b = to_device(next(iter(make_loader(train_ds, batches[:1], 0, 0, 0, on_cuda))), dev)

    def steps(ctx):
        def f():
            for _ in range(nb):
                step(b, ctx)
            if on_cuda:
                torch.cuda.synchronize()
        return f

    ctxs = {"fp32": contextlib.nullcontext, precision: amp}
    for c in ctxs.values():  # warm-up
        step(b, c)
    rates = _best_rates({k: steps(c) for k, c in ctxs.items()}, a.repeats, nb * batch)

    # pipelined: the training loader feeding the step at the recipe's precision (GPU busy share from CUDA events),
    # and the plain way (sample by sample, default collation, fp32), interleaved, the best of the repeats
    busy = {}

    def pipeline(loader_of, ctx, key):
        def f():
            busy[key] = 0.0
            for bb in loader_of():
                bb = to_device(bb, dev)
                if on_cuda:
                    s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
                    s.record()
                    step(bb, ctx)
                    e.record()
                    e.synchronize()
                    busy[key] += s.elapsed_time(e) / 1000.0
                else:
                    step(bb, ctx)
        return f

    plain = pipeline(lambda: DataLoader(train_ds, batch_sampler=batches[1:], num_workers=a.workers),
                     contextlib.nullcontext, "plain")
    fast = pipeline(lambda: make_loader(train_ds, batches[1:], a.workers, 0, 1, on_cuda), amp, "fast")
    pipes = _best_rates({"plain": plain, "fast": fast}, a.repeats, nb * batch)
    pipe_sps = pipes["fast"]
    wall = nb * batch / pipe_sps
    return {"recipe": name, "kind": kind, "batch": batch, "precision": precision,
            "params_m": sum(p.numel() for p in model.parameters()) / 1e6, "step_fp32": rates["fp32"],
            "step": rates[precision], "loader_per_sample": loads["per_sample"], "loader": loads["batched"],
            "pipelined": pipe_sps, "pipelined_plain": pipes["plain"],
            "gpu_busy": (busy["fast"] / wall) if on_cuda else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipes", default=ALL)
    ap.add_argument("--workers", type=int, default=0, help="loader processes (0: the CPU recipes' train.workers)")
    ap.add_argument("--steps", type=int, default=20, help="timed batches per measurement")
    ap.add_argument("--repeats", type=int, default=5, help="interleaved repeats; the best counts")
    ap.add_argument("--paper-batch", type=int, default=16, help="batch of the paper recipes on CPU")
    ap.add_argument("--trajectories", type=int, default=8)
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--image-size", default="320x240", help="stored JPEG size WxH")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--workdir", type=Path, default=None)
    ap.add_argument("--keep", action="store_true")
    a = ap.parse_args()
    warnings.filterwarnings("ignore", message=".*no test segments.*")
    warnings.filterwarnings("ignore", message=".*no weight file given.*")
    w, h = (int(x) for x in a.image_size.lower().split("x"))
    work = a.workdir or Path(tempfile.mkdtemp(prefix="train-bench-"))
    root = work / "data"
    if not (root / "manifest.json").exists():
        make_dataset(root, n_traj=a.trajectories, frames=a.frames, image_size=(w, h), strides=(1, 2, 3, 4, 5),
                     sources_per_shard=1, test_fraction=0.2)
    print(f"dataset {root}: {a.trajectories} trajectories x {a.frames} frames at {w}x{h}; device {a.device}; "
          f"loader workers {a.workers}; torch threads {torch.get_num_threads()}; cores {os.cpu_count()}")
    print(f"load average {os.getloadavg()[0]:.2f}; step: model alone (fp32, and the recipe's precision); loader: "
          "data alone (sample by sample with the default collation, and the batched fetch); pipe: the training "
          "loader feeding the step at the recipe's precision, and the plain way: sample-by-sample loading, "
          "fp32 (samples/s)")
    hdr = (f"{'recipe':<14}{'batch':>6}{'Mparams':>9}{'prec':>6}{'step fp32':>10}{'step':>9}{'x':>6}"
           f"{'ld/sample':>10}{'ld batch':>9}{'x':>6}{'pipe plain':>11}{'pipe/s':>9}{'x':>6}{'starve':>8}"
           f"{'gpu busy':>9}")
    print(hdr)
    try:
        for name in a.recipes.split(","):
            r = bench_recipe(name.strip(), root, a)
            starve = max(0.0, 1.0 - r["pipelined"] / r["step"])
            busy = f"{100 * r['gpu_busy']:.0f}%" if r["gpu_busy"] is not None else "-"
            print(f"{r['recipe']:<14}{r['batch']:>6}{r['params_m']:>9.2f}{r['precision']:>6}{r['step_fp32']:>10.1f}"
                  f"{r['step']:>9.1f}{r['step'] / r['step_fp32']:>5.2f}x{r['loader_per_sample']:>10.0f}"
                  f"{r['loader']:>9.0f}{r['loader'] / r['loader_per_sample']:>5.1f}x{r['pipelined_plain']:>11.1f}"
                  f"{r['pipelined']:>9.1f}{r['pipelined'] / r['pipelined_plain']:>5.2f}x"
                  f"{100 * starve:>7.0f}%{busy:>9}", flush=True)
    finally:
        if not a.keep and a.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
