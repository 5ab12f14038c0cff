"""``metricnet-data train scalenet | nomad | flownav``.

Multi-GPU: ``torchrun --nproc_per_node 4 -m metricnet_data.cli.main train scalenet --data D --out RUN
--device cuda`` (the WORLD_SIZE/RANK/LOCAL_RANK variables torchrun sets switch on DistributedDataParallel;
``train.batch_size`` is the global batch; rank 0 writes the run folder).
"""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional

import typer

from .common import fail, parse_sets, user_errors

train_app = typer.Typer(
    help="Train MetricNet (scalenet), NoMaD or FlowNav on format-v1 datasets.", no_args_is_help=True
)

_DATA = typer.Option(None, "--data", help="Dataset folder (format v1); repeat for several. With --resume: "
                                          "default the run's own datasets.")
_OUT = typer.Option(..., "--out", help="Run folder: config, TensorBoard logs, checkpoints, metrics.jsonl.")
_CONFIG = typer.Option(None, "--config", help="Recipe YAML or name in train/ (default: the paper recipe).")
_SET = typer.Option(None, "--set", help="Override a recipe key, e.g. --set train.epochs=3 (repeatable).")
_RESUME = typer.Option(False, "--resume", help="Continue the run in --out exactly where its last checkpoint ended.")
_EFF = typer.Option(None, "--weights-effnet", help="ImageNet EfficientNet-B0 state dict (efficientnet-pytorch names). "
                                                    "Without one, --set model.encoder=lite0 trains EfficientNet-Lite0 "
                                                    "from the ImageNet weights installed with the package.")
_DEPTH = typer.Option(
    None, "--weights-depth", help="depth_anything_v2_vits.pth (original keys) or a transformers folder (safetensors)."
)
_WORKERS = typer.Option(None, "--workers", help="Data-loader worker processes (default: the recipe's).")
_DEVICE = typer.Option("cpu", "--device", help="cpu or cuda.")


def _run(kind, data, out, config, sets, resume, weights_effnet, weights_depth, workers, device):
    import warnings

    from ..models.io.weights import WeightsError
    from ..progress import console
    from ..models.io.checkpoint import CheckpointError
    from ..training.recipe import resolve_config
    from ..training.loop import train

    if device not in ("cpu", "cuda") and not device.startswith("cuda:"):
        fail(f"--device must be cpu or cuda, got {device!r}")
    if not data:
        recorded = Path(out) / "config.yaml"
        if not resume:
            fail("--data is required: pass the dataset folder(s) to train on")
        if not recorded.is_file():
            fail(f"{out}: no config.yaml, so nothing to resume; start a run with --data")
        from ..core.untrusted import yaml_file

        roots = yaml_file(recorded, what="run configuration").get("data_roots") or []
        if not isinstance(roots, list) or not all(isinstance(d, str) for d in roots):
            fail(f"{recorded}: data_roots must be a list of folder names")
        data = [Path(d) for d in roots]
        if not data:
            fail(f"{recorded}: records no datasets; pass --data")
    for d in data:
        if not Path(d).is_dir():
            fail(f"{d}: no such dataset folder (--data)")
    if Path(out).exists() and not Path(out).is_dir():
        fail(f"--out {out} is an existing file, not a run folder; choose a folder path")
    overrides = parse_sets(sets)
    if workers is not None:
        if workers < 0:
            fail(f"--workers must be 0 (load in the main process) or more, got {workers}")
        overrides.setdefault("train", {})["workers"] = int(workers)
    cfg = resolve_config(kind, config, overrides)

    def say(msg: str) -> None:
        console.print(msg, highlight=False)

    def show_warning(message, category, filename, lineno, file=None, line=None):
        console.print(f"[yellow]warning:[/yellow] {message}", highlight=False)

    old = warnings.showwarning
    warnings.showwarning = show_warning
    try:
        res = train(kind, [str(d) for d in data], out, cfg, resume=resume, weights_effnet=weights_effnet,
                    weights_depth=weights_depth, device=device, say=say)
    except (WeightsError, CheckpointError) as e:
        fail(str(e))
    finally:
        warnings.showwarning = old
        _end_process_group()
    if res.checkpoint is not None:
        say(f"done: {res.step} steps; last checkpoint {res.checkpoint}")


def _end_process_group() -> None:
    """Under torchrun: leave the process group cleanly (no 'destroy_process_group() was not called' warning)."""
    import torch.distributed as tdist

    if tdist.is_available() and tdist.is_initialized():
        tdist.destroy_process_group()


def _command(kind: str, doc: str):
    @user_errors
    def cmd(
        data: Optional[List[Path]] = _DATA,
        out: Path = _OUT,
        config: Optional[str] = _CONFIG,
        sets: Optional[List[str]] = _SET,
        resume: bool = _RESUME,
        weights_effnet: Optional[Path] = _EFF,
        weights_depth: Optional[Path] = _DEPTH,
        workers: Optional[int] = _WORKERS,
        device: str = _DEVICE,
    ):
        _run(kind, data, out, config, sets, resume, weights_effnet, weights_depth, workers, device)

    cmd.__doc__ = doc
    cmd.__name__ = kind
    return cmd


for _name, _doc in (("scalenet", "MetricNet: the metric scale phi of normalised trajectories (train/scalenet.yaml)."),
                   ("nomad", "NoMaD: goal-masked diffusion policy (train/nomad.yaml)."),
                   ("flownav", "FlowNav: flow-matching policy with a depth token (train/flownav.yaml).")):
    train_app.command(_name)(_command(_name, _doc))


def register(app: typer.Typer) -> None:
    app.add_typer(train_app, name="train")
