"""Run folders holding randomly initialised models (the CPU recipes), for smoke tests and throughput figures.

They load through ``models.load_policy`` / ``models.load_metricnet`` exactly like trained runs, so the closed loop
and its benchmark exercise the real inference path (preprocessing, encoders, denoising with guidance) without a
training run. Scores obtained with them mean nothing.
"""

from __future__ import annotations

from pathlib import Path


def make_untrained_run(kind: str, out: Path | str, recipe: str | Path | None = None, seed: int = 0) -> Path:
    """Write ``out`` as a run folder of ``kind`` (nomad, flownav, scalenet) from ``recipe`` (default: the CPU one)."""
    import torch

    from metricnet_data.config import TRAIN_DIR
    from metricnet_data.models.encoders.frame_encoder import FrameEncoder
    from metricnet_data.models.io import checkpoint as ckpt
    from metricnet_data.models.kinds import fallback_action_stats, kind_of
    from metricnet_data.training.recipe import resolve_config

    out = Path(out)
    mk = kind_of(kind)
    recipe = recipe or (Path(TRAIN_DIR) / f"{kind}-cpu.yaml")
    cfg = resolve_config(kind, recipe)
    torch.manual_seed(seed)
    model = mk.build(cfg["model"])
    f = (cfg.get("model") or {}).get("features")
    spec = FrameEncoder.from_config(f).spec if f else None  # the handles encode frames with the same encoder
    stats = fallback_action_stats() if mk.ema else None
    meta = ckpt.CheckpointMeta(
        kind=kind, model=model.cfg.to_dict(), preprocessing=mk.preprocessing(model.cfg),
        weights={"note": "random initialisation (tests/untrained_runs.py)"},
        features=None if spec is None else dict(spec.to_dict(), key=spec.key),
        action_normalisation=stats)
    state = model.state_dict()
    ckpt.save_checkpoint(out, 0, state, meta, {}, ema_weights=state if mk.ema else None, keep=1)
    return out
