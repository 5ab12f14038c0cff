"""Test-split metrics of a training run: MetricNet's metric error with its mean-phi and constant-phi baselines,
the policies' losses and distance accuracy."""

from __future__ import annotations

from pathlib import Path

import torch

from ..store.layout import atomic_write_bytes


def to_device(batch: dict, device) -> dict:
    """The batch on ``device``, uint8 images (``uint8_images`` loaders) converted and ImageNet-normalised there."""
    from ..models.preprocess import normalise_batch

    return normalise_batch({k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()})


@torch.no_grad()
def predict_metricnet(model, loader, device, amp_ctx) -> dict:
    """Numpy arrays over every sample of ``loader``: phi_true, phi_pred (metres), heading_deg (the heading change
    over the horizon, core.scale_metrics) and stride."""
    import numpy as np

    from ..core.scale_metrics import heading_change_deg

    was = model.training
    model.eval()
    preds, gts, strides, heads = [], [], [], []
    for batch in loader:
        batch = to_device(batch, device)
        with amp_ctx():
            mm = model(batch["feat"] if "feat" in batch else batch["image"], batch["waypoints"])
        preds.append(mm.float().cpu().double().numpy() / 1000.0)
        gts.append(batch["phi"].float().cpu().double().numpy())
        heads.append(heading_change_deg(batch["waypoints"].float().cpu().numpy()))
        strides.append(batch["stride"].cpu().numpy() if "stride" in batch else np.zeros(len(gts[-1]), np.int64))
    model.train(was)
    cat = lambda xs, dt: np.concatenate(xs) if xs else np.zeros(0, dt)  # noqa: E731
    return {"phi_true": cat(gts, np.float64), "phi_pred": cat(preds, np.float64),
            "heading_deg": cat(heads, np.float64), "stride": cat(strides, np.int64)}


def write_scale_predictions(path: Path, pred: dict) -> None:
    rows = "".join(f"{a:.6f},{b:.6f},{int(c)},{h:.2f}\n" for a, b, c, h in
                   zip(pred["phi_true"].tolist(), pred["phi_pred"].tolist(), pred["stride"].tolist(),
                       pred["heading_deg"].tolist()))
    atomic_write_bytes(path, ("phi_true,phi_pred,stride,heading_deg\n" + rows).encode())


def evaluate_metricnet(model, loader, device, train_mean_phi: float, constant_phi: float, amp_ctx,
                      predictions: Path | None = None) -> dict:
    """The test split's figures: MAE and relative error with the mean-phi and constant-phi baselines, and the
    same on turning and straight segments (``turning_rel_err``, ...; core.scale_metrics)."""
    from ..core.scale_metrics import flat_metrics, scale_figures

    pred = predict_metricnet(model, loader, device, amp_ctx)
    if not pred["phi_true"].size:
        return {}
    if predictions is not None:  # the test split's predictions, for the run report's scatter plot
        write_scale_predictions(predictions, pred)
    fig = scale_figures(pred["phi_true"], pred["phi_pred"], pred["heading_deg"], train_mean_phi, constant_phi)
    return {
        "test_samples": fig["samples"],
        "mae_m": fig["mae_m"],
        "rel_err": fig["rel_err"],
        "baseline_train_mean_phi": float(train_mean_phi),
        "baseline_mean_mae_m": fig["baseline_mean_mae_m"],
        "baseline_mean_rel_err": fig["baseline_mean_rel_err"],
        "baseline_constant_phi": float(constant_phi),
        "baseline_constant_mae_m": fig["baseline_constant_mae_m"],
        "baseline_constant_rel_err": fig["baseline_constant_rel_err"],
        **flat_metrics(fig),
    }


@torch.no_grad()
def evaluate_policy(model, loader, device, seed: int, amp_ctx) -> dict:
    model.eval()
    gen = torch.Generator(device=device).manual_seed(int(seed))
    n = 0
    sums = {"loss": 0.0, "dist_loss": 0.0, "action_loss": 0.0}
    correct, count = 0.0, 0.0
    for batch in loader:
        batch = to_device(batch, device)
        with amp_ctx():
            out = model.losses(batch, gen=gen, train=False)
        b = batch["actions"].shape[0]
        if "aux_loss" in out:  # model.aux_waypoints: its term is part of the loss, so log it beside
            sums.setdefault("aux_loss", 0.0)
        for k in sums:
            sums[k] += float(out[k]) * b
        correct += float(out["dist_correct"])
        count += float(out["dist_count"])
        n += b
    model.train()
    if n == 0:
        return {}
    res = {f"test_{k}": v / n for k, v in sums.items()}
    res["test_samples"] = n
    res["test_dist_accuracy"] = correct / count if count else float("nan")
    return res
