"""Training recipes: the defaults of a recipe's ``train`` section, the one recipe check (:func:`check_recipe`, which
``train()`` applies as the command line does) and :func:`resolve_recipe` / :func:`resolve_config` (a recipe file
or name plus ``--set`` overrides to the full configuration a run records).

A recipe is a mapping with the sections ``kind``, ``model`` (the model kind's config), ``data``, ``train`` and
``baselines``. The default recipe of a kind is ``train/<kind>.yaml`` (the paper's settings).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from ..config import TRAIN_DIR, deep_merge, load_recipe, load_yaml
from ..models.kinds import kind_of
from .kinds import TRAINING, training_of

KINDS = tuple(TRAINING)
"""The kinds a recipe trains."""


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
    # CPU: "bf16" runs the forward (and the test-split forward) under torch.autocast("cpu", bfloat16) on a CPU
    # with native bf16 (AVX-512 BF16 or AMX; elsewhere the run stays fp32 and says so); "none": fp32 throughout.
    # The weights, the optimiser and the EMA stay fp32 either way.
    "autocast": "none",
    # CPU: "default" compiles the training forward's network with torch.compile (TorchInductor, C++;
    # training/compile.py); "none": eager. Where it cannot run, a note and eager.
    "cpu_compile": "none",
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


@dataclass(frozen=True)
class Recipe:
    """A resolved, checked recipe: the kind and its sections (``train`` with every default filled in)."""

    kind: str
    model: dict = field(default_factory=dict)
    data: dict = field(default_factory=dict)
    train: dict = field(default_factory=dict)
    baselines: dict | None = None

    def to_dict(self) -> dict:
        """The configuration a run records in config.yaml and the loop reads."""
        d = {"kind": self.kind, "model": self.model, "data": self.data, "train": self.train}
        if self.baselines is not None:
            d["baselines"] = self.baselines
        return d

    @classmethod
    def from_dict(cls, kind: str, cfg: dict, where: str = "recipe") -> "Recipe":
        """A configuration mapping (resolved, or a recipe file's) checked by :func:`check_recipe`."""
        check_recipe(kind, cfg, where)
        train = deep_merge(TRAIN_DEFAULTS, cfg.get("train") or {})
        check_train_values(train, where)
        return cls(kind, dict(cfg.get("model") or {}), dict(cfg.get("data") or {}), train, cfg.get("baselines"))


def resolve_config(kind: str, config: str | Path | None = None, overrides: dict | None = None) -> dict:
    """The recipe ``config`` (a file or a name in ``train/``; default: the kind's paper recipe) with ``overrides``
    merged on top and checked (:func:`check_recipe`; ``--set`` keys must exist in some recipe of the kind), as the
    mapping a run records in config.yaml (``train`` with every default filled in)."""
    training_of(kind)
    name = config or kind
    raw = load_recipe(name)
    if overrides:
        check_override_keys(kind, raw, overrides)
    cfg = deep_merge(raw, overrides or {})
    got = cfg.get("kind", kind)
    if got != kind:
        raise ValueError(f"recipe {config} is for {got!r}, not {kind!r}; pass a {kind} recipe with --config")
    Recipe.from_dict(kind, cfg, f"recipe {name}" + (" with --set" if overrides else ""))
    cfg["kind"] = kind
    cfg["train"] = deep_merge(TRAIN_DEFAULTS, cfg.get("train") or {})
    cfg.setdefault("model", {})
    cfg.setdefault("data", {})
    return cfg


def resolve_recipe(kind: str, config: str | Path | None = None, overrides: dict | None = None) -> Recipe:
    """:func:`resolve_config` as a :class:`Recipe`."""
    return Recipe.from_dict(kind, resolve_config(kind, config, overrides))


AUTOCAST = ("none", "bf16")
"""The values of ``train.autocast``."""

CPU_COMPILE = ("none", "default")
"""The values of ``train.cpu_compile``: ``none`` (eager) or ``default`` (``torch.compile`` in its default mode;
training/compile.py). The autotuning modes are not offered: they pick kernels by timing them, so a run's bytes
would depend on the machine's load."""


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bf16 natively (AVX-512 BF16 or AMX tiles), where bf16 autocast pays."""
    import torch

    cpu = getattr(torch, "cpu", None)
    for probe in ("_is_avx512_bf16_supported", "_is_amx_tile_supported"):
        f = getattr(cpu, probe, None)
        if f is not None and f():
            return True
    return False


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
        kind_of(kind).check_config(model)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from None
    for key, why in unused_settings(cfg).items():
        raise ValueError(f"{where}: {key} does nothing here ({why}); drop it from the recipe")


def unused_settings(cfg: dict) -> dict[str, str]:
    """The settings of a recipe that change nothing in its run, each with the reason."""
    model = cfg.get("model") or {}
    out = {}
    if model.get("features") and "image_size" in model:
        out["model.image_size"] = ("the model reads cached encoder features, sized by model.features.input_size, "
                                   "not images")
    return out


def check_train_values(tc: dict, where: str) -> None:
    """The ``train`` section's values that a run cannot start with; ``ValueError`` naming the key."""
    for k in ("epochs", "batch_size"):
        v = tc.get(k)
        if not isinstance(v, int) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{where}: train.{k} must be a whole number of at least 1 (got {v!r})")
    v = tc.get("eval_batch_size")
    if v is not None and (not isinstance(v, int) or isinstance(v, bool) or v < 1):
        raise ValueError(f"{where}: train.eval_batch_size must be null or at least 1 (got {v!r})")
    v = tc.get("autocast")
    if v not in AUTOCAST:
        raise ValueError(f"{where}: train.autocast must be one of {', '.join(AUTOCAST)} (got {v!r})")
    v = tc.get("cpu_compile")
    if v not in CPU_COMPILE:
        raise ValueError(f"{where}: train.cpu_compile must be one of {', '.join(CPU_COMPILE)} (got {v!r})")
    for k in ("lr", "weight_decay"):
        v = tc.get(k)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or v < 0:
            raise ValueError(f"{where}: train.{k} must be a number >= 0 (got {v!r})")


def check_override_keys(kind: str, recipe: dict, overrides: dict) -> None:
    """``--set`` keys must exist in the recipe, in any recipe of this kind or in the training defaults; a typo is
    an error with a did-you-mean."""
    from ..sources.validate import unknown_keys

    base = deep_merge(recipe, {"train": deep_merge(TRAIN_DEFAULTS, recipe.get("train") or {})})
    if isinstance(base.get("model"), dict):  # every setting the kind's model config has
        base["model"] = deep_merge(kind_of(kind).config.from_dict({}).to_dict(), base["model"])
    for f in sorted(TRAIN_DIR.glob(f"{kind}*.yaml")):  # keys any recipe of this model sets are known too
        try:
            other = load_yaml(f)
        except (OSError, ValueError):
            continue
        for sec in ("model", "data", "train"):
            if isinstance(other.get(sec), dict):
                base.setdefault(sec, {})
                if not isinstance(base[sec], dict):
                    continue
                for k, v in other[sec].items():
                    base[sec].setdefault(k, v)
    # the feature block's optional settings (models/nomad/feature_policy.py), which a recipe may leave at their
    # defaults, and the kind's own optional model settings
    optional = {"model.features.layer", "model.features.goal_fusion", "model.features.head", "model.features.weights",
                "data.mirror"}
    optional.update(f"model.{k}" for k in kind_of(kind).optional_model_keys)
    if not base.get("model"):
        optional.add("model.*")
    unknown_keys(overrides, base, optional, f"{kind} recipe")
