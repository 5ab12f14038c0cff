"""Run folders holding randomly initialised models (the CPU recipes), for smoke tests and throughput figures.

They load through ``models.load_policy`` / ``models.load_scalenet`` exactly like trained runs, so the closed loop
and its benchmark exercise the real inference path (preprocessing, encoders, denoising with guidance) without a
training run. Scores obtained with them mean nothing.
"""

from __future__ import annotations

from pathlib import Path

from ..core.normalization import NOMAD_DELTA_MAX, NOMAD_DELTA_MIN


def make_untrained_run(kind: str, out: Path | str, recipe: str | Path | None = None, seed: int = 0) -> Path:
    """Write ``out`` as a run folder of ``kind`` (nomad, flownav, scalenet) from ``recipe`` (default: the CPU one)."""
    import torch

    from ..config import TRAIN_DIR
    from ..models.io import checkpoint as ckpt
    from ..models.preprocess import preprocessing_record
    from ..training import loop

    out = Path(out)
    recipe = recipe or (Path(TRAIN_DIR) / f"{kind}-cpu.yaml")
    cfg = loop.resolve_config(kind, recipe)
    torch.manual_seed(seed)
    model = loop.build_model(kind, cfg, None)
    meta = {
        "format": 1,
        "kind": kind,
        "model": model.cfg.to_dict(),
        "recipe": cfg,
        "preprocessing": preprocessing_record(kind, model.cfg),
        "weights": {"note": "random initialisation (evaluation.untrained_runs)"},
        "step": 0,
        "epoch": 0,
    }
    f = (cfg.get("model") or {}).get("features")
    if f:  # a cached-feature recipe: the handles encode frames with the same frozen encoder
        from ..models.encoders.frame_encoder import FrameEncoder

        spec = FrameEncoder.from_config(f).spec
        meta["features"] = dict(spec.to_dict(), key=spec.key)
    if kind != "scalenet":
        meta["action_normalisation"] = {"delta_min": list(NOMAD_DELTA_MIN), "delta_max": list(NOMAD_DELTA_MAX)}
    state = model.state_dict()
    ckpt.save_checkpoint(out, 0, state, meta, {}, ema_weights=state if kind != "scalenet" else None, keep=1)
    return out
