"""``train.cpu_compile`` end to end: whole training runs (``training.loop.train``) of each CPU recipe, eager against
compiled, on a slice of a dataset folder, with the compile counted.

For each recipe (``--recipes``) it trains on the first ``--samples`` training segments (a fixed slice, the recipe's
own data order within it) for ``--epochs`` epochs, with the test split capped at ``--eval-batches`` batches:

- **eager**: ``train.cpu_compile: none`` (the recipe's precision otherwise);
- **compiled, cold**: ``train.cpu_compile: default`` with an empty Inductor cache (``TORCHINDUCTOR_CACHE_DIR`` a fresh
  folder), as a fresh machine compiles;
- **compiled, warm**: the same again in the same process, with the caches the cold run filled (a new process
  with a filled on-disk cache still traces and loads the graphs: tens of seconds).

First, the step alone: forward + backward + AdamW on ``--steady-steps`` batches held in memory, eager against
compiled, interleaved, the best of ``--steady-repeats`` (no loading, so no page-cache effect on either side).

Then it prints, per run, the wall time of the whole ``train()`` call, of its first step (the compile included) and the
steady-state samples/s (steps after the first), then the end-to-end ratio eager / compiled and the ratio the
demo's run length would see (``--demo-steps`` steps: ``(compile + steps / rate)``, from the measured figures).
Runs are interleaved (eager, cold, warm, eager, ...) ``--repeats`` times; the best of each is reported, with the
load average they ran under. It asserts nothing.

    python benchmarks/train_compile.py --data-policy DIR --data-scalenet DIR [--recipes nomad-cpu,flownav-cpu,
        scalenet-cpu] [--samples 6400 --epochs 1 --repeats 1 --demo-steps 2073,2073,1428] [--steady-only]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import torch

from metricnet_data.training.loop import train
from metricnet_data.training.recipe import resolve_config
from metricnet_data.training.run_data import build_datasets, prepare_features


class Slice(torch.utils.data.Dataset):
    """The first ``n`` samples of a training dataset, with the attributes the loop reads passed through."""

    def __init__(self, ds, n: int):
        self.ds, self.n = ds, min(int(n), len(ds))

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return self.ds[i]

    def get_batch(self, indices):
        return self.ds.get_batch(indices)

    def __getattr__(self, name):
        if name in ("ds", "n"):
            raise AttributeError(name)
        if name == "weights":  # a plain permutation of the slice
            return None
        return getattr(self.ds, name)


def one_run(kind: str, cfg: dict, datasets, out: Path, mode: str, cache: Path | None) -> dict:
    c = dict(cfg, train=dict(cfg["train"], cpu_compile=mode))
    lines: list[str] = []
    first: dict = {}
    t_prev = [0.0]

    def on_step(step: int) -> None:
        now = time.perf_counter()
        if step == 1:
            first["s"] = now - t_prev[0]
        first["last"] = now
        first["steps"] = step

    if cache is not None:
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(cache)
    t_prev[0] = time.perf_counter()
    t0 = t_prev[0]
    train(kind, [], str(out), c, datasets=datasets, on_step=on_step, say=lines.append)
    total = time.perf_counter() - t0
    bs = int(cfg["train"]["batch_size"])
    steady = (first["steps"] - 1) * bs / max(1e-9, first["last"] - t0 - first["s"])
    return {"total_s": total, "first_step_s": first["s"], "steady_samples_s": steady, "steps": first["steps"],
            "notes": [x for x in lines if "cpu_compile" in x]}


def steady_rates(kind: str, cfg: dict, train_ds, steps: int, repeats: int) -> dict:
    """Samples/s of the training step alone (forward, backward, AdamW) on ``steps`` batches held in memory, eager
    and compiled (``compile_for_training``, as the loop compiles), interleaved, the best of ``repeats``; and the
    compiled network's first step (its compile) in seconds."""
    from metricnet_data.training.kinds import training_of
    from metricnet_data.training.loop import autocast_context
    from metricnet_data.training.model_setup import build_model
    from metricnet_data.training.run_data import action_stats_of, epoch_batches, make_loader
    from metricnet_data.training.distributed import Dist

    tk = training_of(kind)
    bs = int(cfg["train"]["batch_size"])
    batches = list(make_loader(train_ds, epoch_batches(len(train_ds), bs, 0, 0, Dist())[:steps + 1], 0, 0, 0,
                               False))
    stats = action_stats_of(train_ds) if tk.normalises_actions else None
    amp = autocast_context(torch.device("cpu"), cfg["train"], say=lambda m: None)
    noise = float(cfg["train"].get("waypoint_noise") or 0.0)

    def make(compiled: bool):
        torch.manual_seed(0)
        model = build_model(kind, cfg, stats).train()
        net = tk.compile_for_training(model, {"dynamic": False}, []) if compiled else model
        opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4, fused=True)
        gen = torch.Generator().manual_seed(0)

        def step(b):
            with amp():
                loss, _ = tk.model.loss(net, model, b, gen, True, waypoint_noise=noise)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        return step

    runs = {"eager": make(False), "compiled": make(True)}
    first = {}
    for k, f in runs.items():
        t0 = time.perf_counter()
        f(batches[0])
        first[k] = time.perf_counter() - t0
    best = {k: float("inf") for k in runs}
    for _ in range(repeats):
        for k, f in runs.items():
            t0 = time.perf_counter()
            for b in batches[1:]:
                f(b)
            best[k] = min(best[k], time.perf_counter() - t0)
    return {"eager": steps * bs / best["eager"], "compiled": steps * bs / best["compiled"],
            "compile_s": first["compiled"] - first["eager"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--recipes", default="nomad-cpu,flownav-cpu,scalenet-cpu")
    ap.add_argument("--data-policy", required=True)
    ap.add_argument("--data-scalenet", required=True)
    ap.add_argument("--samples", type=int, default=6400)
    ap.add_argument("--epochs", type=int, default=1)
    ap.add_argument("--eval-batches", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--demo-steps", default="2073,2073,1428", help="the demo's steps of each recipe, in order")
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--steady-steps", type=int, default=10, help="batches of the in-memory step comparison")
    ap.add_argument("--steady-repeats", type=int, default=5)
    ap.add_argument("--steady-only", action="store_true", help="only the in-memory step comparison")
    a = ap.parse_args()
    work = Path(a.workdir or tempfile.mkdtemp(prefix="train-compile-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, load average {os.getloadavg()}")
    for name, demo_steps in zip(a.recipes.split(","), [int(x) for x in a.demo_steps.split(",")]):
        kind = name.split("-")[0]
        data = a.data_scalenet if kind == "scalenet" else a.data_policy
        cfg = resolve_config(kind, name, {"train": {"epochs": a.epochs, "eval_max_batches": a.eval_batches}})
        cfg = dict(cfg, train=dict(cfg["train"], warmup_epochs=min(float(cfg["train"]["warmup_epochs"]), 0.25)))
        fspec = prepare_features([data], cfg, say=lambda m: None)
        tr, te = build_datasets(kind, [data], cfg, fspec)
        datasets = (Slice(tr, a.samples), te)
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = str(work / f"inductor-{name}-steady")
        st = steady_rates(kind, cfg, datasets[0], a.steady_steps, a.steady_repeats)
        print(f"{name} step alone, batches in memory: eager {st['eager']:.0f}, compiled {st['compiled']:.0f} "
              f"samples/s ({st['compiled'] / st['eager']:.2f}x), compile {st['compile_s']:.1f} s; load "
              f"{os.getloadavg()[0]:.2f}", flush=True)
        if a.steady_only:
            continue
        best: dict[str, dict] = {}
        for r in range(a.repeats):
            cache = work / f"inductor-{name}-{r}"
            shutil.rmtree(cache, ignore_errors=True)
            for label, mode, cdir in (("eager", "none", None), ("compiled, cold", "default", cache),
                                      ("compiled, warm", "default", cache)):
                out = work / f"{name}-{label.replace(', ', '-')}-{r}"
                shutil.rmtree(out, ignore_errors=True)
                res = one_run(kind, cfg, datasets, out, mode, cdir)
                print(f"{name} {label}: {res['total_s']:.1f} s in all, first step {res['first_step_s']:.1f} s, "
                      f"steady {res['steady_samples_s']:.0f} samples/s over {res['steps']} steps; "
                      f"load {os.getloadavg()[0]:.2f}; {' | '.join(res['notes'])}", flush=True)
                if label not in best or res["total_s"] < best[label]["total_s"]:
                    best[label] = res
        e = best["eager"]
        for label in ("compiled, cold", "compiled, warm"):
            c = best[label]
            ce = e["total_s"] / c["total_s"]
            extra = c["first_step_s"] - e["first_step_s"]
            demo_e = demo_steps * int(cfg["train"]["batch_size"]) / e["steady_samples_s"]
            demo_c = extra + demo_steps * int(cfg["train"]["batch_size"]) / c["steady_samples_s"]
            print(f"{name} eager / {label}: end to end {ce:.2f}x on {e['steps']} steps; steady state "
                  f"{c['steady_samples_s'] / e['steady_samples_s']:.2f}x; compile {extra:.1f} s; at the demo's "
                  f"{demo_steps} steps {demo_e / demo_c:.2f}x", flush=True)


if __name__ == "__main__":
    main()
