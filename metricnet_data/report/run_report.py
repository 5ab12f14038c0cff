"""Report of a training run: loss and error curves, predicted vs true phi."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd

from .html import Page
import matplotlib.pyplot as plt  # noqa: E402 (after .html, which selects the Agg backend)


def load_metrics(run: Path) -> pd.DataFrame:
    rows = []
    p = run / "metrics.jsonl"
    if p.exists():
        for line in p.read_text().splitlines():
            line = line.strip()
            if line:
                try:
                    rows.append(json.loads(line))
                except json.JSONDecodeError:
                    continue
    return pd.json_normalize(rows) if rows else pd.DataFrame()


def _predictions(run: Path) -> pd.DataFrame | None:
    """The run's test predictions, numeric columns coerced (unparsable cells dropped); ValueError names the file."""
    for name in ("predictions.csv", "test_predictions.csv", "predictions.parquet", "test_predictions.parquet"):
        p = run / name
        if not p.exists():
            continue
        try:
            df = pd.read_csv(p) if p.suffix == ".csv" else pd.read_parquet(p)
        except Exception as e:  # noqa: BLE001 - any damage to a file another tool may have written
            raise ValueError(f"{p}: not a readable predictions table ({type(e).__name__}: {str(e)[:120]})") from None
        for c in ("phi_true", "phi_pred", "heading_deg"):
            if c in df.columns:
                df[c] = pd.to_numeric(df[c], errors="coerce")
        keep = [c for c in ("phi_true", "phi_pred") if c in df.columns]
        if keep:
            df = df[np.isfinite(df[keep]).all(axis=1)]
        return df
    return None


def run_report(run: str | Path, out: str | Path) -> Path:
    run = Path(run)
    m = load_metrics(run)
    page = Page(f"Training run: {run.name}", out)
    cfg = run / "config.yaml"
    if cfg.exists():
        from ..core.untrusted import yaml_file

        c = yaml_file(cfg, what="run configuration")
        page.p(f"model: {c.get('model', c.get('kind', '?'))}; data: {c.get('data', '?')}")
    if m.empty:
        page.p("No metrics.jsonl in this run yet.")
        return page.write()
    x = "epoch" if "epoch" in m.columns else ("step" if "step" in m.columns else None)
    numeric = [c for c in m.columns if c not in ("epoch", "step", "time", "split", "kind") and pd.api.types.is_numeric_dtype(m[c])]
    loss_cols = [c for c in numeric if "loss" in c]
    skip = {"test_samples", "epoch_seconds", "baseline_train_mean_phi", "baseline_constant_phi"}
    err_cols = [c for c in numeric if c not in loss_cols and c not in skip and not c.endswith("lr") and c != "lr"
                and not c.endswith("_samples")]  # counts would squash the errors (metres, ratios) to the axis
    page.h2("Curves")
    if len(m) < 2:  # one evaluation (a 1-epoch run): each curve is a single point
        page.p("One evaluation so far, so each curve below is a single point (per-step training losses are in the "
               "run's TensorBoard log, tb/); its values are in the table.")
    for name, cols, ylabel in (("losses", loss_cols, "loss"), ("errors", err_cols, "value")):
        if not cols:
            continue
        fig, ax = plt.subplots(figsize=(8, 3.5))
        for c in cols:
            d = m[[x, c]].dropna() if x else m[[c]].dropna().reset_index()
            ax.plot(d[x] if x else d["index"], d[c], marker="o" if len(d) < 40 else None, ms=3, label=c)
        ax.set_xlabel(x or "record")
        ax.set_ylabel(ylabel)
        if name == "losses" and (m[cols] > 0).all().all():
            ax.set_yscale("log")
        ax.legend(fontsize=7)
        page.figure(fig, name, {"losses": "Training and test losses.",
                                "errors": "Test-split metrics per evaluation: MetricNet MAE (m) and relative error "
                                          "against the baselines measured on the same split (train-set mean phi; the "
                                          "hand-tuned v_max/f constant), or the policies' distance accuracy."}[name])
    last = m.iloc[-1].to_dict()
    page.table(["metric", "last value"], [[k, v] for k, v in last.items() if isinstance(v, (int, float)) and np.isfinite(v)])
    pred = _predictions(run)
    if pred is not None and {"phi_true", "phi_pred"} <= set(pred.columns):
        page.h2("Predicted vs true phi (test split)")
        fig, ax = plt.subplots(figsize=(5, 5))
        if "heading_deg" in pred.columns:  # turning (heading change over the horizon > 30 deg) and straight apart
            from ..core.scale_metrics import TURN_DEG

            turn = pd.to_numeric(pred["heading_deg"], errors="coerce").fillna(0.0) > TURN_DEG
            ax.scatter(pred["phi_true"][~turn], pred["phi_pred"][~turn], s=4, alpha=0.4, label="straight")
            ax.scatter(pred["phi_true"][turn], pred["phi_pred"][turn], s=4, alpha=0.4, label="turning")
            ax.legend(loc="upper left")
        else:
            ax.scatter(pred["phi_true"], pred["phi_pred"], s=4, alpha=0.5)
        lo, hi = float(min(pred["phi_true"].min(), pred["phi_pred"].min())), float(max(pred["phi_true"].max(), pred["phi_pred"].max()))
        ax.plot([lo, hi], [lo, hi], "k--", lw=1)
        ax.set_xlabel("true phi (m)")
        ax.set_ylabel("predicted phi (m)")
        ax.set_aspect("equal")
        mae = float(np.abs(pred["phi_true"] - pred["phi_pred"]).mean())
        page.figure(fig, "phi_scatter", f"Each dot is one test segment; the dashed line is a perfect prediction. MAE {mae:.4f} m.")
    return page.write()
