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
def evaluate_scalenet(model, loader, device, train_mean_phi: float, constant_phi: float, amp_ctx,
                      predictions: Path | None = None) -> dict:
    model.eval()
    preds, gts, strides = [], [], []
    for batch in loader:
        batch = to_device(batch, device)
        with amp_ctx():
            mm = model(batch["feat"] if "feat" in batch else batch["image"], batch["waypoints"])
        preds.append(mm.float().cpu() / 1000.0)
        gts.append(batch["phi"].float().cpu())
        if "stride" in batch:
            strides.append(batch["stride"].cpu())
    model.train()
    if not preds:
        return {}
    p, g = torch.cat(preds).double(), torch.cat(gts).double()
    if predictions is not None:  # the test split's predictions, for the run report's scatter plot
        st = torch.cat(strides).tolist() if strides else [""] * len(g)
        rows = "".join(f"{a:.6f},{b:.6f},{c}\n" for a, b, c in zip(g.tolist(), p.tolist(), st))
        atomic_write_bytes(predictions, ("phi_true,phi_pred,stride\n" + rows).encode())
    rel = lambda x: float(((x - g).abs() / g.clamp_min(1e-9)).mean())  # noqa: E731
    mae = lambda x: float((x - g).abs().mean())  # noqa: E731
    mean_b, const_b = torch.full_like(g, train_mean_phi), torch.full_like(g, constant_phi)
    return {
        "test_samples": int(g.numel()),
        "mae_m": mae(p),
        "rel_err": rel(p),
        "baseline_train_mean_phi": float(train_mean_phi),
        "baseline_mean_mae_m": mae(mean_b),
        "baseline_mean_rel_err": rel(mean_b),
        "baseline_constant_phi": float(constant_phi),
        "baseline_constant_mae_m": mae(const_b),
        "baseline_constant_rel_err": rel(const_b),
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
