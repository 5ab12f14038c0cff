"""Fine-tuning: start a policy run from another run folder's weights (``train.init_from: RUN``).

The usual source is an imported NoMaD (``metricnet-data import nomad nomad.pth --out RUN``); any nomad/flownav run
folder works. The new run takes the source's model configuration (the recipe's ``model:`` keys override single
settings, e.g. ``dropout``) and, unless the recipe sets ``data.loader.action_stats``, the source's action
normalisation, so the U-Net keeps predicting in the space it was trained in. The weights (the source's EMA weights
where it has them) are loaded strictly into both the model and its EMA; optimizer, schedule and step start fresh.
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..config import deep_merge
from ..models.io import checkpoint as ckpt
from .kinds import TRAINING, training_of

AUX_PREFIX = "aux_head."


def resolve_init(kind: str, cfg: dict) -> tuple[dict, Path | None]:
    """(recipe with the source's model config and action statistics, source checkpoint folder) or (cfg, None)."""
    src = (cfg.get("train") or {}).get("init_from")
    if not src:
        return cfg, None
    if str(src).startswith("<"):
        raise ValueError(f"train.init_from is {src}: pass the run folder to start from, e.g. "
                         "--set train.init_from=runs/nomad-released (made by `metricnet-data import nomad`)")
    if not training_of(kind).fine_tunes:
        able = ", ".join(k for k, t in TRAINING.items() if t.fine_tunes)
        raise ValueError(f"train.init_from: fine-tuning from a run folder is for the policies ({able})")
    folder = ckpt.latest_checkpoint(src)
    meta = ckpt.read_meta(folder)
    if meta.kind != kind:
        raise ValueError(f"train.init_from {src}: a {meta.kind!r} run, this is a {kind} run; pass a {kind} run")
    cfg = dict(cfg)
    cfg["model"] = deep_merge(meta.model, cfg.get("model") or {})
    data = dict(cfg.get("data") or {})
    loader = dict(data.get("loader") or {})
    st = meta.action_normalisation or {}
    if "action_stats" not in loader and "delta_min" in st:
        loader["action_stats"] = {"min": list(st["delta_min"]), "max": list(st["delta_max"])}
    data["loader"] = loader
    cfg["data"] = data
    cfg["init"] = {"from": str(folder), "source_weights": meta.weights}
    return cfg, folder


def load_init(model: torch.nn.Module, folder: Path, prov: dict) -> dict:
    """Load the source weights strictly; returns the provenance with ``init_from`` added."""
    state = ckpt.read_weights(folder, ema=True)
    # the training-only auxiliary head (model.aux_waypoints) may be added or dropped when fine-tuning: a new head
    # starts from its initial values, a source's head is left out; every other weight loads strictly
    own = {k: v for k, v in model.state_dict().items() if k.startswith(AUX_PREFIX)}
    state = {**{k: v for k, v in state.items() if not k.startswith(AUX_PREFIX)},
             **{k: state.get(k, v) for k, v in own.items()}}
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise ValueError(f"train.init_from {folder}: its weights do not fit the model of this recipe "
                         f"({str(e).splitlines()[0]}); drop the conflicting model: keys from the recipe") from e
    meta = ckpt.read_meta(folder)
    return dict(prov, init_from={"checkpoint": str(folder), "weights": meta.weights})
