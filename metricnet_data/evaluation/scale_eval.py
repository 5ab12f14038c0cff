"""``metricnet-data eval scalenet``: score a MetricNet run on any dataset, e.g. scenes it never trained on.

The training run's own test split holds a few scenes; a dataset synthesised with another seed (or a real recording
ingested apart) is the honest held-out set. The figures are those of ``core.scale_metrics``: MAE and relative
error against the training-set mean phi and the constant v_max / f, on turning and straight segments, per stride,
and the share of predictions off by more than 1.5x. Writes ``metrics.json``, ``predictions.csv`` and
``index.html`` (scatter, error against the heading change, table). It reads the datasets and their feature caches
and writes only into ``--out``; a dataset (or a re-split copy) the run trained on is recognised and warned about.
"""

from __future__ import annotations

import json
from contextlib import nullcontext
from pathlib import Path

import numpy as np

from ..core.checks import is_real
from ..core.robot import CONSTANT_PHI
from ..models.io.checkpoint import CheckpointError
from ..store.layout import DatasetError, atomic_write_bytes


def _checkpoint_number(meta: dict, key: str, where: Path, default=None) -> float:
    v = meta.get(key, default)
    if not is_real(v, 0, 1e3, lo_open=True, hi_open=True):
        raise CheckpointError(f"{where}: {key} must be a scale in metres (a number in (0, 1000)), got {v!r}; the "
                              "checkpoint is damaged or from another tool")
    return float(v)


def trained_overlap(meta: dict, roots: list[Path], split: str) -> list[str]:
    """Warnings for the roots whose scored segments include groups (scenes, recordings) the run trained on.

    A dataset is recognised by its shards' digests (so a re-split, relabelled or moved copy is still the same
    data), then compared group by group with the training split the run recorded; checkpoints from before the
    groups were recorded fall back to the manifest's digest (the whole dataset is flagged)."""
    from ..store.dataset import open_dataset

    ds = meta.get("datasets")
    cards = [c for c in ds if isinstance(c, dict)] if isinstance(ds, list) else []
    out = []
    if cards and not any("content_sha256" in c for c in cards):
        out.append("this checkpoint predates the group records of its training data: a re-split or moved copy of "
                   "a dataset it trained on cannot be recognised (only the unchanged dataset is)")
    for r in roots:
        try:
            ds = open_dataset(r, any_version=True)
        except (OSError, ValueError, DatasetError):
            continue
        digest = ds.content_digest
        for c in cards:
            groups = c.get("train_groups")
            if c.get("content_sha256") == digest and isinstance(groups, list):
                seen = set(ds.split_groups(None if split == "all" else split)) & {str(g) for g in groups}
                if seen:
                    why = (" (the dataset was re-split after training?)" if split == "test" else
                           f" (--split {split} includes its training side; --split test scores its held-out groups)")
                    out.append(f"{r}: {len(seen)} of the groups (scenes or recordings) scored here are ones this run "
                               f"trained on, e.g. {sorted(seen)[0]}{why}; these figures are not held out")
                break
            if c.get("manifest_sha256") == ds.manifest_sha256 and split != "test":
                out.append(f"{r}: a dataset this run trained on: with --split {split} the segments scored include "
                           "training segments (use --split test, or a dataset of other scenes)")
                break
    return out


def check_out_folder(out: Path) -> None:
    """``--out`` must be a new or report folder: never a run, a dataset or a file (nothing there is overwritten
    but the report's own files)."""
    if not str(out).strip():
        raise ValueError("--out is empty: name a report folder")
    out = Path(out)
    if out.is_symlink():
        raise ValueError(f"--out {out}: a symbolic link; name a folder")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: a file, not a folder")
    full = out.resolve()
    for marker, what in [("manifest.json", "a dataset"), ("checkpoints", "a training run"),
                         ("metrics.jsonl", "a training run"), ("results.csv", "an eval sim report")]:
        if (full / marker).exists():
            raise ValueError(f"--out {out}: {what} folder ({marker}); write the report to a folder of its own")
    for folder in full.parents:  # nor inside one (told apart by two of its entries, so other folders pass)
        for (a, b), what in [(("manifest.json", "shards"), "a dataset"), (("checkpoints", "config.yaml"), "a training run"),
                             (("results.csv", "table.md"), "an eval sim report")]:
            if (folder / a).exists() and (folder / b).exists():
                raise ValueError(f"--out {out}: inside {what} folder ({folder}); write the report to a folder of "
                                 "its own")
    try:
        full.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise ValueError(f"--out {out}: cannot create the folder ({e.strerror or e})") from None


