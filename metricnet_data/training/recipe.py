"""Training recipes: the model kinds, the defaults of a recipe's ``train`` section and ``resolve_config`` (a recipe
file or name plus overrides to the full configuration a run records)."""

from __future__ import annotations

from pathlib import Path

from ..config import deep_merge, load_recipe


KINDS = ("scalenet", "nomad", "flownav")


DEFAULT_RECIPES = {"scalenet": "scalenet", "nomad": "nomad", "flownav": "flownav"}


TRAIN_DEFAULTS = {
    "epochs": 1,
    "batch_size": 32,
    "lr": 1e-4,
    "weight_decay": 0.01,
    "warmup_epochs": 0,
    "min_lr_ratio": 0.0,
    "seed": 0,
    "grad_clip": None,
    "checkpoint_every_steps": 0,  # 0: only at the end of each epoch
    "keep_checkpoints": 3,
    "deterministic": False,
    "amp": True,  # bf16 autocast, CUDA only
    "compile": True,  # torch.compile, CUDA only
    "log_every_steps": 10,
    "eval_batch_size": None,
    "eval_max_batches": None,
    "init_head_bias_to_mean": True,  # MetricNet: start the head at the training-set mean phi
    # MetricNet: Gaussian noise on the normalised input waypoints while training, its sigma drawn per sample
    # from U(0, waypoint_noise) (mean step 1 units). A policy's waypoints are not a recorded path: without it the
    # network reads the scale off the path's fine texture (docs/experiments.md). 0 = off.
    "waypoint_noise": 0.0,
    "workers": 0,
}


def resolve_config(kind: str, config: str | Path | None = None, overrides: dict | None = None) -> dict:
    if kind not in KINDS:
        raise ValueError(f"unknown model kind {kind!r}; choose one of {', '.join(KINDS)}")
    cfg = load_recipe(config or DEFAULT_RECIPES[kind])
    cfg = deep_merge(cfg, overrides or {})
    got = cfg.get("kind", kind)
    if got != kind:
        raise ValueError(f"recipe {config} is for {got!r}, not {kind!r}; pass a {kind} recipe with --config")
    cfg["kind"] = kind
    cfg["train"] = deep_merge(TRAIN_DEFAULTS, cfg.get("train") or {})
    cfg.setdefault("model", {})
    cfg.setdefault("data", {})
    return cfg
