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
    name = config or DEFAULT_RECIPES[kind]
    cfg = load_recipe(name)
    cfg = deep_merge(cfg, overrides or {})
    got = cfg.get("kind", kind)
    if got != kind:
        raise ValueError(f"recipe {config} is for {got!r}, not {kind!r}; pass a {kind} recipe with --config")
    check_recipe(kind, cfg, f"recipe {name}" + (" with --set" if overrides else ""))
    cfg["kind"] = kind
    cfg["train"] = deep_merge(TRAIN_DEFAULTS, cfg.get("train") or {})
    cfg.setdefault("model", {})
    cfg.setdefault("data", {})
    return cfg


RECIPE_SECTIONS = ("kind", "model", "data", "train", "baselines")
TRAIN_EXTRA = {"init_from": "", "ddp_find_unused": False, "sync_batchnorm": False}  # read when present


def check_recipe(kind: str, cfg: dict, where: str) -> None:
    """A recipe (file and ``--set`` merged) checked against the one settings schema (``core.settings``): known
    sections, each a mapping; ``train`` keys known, typed and bounded; the model section as the model's config
    reads it. ``ValueError`` naming the recipe and the key."""
    from ..core.settings import check_free, check_section

    unknown = sorted(set(cfg) - set(RECIPE_SECTIONS))
    if unknown:
        raise ValueError(f"{where}: unknown section(s) {unknown} (a recipe has {', '.join(RECIPE_SECTIONS)})")
    for sec in ("model", "data", "train", "baselines"):
        if cfg.get(sec) is not None and not isinstance(cfg[sec], dict):
            raise ValueError(f"{where}: {sec} must be a mapping of settings (got {repr(cfg[sec])[:60]})")
    check_section(cfg.get("train") or {}, {**TRAIN_DEFAULTS, "warmup_epochs": 0.0}, "train", file=where,
                  extra=TRAIN_EXTRA)
    check_free("data", cfg.get("data") or {}, file=where)
    check_free("baselines", cfg.get("baselines") or {}, file=where)
    model = dict(cfg.get("model") or {})
    try:
        if kind == "scalenet":
            from ..models.metricnet.model import MetricNetConfig

            MetricNetConfig.from_dict(model)
        else:
            from ..models.nomad.model import PolicyConfig

            PolicyConfig.from_dict(model)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from None
