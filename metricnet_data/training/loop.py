"""One training loop for MetricNet (``scalenet``), NoMaD (``nomad``) and FlowNav (``flownav``).

Reproducibility: the data order of epoch e is a permutation drawn from ``seed`` and e alone; the training
randomness of the policies (goal masking, noise, diffusion steps / flow times) comes from one generator whose
state is checkpointed, and so are the global torch / numpy / python RNGs (dropout). ``resume`` restores all of
it and skips the batches of the interrupted epoch already done, so an interrupted-and-resumed run ends with the
same weights as an uninterrupted one (exactly on CPU with ``deterministic: true`` and ``workers: 0``; with
loader workers the loaders' own per-sample randomness, if any, is seeded per epoch but not per batch).

Learning rate: AdamW, linear warm-up over ``warmup_epochs`` then cosine decay to ``min_lr_ratio * lr``, stepped
once per optimiser step. On CUDA: bf16 autocast and ``torch.compile`` (switch off with ``amp: false`` /
``compile: false``). On CPU: bf16 autocast of the forward with ``autocast: bf16`` on a CPU with native bf16
(the CPU recipes; fp32 weights, optimiser and EMA), and with ``cpu_compile`` the training forward's network
compiled by TorchInductor (training/compile.py). Multi-GPU:
``torchrun --nproc_per_node N -m metricnet_data.cli.main train scalenet ...``; the ``WORLD_SIZE``/``RANK``/
``LOCAL_RANK`` variables switch on DistributedDataParallel, each rank takes every N-th sample of the epoch's
permutation and ``batch_size`` stays the global batch; rank 0 alone writes the run.

This module is the loop itself (``train``: steps, checkpoints, resume, logs). Its parts: ``recipe`` (kinds,
defaults, ``resolve_config``), ``run_data`` (batches, loaders, datasets, data statistics), ``model_setup``
(model, pretrained files, LR schedule), ``rng`` (checkpointed random state), ``metrics`` (test-split metrics
and baselines), ``distributed`` (``Dist``, DDP).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import time
import warnings
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import torch
import yaml

from ..core.untrusted import yaml_file

from ..core.labels import PHI_DEFINITION
from ..core.robot import CONSTANT_PHI
from ..models.io import checkpoint as ckpt
from ..progress import bar as progress_bar
from .distributed import Dist, init_distributed
from .kinds import training_of
from .metrics import to_device
from .model_setup import build_model, load_pretrained, lr_lambda_factory
from .recipe import Recipe
from .rng import rng_state, seed_everything, set_rng_state
from .run_data import (
    action_stats_of, build_datasets, dataset_cards, epoch_batches, label_phis, make_loader, observation_spec,
    prepare_features,
)

log = logging.getLogger("metricnet_data.training")


@dataclass
class RunResult:
    run: Path
    checkpoint: Path
    metrics: list[dict] = field(default_factory=list)
    step: int = 0


class Interrupted(Exception):
    """Raised by an ``on_step`` callback to simulate an interrupt (tests)."""


# ----------------------------------------------------------------------------------------------- configuration


# ----------------------------------------------------------------------------------------------- distributed


# ----------------------------------------------------------------------------------------------- data


# ----------------------------------------------------------------------------------------------- models


# ----------------------------------------------------------------------------------------------- RNG state


# ----------------------------------------------------------------------------------------------- evaluation


# ----------------------------------------------------------------------------------------------- the loop
def train(kind: str, data: list[str], out: str | Path, cfg: dict, *args, **kw) -> RunResult:
    """Train ``kind`` on the datasets ``data`` into the run folder ``out`` (see :func:`_train`), holding the run
    folder's lock (the ingest lock, :class:`FolderLock`): a second training into the same ``--out`` is refused.
    ``cfg`` is checked first (:class:`Recipe`), as the command line checks it."""
    from ..store.layout import FolderLock

    Recipe.from_dict(kind, cfg, "the recipe given to train()")  # the checks the command line applies
    if int(os.environ.get("RANK", "0") or 0) != 0:  # ranks > 0 never write the run folder
        return _train(kind, data, out, cfg, *args, **kw)
    with FolderLock(Path(out) / ".lock"):
        return _train(kind, data, out, cfg, *args, **kw)


def _train(
    kind: str,
    data: list[str],
    out: str | Path,
    cfg: dict,
    resume: bool = False,
    weights_effnet: str | None = None,
    weights_depth: str | None = None,
    device: str = "cpu",
    datasets: tuple | None = None,
    on_step: Callable[[int], None] | None = None,
    say: Callable[[str], None] = print,
) -> RunResult:
    """Train ``kind`` on the datasets ``data`` into the run folder ``out`` with the resolved recipe ``cfg``."""
    tk = training_of(kind)
    mk = tk.model
    run = Path(out)
    tc = cfg["train"]
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("--device cuda asked for, but torch sees no CUDA device; use --device cpu")
    dist = init_distributed(device)
    if dist.world > 1 and device.startswith("cuda"):
        device = f"cuda:{dist.local_rank}"
    dev = torch.device(device)
    on_cuda = dev.type == "cuda"

    # -- the run folder
    init_folder = None
    if not resume:
        from .finetune import resolve_init


        cfg, init_folder = resolve_init(kind, cfg)  # train.init_from: fine-tune from a run folder
        tc = cfg["train"]
    if resume:  # every rank resumes exactly the recorded recipe (not only the rank that writes the run)
        if ckpt.read_meta(ckpt.latest_checkpoint(run)).imported:  # fails early with a clear message
            raise ValueError(f"{run}: an imported checkpoint has no training state to resume; fine-tune it "
                             f"instead: train {kind} --config {kind}-finetune --set train.init_from={run} "
                             "--data DATASET --out NEW_RUN")
        old = yaml_file(run / "config.yaml", what="run configuration") if (run / "config.yaml").is_file() else None
        if old is not None:
            cfg = old
            tc = cfg["train"]
    if dist.main:
        if not resume and (run / ckpt.LAST).exists():
            raise ValueError(f"{run}: already holds a run (found {run / ckpt.LAST}); pass --resume to continue it "
                             "or choose another --out")
        run.mkdir(parents=True, exist_ok=True)
        record = dict(cfg, data_roots=[str(d) for d in data])
        if not resume:
            (run / "config.yaml").write_text(yaml.safe_dump(record, sort_keys=False))

    seed = int(tc["seed"])
    if tc["deterministic"]:
        torch.use_deterministic_algorithms(True, warn_only=False)
        if on_cuda:
            os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
            torch.backends.cudnn.benchmark = False
    seed_everything(seed + dist.rank)

    # -- data
    fspec = None
    if datasets is None:  # rank 0 builds a missing feature cache, the other ranks wait for it, then all read it
        if dist.main:
            fspec = prepare_features([str(d) for d in data], cfg, say=say)
        if dist.world > 1:
            import torch.distributed as tdist

            tdist.barrier()
            if not dist.main:
                fspec = prepare_features([str(d) for d in data], cfg, say=lambda _m: None)
    train_ds, test_ds = datasets if datasets is not None else build_datasets(kind, data, cfg, fspec)
    if fspec is None and datasets is not None:
        fspec = getattr(datasets[0], "features", None)
    if len(train_ds) == 0:
        raise ValueError(f"{', '.join(map(str, data))}: no training segments for {kind}")
    action_stats = action_stats_of(train_ds) if tk.normalises_actions else None

    # -- model
    torch.manual_seed(seed)  # the same initial weights on every rank
    model = build_model(kind, cfg, action_stats).to(dev)
    prov = {} if resume else load_pretrained(model, kind, weights_effnet, weights_depth, say=say,
                                             init_from=init_folder is not None)
    if init_folder is not None:
        from .finetune import load_init

        prov = load_init(model, init_folder, prov)
        say(f"starting from the weights of {init_folder}")
    phis = label_phis(train_ds) if tk.tracks_phi else None
    train_mean_phi = float(phis.mean()) if phis is not None and phis.size else None
    if tk.tracks_phi and train_mean_phi is not None and tc["init_head_bias_to_mean"] and not resume:
        model.set_output_bias_mm(train_mean_phi * 1000.0)

    params = [p for p in model.parameters() if p.requires_grad]
    # the fused kernel: one pass over every parameter (on CPU 2.6 ms a step against 12 ms for the per-tensor loop
    # at the policies' 2.4 M parameters); deterministic like the loop
    fused = dev.type in ("cpu", "cuda") and all(p.device.type == dev.type for p in params)
    opt = torch.optim.AdamW(params, lr=float(tc["lr"]), weight_decay=float(tc["weight_decay"]), fused=fused or None)
    batches0 = epoch_batches(len(train_ds), int(tc["batch_size"]), seed, 0, dist, dataset=train_ds)
    steps_per_epoch = len(batches0)
    if steps_per_epoch == 0:
        raise ValueError(f"too few training samples ({len(train_ds)}) for a batch")
    epochs = int(tc["epochs"])
    total = epochs * steps_per_epoch
    warm = int(round(float(tc["warmup_epochs"]) * steps_per_epoch))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lr_lambda_factory(total, warm, float(tc["min_lr_ratio"])))
    ema = None
    if mk.ema:
        from .ema import EMA

        ema = EMA(model, power=float(model.cfg.ema_power), max_decay=float(model.cfg.ema_max_decay))
    gen = torch.Generator(device=dev).manual_seed(seed * 31 + 17 + dist.rank)

    step, epoch, batch_in_epoch, mean_acc = 0, 0, 0, [0.0, 0]
    metrics_lines = 0
    if resume:
        folder = ckpt.latest_checkpoint(run)
        meta = ckpt.read_meta(folder)
        model.load_state_dict(ckpt.read_weights(folder), strict=True)
        state = ckpt.read_state(folder)
        try:
            opt.load_state_dict(state["optimizer"])
            sched.load_state_dict(state["scheduler"])
        except (KeyError, TypeError, ValueError, RuntimeError, IndexError) as e:
            raise ckpt.CheckpointError(f"{folder / 'state.pt'}: its optimizer or scheduler state does not fit this "
                                       f"model ({type(e).__name__}); resume from another checkpoint") from None
        if ema is not None:
            ema.model.load_state_dict(ckpt.read_weights(folder, ema=True), strict=True)
            ema.steps = int(state["ema_steps"])
        step, epoch, batch_in_epoch = int(state["step"]), int(state["epoch"]), int(state["batch_in_epoch"])
        mean_acc = [float(state["phi_sum"]), int(state["phi_count"])]
        if state.get("train_mean_phi") is not None:
            train_mean_phi = float(state["train_mean_phi"])
        metrics_lines = int(state["metrics_lines"])
        prov = meta.weights
        ranks = state.get("rng_ranks")
        if dist.world > 1 and ranks is not None and len(ranks) == dist.world:
            set_rng_state(ranks[dist.rank], gen)  # each rank continues its own random streams
        else:
            if dist.world > 1 or ranks is not None:
                warnings.warn(f"{folder}: written by {len(ranks or [0])} rank(s), resumed on {dist.world}: "
                              "training goes on, but not bit-for-bit as an uninterrupted run", UserWarning)
            set_rng_state(state["rng"], gen)
        if int(state["data_seed"]) != seed or int(state["steps_per_epoch"]) != steps_per_epoch:
            raise ValueError(f"{folder}: the data changed since this checkpoint (steps per epoch "
                             f"{state['steps_per_epoch']} -> {steps_per_epoch}); resume needs the same datasets")
        if dist.main:
            _truncate_lines(run / "metrics.jsonl", metrics_lines)
        say(f"resuming {run} at epoch {epoch} step {step} from {folder.name}")

    # -- precision (CUDA: train.amp; CPU: train.autocast) and compilation (CUDA: train.compile; CPU: train.cpu_compile)
    amp_ctx = autocast_context(dev, tc, say if dist.main else (lambda _m: None))
    # the test split is scored at the precision the model is used at: `eval scalenet`, `eval sim` and the handles
    # run a CPU checkpoint in fp32, so a CPU run's bf16 autocast covers training only (its figures are then the ones
    # `eval scalenet` gives); on CUDA the test forward keeps train.amp, as inference there does
    eval_ctx = amp_ctx if on_cuda else contextlib.nullcontext
    if on_cuda and bool(tc["compile"]):
        mk.compile(model)
    comp = None  # train.cpu_compile: the compiled training network (training/compile.py)
    cpu_mode = tc.get("cpu_compile", "none")
    if dev.type == "cpu" and cpu_mode != "none":
        if dist.world > 1:
            say("note: train.cpu_compile is not applied with several processes: training eagerly")
        else:
            from .compile import compiled_training

            comp = compiled_training(model, tk, cpu_mode, say if dist.main else (lambda _m: None))

    wp_noise = float(tc.get("waypoint_noise") or 0.0)
    aux_depth = float(getattr(model.cfg, "aux_depth", 0.0) or 0.0)

    def batch_loss(net, batch, train: bool = True):
        """(loss, logged parts) of one device batch through ``net`` (the model, or its DDP wrapper)."""
        with amp_ctx():
            return mk.loss(net, model, batch, gen, train, waypoint_noise=wp_noise)

    fwd = model if comp is None else comp.net
    if dist.world > 1:
        from .distributed import wrap_model

        def probe():
            first = epoch_batches(len(train_ds), int(tc["batch_size"]), seed, 0, dist, dataset=train_ds)[:1]
            return batch_loss(model, to_device(next(iter(make_loader(train_ds, first, 0, seed, epoch, False))),
                                               dev))[0]

        fwd = wrap_model(model, dev, probe=probe, generators=[gen], find_unused=tc.get("ddp_find_unused", "auto"),
                         sync_bn=bool(tc.get("sync_batchnorm", True)), say=say)

    writer = None
    if dist.main:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(str(run / "tb"), purge_step=step if resume else None)

    meta_base = dict(
        kind=kind,
        model=model.cfg.to_dict(),
        recipe=cfg,
        datasets=dataset_cards([str(d) for d in data]),
        labels={"horizon": int(model.cfg.horizon), "phi_definition": PHI_DEFINITION,
                "waypoints": "local frame of the current pose (x forward, y left), divided by phi_gt (mean step 1)"},
        preprocessing=mk.preprocessing(model.cfg),
        weights=prov,
        observations=observation_spec([str(d) for d in data]),
        features=None if fspec is None else dict(fspec.to_dict(), key=fspec.key),
        **mk.meta_fields(action_stats),
    )

    workers = int(tc.get("workers") or 0)
    eval_bs = int(tc["eval_batch_size"] or tc["batch_size"])
    constant_phi = float((cfg.get("baselines") or {}).get("constant_phi", CONSTANT_PHI))
    history: list[dict] = []
    model.train()
    last_folder = None

    def save(epoch_next: int, batch_next: int, epoch_metrics: dict | None = None):
        rng_ranks = None
        if dist.world > 1:
            from .distributed import gather_objects

            rng_ranks = gather_objects(rng_state(gen))  # every rank takes part; rank 0 alone writes
        if dist.main:
            _write(epoch_next, batch_next, epoch_metrics, rng_ranks)
        if dist.world > 1:  # no rank goes on (or stops) before the checkpoint is on disk, so that a resume right
            import torch.distributed as tdist  # after finds the same latest checkpoint on every rank

            tdist.barrier()

    def _write(epoch_next: int, batch_next: int, epoch_metrics: dict | None, rng_ranks):
        nonlocal last_folder
        # the wall-clock epoch time stays in metrics.jsonl: a checkpoint's bytes depend on the inputs and seed only
        last = None if epoch_metrics is None else {k: v for k, v in epoch_metrics.items() if k != "epoch_seconds"}
        meta = ckpt.CheckpointMeta(**meta_base, step=step, epoch=epoch_next, train_mean_phi=train_mean_phi,
                                   constant_phi=constant_phi, last_metrics=last)
        state = {
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "rng": rng_state(gen),
            "step": step,
            "epoch": epoch_next,
            "batch_in_epoch": batch_next,
            "data_seed": seed,
            "steps_per_epoch": steps_per_epoch,
            "phi_sum": mean_acc[0],
            "phi_count": mean_acc[1],
            "train_mean_phi": train_mean_phi,
            "metrics_lines": metrics_lines,
            "ema_steps": ema.steps if ema is not None else 0,
        }
        if rng_ranks is not None:
            state["rng_ranks"] = rng_ranks
        last_folder = ckpt.save_checkpoint(
            run, step, model.state_dict(), meta, state,
            ema_weights=ema.model.state_dict() if ema is not None else None, keep=int(tc["keep_checkpoints"]))

    def backward(net, batch):
        """The loss of ``batch`` through ``net`` and its gradients (the step before the optimiser's)."""
        loss, parts = batch_loss(net, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if tc["grad_clip"]:
            torch.nn.utils.clip_grad_norm_(params, float(tc["grad_clip"]))
        return loss, parts

    every = int(tc["checkpoint_every_steps"] or 0)
    t_epoch = time.time()
    while epoch < epochs:
        batches = epoch_batches(len(train_ds), int(tc["batch_size"]), seed, epoch, dist,
                                dataset=train_ds)[batch_in_epoch:]
        if hasattr(train_ds, "set_epoch"):  # the epoch's per-sample draws (goals, negatives, mirror): new each
            train_ds.set_epoch(epoch)       # epoch, fixed by (seed, epoch, sample), so a resume redraws them exactly
        loader = make_loader(train_ds, batches, workers, seed, epoch, on_cuda)
        run_loss, run_n = 0.0, 0
        part_sums: dict[str, float] = {}
        with (progress_bar(f"{kind} epoch {epoch + 1}/{epochs}", len(batches)) if dist.main
              else nullcontext(None)) as pbar:
            for batch in loader:
                batch = to_device(batch, dev)
                if comp is not None and not comp.started:  # the first step, which compiles
                    from .compile import first_step

                    loss, parts = first_step(comp, lambda net: backward(net, batch), say if dist.main else
                                             (lambda _m: None), generators=(gen,))
                    fwd = comp.net
                else:
                    loss, parts = backward(fwd, batch)
                opt.step()
                sched.step()
                if ema is not None:
                    ema.update(model)
                step += 1
                batch_in_epoch += 1
                if tk.tracks_phi and train_mean_phi is None and epoch == 0:
                    s_phi, n_phi = _reduce(dist, [float(batch["phi"].double().sum()), batch["phi"].numel()], dev)
                    mean_acc[0] += s_phi
                    mean_acc[1] += int(n_phi)
                lv = float(loss.detach())
                run_loss += lv
                run_n += 1
                if tk.logs_train_parts:  # MetricNet's auxiliary depth loss (the policies log theirs at test)
                    for k, v in parts.items():
                        part_sums[k] = part_sums.get(k, 0.0) + v
                if writer is not None and (step % max(1, int(tc["log_every_steps"])) == 0 or step == 1):
                    writer.add_scalar("train/loss", lv, step)
                    writer.add_scalar("train/lr", sched.get_last_lr()[0], step)
                    for k, v in parts.items():
                        writer.add_scalar(f"train/{k}", v, step)
                if every and step % every == 0 and batch_in_epoch < steps_per_epoch:
                    save(epoch, batch_in_epoch)
                if pbar is not None:
                    pbar.advance()
                if on_step is not None:
                    on_step(step)
        # -- end of epoch: test metrics, then checkpoint
        if tk.tracks_phi and train_mean_phi is None and mean_acc[1]:
            train_mean_phi = mean_acc[0] / mean_acc[1]
        dt = time.time() - t_epoch
        keys = sorted(part_sums)
        run_loss, run_n, *sums = _reduce(dist, [run_loss, run_n, *(part_sums[k] for k in keys)], dev)  # every rank's
        m = {"epoch": epoch + 1, "step": step, "train_loss": run_loss / max(1, run_n), "lr": sched.get_last_lr()[0],
             "epoch_seconds": dt}
        m.update({f"train_{k}": v / max(1, run_n) for k, v in zip(keys, sums)})
        if dist.main and aux_depth and epoch == 0 and m.get("train_depth_loss") == 0.0:
            say("warning: model.aux_depth is on, but no training frame has depth (real recordings carry none; "
                "synthetic ones do): the depth target trained nothing")
        if dist.main and test_ds is not None and len(test_ds):
            tb = epoch_batches(len(test_ds), eval_bs, seed, 0, Dist(), shuffle=False)
            if tc["eval_max_batches"]:
                tb = tb[: int(tc["eval_max_batches"])]
            tl = make_loader(test_ds, tb, workers, seed, 10_000 + epoch, on_cuda)
            m.update(tk.evaluate(model, ema.model if ema is not None else None, tl, dev, seed, train_mean_phi,
                                 constant_phi, eval_ctx, run))
        if dist.main:
            with open(run / "metrics.jsonl", "a") as f:
                f.write(json.dumps(m, sort_keys=True) + "\n")
            metrics_lines += 1
            for k, v in m.items():
                if isinstance(v, (int, float)) and k not in ("epoch", "step"):
                    writer.add_scalar(f"epoch/{k}", v, step)
            say(_epoch_line(m))
        history.append(m)
        epoch += 1
        batch_in_epoch = 0
        save(epoch, 0, m)
        t_epoch = time.time()
    if writer is not None:
        writer.close()
    if last_folder is None and dist.main:
        last_folder = ckpt.latest_checkpoint(run)
    return RunResult(run=run, checkpoint=last_folder, metrics=history, step=step)


def autocast_context(dev: torch.device, tc: dict, say: Callable[[str], None]) -> Callable:
    """The context the forward passes run in: bf16 autocast on CUDA with ``train.amp``, on CPU with
    ``train.autocast: bf16`` where the CPU has native bf16 (elsewhere fp32, with a note: emulated bf16 is
    slower than fp32); otherwise no autocast."""
    from .recipe import cpu_has_native_bf16

    if dev.type == "cuda":
        if bool(tc["amp"]):
            return lambda: torch.autocast("cuda", dtype=torch.bfloat16)
        return nullcontext
    if dev.type == "cpu" and tc.get("autocast", "none") == "bf16":
        if cpu_has_native_bf16():
            return lambda: torch.autocast("cpu", dtype=torch.bfloat16)
        say("note: train.autocast is bf16, but this CPU has no native bf16 (AVX-512 BF16 or AMX): training in fp32")
    return nullcontext


def _reduce(dist: Dist, values: list, device) -> list:
    """Sums over the ranks (the values themselves in one process)."""
    if dist.world <= 1:
        return values
    from .distributed import all_reduce_sum

    return all_reduce_sum(values, device)


def _truncate_lines(path: Path, keep: int) -> None:
    if not path.is_file():
        return
    lines = path.read_text().splitlines(keepends=True)
    if len(lines) > keep:
        path.write_text("".join(lines[:keep]))


def _epoch_line(m: dict) -> str:
    if "mae_m" in m:
        aux = f" (depth aux {m['train_depth_loss']:.3g})" if "train_depth_loss" in m else ""
        return (f"epoch {m['epoch']} step {m['step']}: loss {m['train_loss']:.4g}{aux}, test MAE {m['mae_m']:.4f} m "
                f"(rel {m['rel_err']:.3f}); mean-phi baseline {m['baseline_mean_mae_m']:.4f} m, "
                f"constant {m['baseline_constant_phi']} m baseline {m['baseline_constant_mae_m']:.4f} m")
    if "test_loss" in m:
        return (f"epoch {m['epoch']} step {m['step']}: loss {m['train_loss']:.4g}, test loss {m['test_loss']:.4g} "
                f"(action {m['test_action_loss']:.4g}, distance {m['test_dist_loss']:.4g}, "
                f"distance accuracy {m['test_dist_accuracy']:.3f})")
    return f"epoch {m['epoch']} step {m['step']}: loss {m['train_loss']:.4g}"
