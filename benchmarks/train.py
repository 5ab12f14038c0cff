"""Training throughput: samples/s of each model's training step, of its data loader, and whether the loader keeps up.

Builds a format-v1 dataset with the test fixture factory (JPEG frames, strides 1-5, written through the store),
then for each recipe (``train/*-cpu.yaml`` and the paper recipes ``train/{scalenet,nomad,flownav}.yaml``):

- **step**: forward + backward + AdamW step on one batch held in memory (the model alone), samples/s;
- **loader**: the recipe's torch ``Dataset`` (``MetricNetDataset`` / ``PolicyDataset``) through a ``DataLoader``
  with ``--workers`` processes, samples/s (loading alone);
- **pipelined**: the real thing, loader workers feeding the training step, samples/s, and the starvation
  ``1 - pipelined / step`` (0 when the loader never makes the step wait);
- the target ratio ``loader / step`` (issue: at least 2x on this CPU).

On a machine with CUDA (``--device cuda``) the same rows are measured on the GPU with bf16 autocast, and for
MetricNet at the paper's batch 1024 the share of wall time the GPU is busy (CUDA events around each step's
device work over the step's wall time, data loading included).

On 2 CPU cores the loader workers and the training step share the cores; the pipelined row is the honest one.
Paper recipes run at ``--paper-batch`` on CPU (samples/s barely depends on the batch there). It prints numbers;
it asserts nothing.

    python benchmarks/train.py [--recipes scalenet-cpu,nomad-cpu,flownav-cpu,scalenet,nomad,flownav]
                               [--workers 2 --steps 6 --device cpu --workdir DIR --keep]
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

from metricnet_data.training.run_data import action_stats_of, build_datasets, make_loader
from metricnet_data.training.model_setup import build_model
from metricnet_data.training.recipe import resolve_config
from metricnet_data.training.metrics import to_device

ALL = "scalenet-cpu,nomad-cpu,flownav-cpu,scalenet,nomad,flownav"




def _step_fn(kind: str, model, opt, gen, amp):
    def step(batch):
        with amp():
            if kind == "scalenet":
                loss = model.loss(model(batch["image"], batch["waypoints"]), batch["phi"])
            else:
                loss = model(batch, gen=gen, train=True)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return loss

    return step


def bench_recipe(name: str, root: Path, a) -> dict:
    cfg = resolve_config(name.split("-")[0], name)
    kind = cfg["kind"]
    paper = not name.endswith("-cpu")
    dev = torch.device(a.device)
    on_cuda = dev.type == "cuda"
    batch = int(cfg["train"]["batch_size"])
    if not on_cuda:
        batch = min(batch, a.paper_batch if paper else batch)
    train_ds, _ = build_datasets(kind, [str(root)], cfg)
    stats = None if kind == "scalenet" else action_stats_of(train_ds)
    torch.manual_seed(0)
    model = build_model(kind, cfg, stats).to(dev).train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4)
    gen = torch.Generator(device=dev).manual_seed(0)
    import contextlib

    amp = (lambda: torch.autocast("cuda", dtype=torch.bfloat16)) if on_cuda else contextlib.nullcontext
    step = _step_fn(kind, model, opt, gen, amp)
    n = len(train_ds)
    nb = a.steps + 1
    g = torch.Generator().manual_seed(1)
    order = torch.randperm(n, generator=g).tolist()
    while len(order) < nb * batch:
        order += order
    batches = [order[i * batch:(i + 1) * batch] for i in range(nb)]

    # loader alone
    t0 = time.perf_counter()
    first = None
    for i, b in enumerate(make_loader(train_ds, batches, a.workers, 0, 0, on_cuda)):
        if i == 0:
            first, t0 = b, time.perf_counter()
    loader_sps = (nb - 1) * batch / (time.perf_counter() - t0)

    # the step alone, on one batch held on the device
    b = to_device(first, dev)
    step(b)  # warm-up
    if on_cuda:
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(a.steps):
        step(b)
    if on_cuda:
        torch.cuda.synchronize()
    step_sps = a.steps * batch / (time.perf_counter() - t0)

    # pipelined: loader workers feeding the step (GPU busy share measured with CUDA events)
    busy = 0.0
    t0 = None
    for i, bb in enumerate(make_loader(train_ds, batches, a.workers, 0, 1, on_cuda)):
        bb = to_device(bb, dev)
        if i == 0:
            step(bb)
            if on_cuda:
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            continue
        if on_cuda:
            s, e = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            s.record()
            step(bb)
            e.record()
            e.synchronize()
            busy += s.elapsed_time(e) / 1000.0
        else:
            step(bb)
    wall = time.perf_counter() - t0
    pipe_sps = (nb - 1) * batch / wall
    return {"recipe": name, "kind": kind, "batch": batch, "image": int(cfg["model"].get("image_size", 0)),
            "params_m": sum(p.numel() for p in model.parameters()) / 1e6, "step": step_sps, "loader": loader_sps,
            "pipelined": pipe_sps, "gpu_busy": (busy / wall) if on_cuda else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recipes", default=ALL)
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--steps", type=int, default=6, help="timed batches per measurement")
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
    hdr = (f"{'recipe':<14}{'batch':>6}{'img':>5}{'Mparams':>9}{'step/s':>10}{'loader/s':>10}{'pipe/s':>9}"
           f"{'loader/step':>12}{'starve':>8}{'gpu busy':>9}")
    print("samples/s (step: model alone; loader: data alone; pipe: both together)")
    print(hdr)
    try:
        for name in a.recipes.split(","):
            r = bench_recipe(name.strip(), root, a)
            starve = max(0.0, 1.0 - r["pipelined"] / r["step"])
            busy = f"{100 * r['gpu_busy']:.0f}%" if r["gpu_busy"] is not None else "-"
            print(f"{r['recipe']:<14}{r['batch']:>6}{r['image']:>5}{r['params_m']:>9.2f}{r['step']:>10.1f}"
                  f"{r['loader']:>10.1f}{r['pipelined']:>9.1f}{r['loader'] / r['step']:>11.1f}x{100 * starve:>7.0f}%"
                  f"{busy:>9}", flush=True)
    finally:
        if not a.keep and a.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
