"""``metricnet-data eval scalenet``: score a MetricNet run on any dataset, e.g. scenes it never trained on.

The training run's own test split holds a few scenes; a dataset synthesised with another seed (or a real recording
ingested apart) is the honest held-out set. The figures are those of ``evaluation.scale_metrics``: MAE and relative
error against the training-set mean phi and the constant v_max / f, on turning and straight segments, per stride,
and the share of predictions off by more than 1.5x. Writes ``metrics.json``, ``predictions.csv`` and
``index.html`` (scatter, error against the heading change, table).
"""

from __future__ import annotations

import json
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

from ..store.layout import atomic_write_bytes


def _trained_on(meta: dict, roots: list[Path]) -> list[str]:
    """The roots whose manifest is one the run trained on (compared by the manifest's sha256)."""
    import hashlib

    digests = {c.get("manifest_sha256") for c in meta.get("datasets") or [] if isinstance(c, dict)}
    out = []
    for r in roots:
        try:
            if hashlib.sha256((Path(r) / "manifest.json").read_bytes()).hexdigest() in digests:
                out.append(str(r))
        except OSError:
            pass
    return out


def score_scalenet(run: Path, roots: list[Path], split: str = "all", batch_size: int = 256, workers: int = 0,
                   say=print) -> tuple[dict, dict]:
    """(figures, predictions) of the run's latest checkpoint on ``roots``' ``split`` segments."""
    from ..models.frame_encoder import FrameEncoder
    from ..models.handles import load_scalenet
    from ..store.feature_cache import FeatureSpec
    from ..training.datasets import MetricNetDataset
    from ..training.features import build_cache
    from ..training.metrics import predict_scalenet
    from ..training.run_data import make_loader
    from .scale_metrics import scale_figures

    if batch_size < 1:
        raise ValueError(f"--batch-size must be at least 1 (got {batch_size})")
    h = load_scalenet(run)
    meta = h.meta
    seen = _trained_on(meta, roots)
    if seen and split != "test":
        say(f"warning: {', '.join(seen)} is a dataset this run trained on: its {split} segments include "
            "training segments (use --split test, or a dataset of other scenes)")
    spec = None
    if meta.get("features"):
        spec = FeatureSpec.from_dict(meta["features"]).check()
        enc = FrameEncoder.for_spec(spec)
        for r in roots:
            build_cache(str(r), enc, say=say)
    size = int((meta.get("preprocessing") or {}).get("image_size", 224))
    ds = MetricNetDataset([str(r) for r in roots], split, None, image_size=size, features=spec, uint8_images=True)
    order = list(range(len(ds)))
    batches = [order[i:i + batch_size] for i in range(0, len(order), batch_size)]
    loader = make_loader(ds, batches, workers, 0, 0, False)
    pred = predict_scalenet(h.model, loader, h.device, nullcontext)
    mean_phi = meta.get("train_mean_phi")
    if mean_phi is None:
        raise ValueError(f"{h.checkpoint / 'meta.json'}: no train_mean_phi (the mean-phi baseline); the checkpoint "
                         "is damaged or from another tool")
    fig = scale_figures(pred["phi_true"], pred["phi_pred"], pred["heading_deg"], float(mean_phi),
                        float(meta.get("constant_phi", 0.05)), strides=pred["stride"])
    fig.update(run=str(run), checkpoint=str(h.checkpoint), datasets=[str(r) for r in roots], split=split)
    return fig, pred


def _fmt(v) -> str:
    return f"{v:.3f}" if isinstance(v, float) else str(v)


def write_scale_report(out: Path, fig: dict, pred: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..report.html import Page
    from ..training.metrics import write_scale_predictions
    from .scale_metrics import TURN_DEG

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "metrics.json", (json.dumps(fig, indent=2, sort_keys=True) + "\n").encode())
    write_scale_predictions(out / "predictions.csv", pred)
    page = Page("MetricNet on " + ", ".join(Path(d).name for d in fig["datasets"]), out)
    rows = []
    for name, b in [("all", fig), ("turning", fig["turning"]), ("straight", fig["straight"])]:
        if b.get("samples"):
            rows.append([name, b["samples"], _fmt(b["mae_m"]), _fmt(b["baseline_mean_mae_m"]),
                         _fmt(b["mae_over_mean_baseline"]), _fmt(b["rel_err"]), _fmt(b["baseline_mean_rel_err"]),
                         _fmt(b["share_off_by_1_5x"])])
    page.p(f"Run {fig['run']}, checkpoint {fig['checkpoint']}; {fig['split']} segments. A segment turns when "
                   f"its heading changes by more than {TURN_DEG:.0f} degrees over the horizon. The mean-phi baseline "
                   "predicts the training set's mean phi for every segment.")
    page.table(["segments", "n", "MAE (m)", "mean-phi MAE (m)", "MAE / baseline", "rel. error",
                "mean-phi rel. error", "off by > 1.5x"], rows)
    if fig.get("by_stride"):
        page.table(["stride", "n", "MAE (m)", "mean-phi MAE (m)", "rel. error"],
                   [[k, b["samples"], _fmt(b["mae_m"]), _fmt(b["baseline_mean_mae_m"]), _fmt(b["rel_err"])]
                    for k, b in fig["by_stride"].items()])
    g, p, hd = pred["phi_true"], pred["phi_pred"], pred["heading_deg"]
    turn = hd > TURN_DEG
    fig1, ax = plt.subplots(figsize=(5, 5))
    ax.scatter(g[~turn], p[~turn], s=3, alpha=0.35, label=f"straight ({int((~turn).sum())})")
    ax.scatter(g[turn], p[turn], s=3, alpha=0.35, label=f"turning ({int(turn.sum())})")
    hi = float(max(g.max(initial=0.0), p.max(initial=0.0))) * 1.05 or 1.0
    ax.plot([0, hi], [0, hi], "k--", lw=1)
    ax.set_xlabel("true phi (m)")
    ax.set_ylabel("predicted phi (m)")
    ax.legend(loc="upper left")
    page.figure(fig1, "phi_scatter", "Each dot is one segment; the dashed line is a perfect prediction.")
    fig2, ax = plt.subplots(figsize=(6, 3.5))
    rel = np.abs(p - g) / np.maximum(g, 1e-9)
    edges = np.arange(0, 181, 15)
    idx = np.clip(np.digitize(hd, edges) - 1, 0, len(edges) - 2)
    means = [float(rel[idx == i].mean()) if (idx == i).any() else np.nan for i in range(len(edges) - 1)]
    ax.bar(edges[:-1] + 7.5, means, width=13)
    ax.axvline(TURN_DEG, color="k", ls="--", lw=1)
    ax.set_xlabel("heading change over the horizon (deg)")
    ax.set_ylabel("mean relative error")
    page.figure(fig2, "rel_err_by_heading", "Relative error by the segment's heading change.")
    return page.write()