def score_metricnet(run: Path, roots: list[Path], split: str = "all", batch_size: int = 256, workers: int = 0,
                   say=print) -> tuple[dict, dict]:
    """(figures, predictions) of the run's latest checkpoint on ``roots``' ``split`` segments. Reads the datasets
    (and their feature caches) only: nothing is written into them."""
    from ..models.io.handles import load_metricnet
    from ..models.encoders.frame_encoder import FeatureSpec
    from ..store.feature_cache import cache_dir
    from ..training.datasets import MetricNetDataset
    from ..training.metrics import predict_metricnet
    from ..training.run_data import make_loader
    from ..core.scale_metrics import scale_figures

    if batch_size < 1 or batch_size > 65536:
        raise ValueError(f"--batch-size must be in 1..65536 (got {batch_size})")
    roots = list({Path(r).resolve(): Path(r) for r in roots}.values())  # a folder given twice is scored once
    h = load_metricnet(run)
    meta, where = h.meta, h.checkpoint / "meta.json"
    mean_phi = _checkpoint_number(meta, "train_mean_phi", where)
    constant_phi = _checkpoint_number(meta, "constant_phi", where, CONSTANT_PHI)
    for w in trained_overlap(meta, roots, split):
        say(f"warning: {w}")
    spec = None
    if meta.get("features"):
        spec = FeatureSpec.from_dict(meta["features"]).check()
        for r in roots:
            if not (cache_dir(r, spec) / "spec.json").is_file():
                w, hh = spec.input_size
                wts = meta.get("weights")
                lite = wts.get("lite0") if isinstance(wts, dict) else None
                wfile = lite.get("file") if isinstance(lite, dict) and isinstance(lite.get("file"), str) else None
                cmd = (f"metricnet-data features {r} --layer {spec.layer} --input-size {w}x{hh}"
                       + (" --mirror" if spec.is_mirrored else ""))
                raise ValueError(f"{r}: no cache of the features this run reads (key {spec.key}: Lite0 weights "
                                 f"sha256 {spec.weights_sha256[:12]}..., layer {spec.layer}, {w}x{hh}); build it "
                                 f"with `{cmd}`, adding `--weights FILE` if the run trained on other Lite0 weights "
                                 f"than the installed ones (it trained on {wfile or 'the installed file'})")
        size = 224  # unused: the samples are cached features
    else:
        size = int(getattr(getattr(h.model, "cfg", None), "image_size", 0) or 0)
        prep = meta.get("preprocessing")
        got = prep.get("image_size") if isinstance(prep, dict) else None
        if size < 16 or got != size:
            raise CheckpointError(f"{where}: preprocessing.image_size {got!r} is not the model's image size "
                                  f"{size}; the checkpoint is damaged or hand-edited")
    ds = MetricNetDataset([str(r) for r in roots], split, None, image_size=size, features=spec, uint8_images=True)
    order = list(range(len(ds)))
    batches = [order[i:i + batch_size] for i in range(0, len(order), batch_size)]
    loader = make_loader(ds, batches, workers, 0, 0, False)
    pred = predict_metricnet(h.model, loader, h.device, nullcontext)
    bad = ~np.isfinite(pred["phi_pred"])
    if bad.any():
        raise ValueError(f"{h.checkpoint}: {int(bad.sum())} of {bad.size} predictions on {', '.join(map(str, roots))} "
                         "are not finite (a damaged checkpoint or feature cache: `metricnet-data verify DATASET`)")
    fig = scale_figures(pred["phi_true"], pred["phi_pred"], pred["heading_deg"], mean_phi, constant_phi,
                        strides=pred["stride"])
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
    from ..core.scale_metrics import TURN_DEG

    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / "metrics.json", (json.dumps(fig, indent=2, sort_keys=True, allow_nan=False) + "\n").encode())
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
