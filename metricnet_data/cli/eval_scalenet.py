"""``metricnet-data eval scalenet``: MetricNet's figures on any dataset (overall, turning, straight, per stride).

Registered in the ``eval`` group by ``cli/evaluate.py``::

    metricnet-data synth --scenes procedural --purpose scalenet --trajectories 60 --seed 7 --out heldout
    metricnet-data eval scalenet runs/scalenet --data heldout --out eval/scalenet-heldout
"""

from __future__ import annotations

from pathlib import Path
from typing import List

import typer

from .common import fail


def scalenet(
    run: Path = typer.Argument(..., help="A `metricnet-data train scalenet --out RUN` folder (its latest checkpoint)."),
    data: List[Path] = typer.Option(..., "--data", help="Dataset folder(s) to score on (repeatable)."),
    split: str = typer.Option("all", "--split", help="all | train | test: which segments of the datasets."),
    out: Path = typer.Option(..., "--out", help="Report folder (metrics.json, predictions.csv, index.html)."),
    batch_size: int = typer.Option(256, "--batch-size"),
    workers: int = typer.Option(0, "--workers", help="DataLoader worker processes."),
):
    """Score MetricNet on datasets (e.g. scenes it never trained on): MAE and relative error against the mean-phi and
    constant baselines, overall, on turning and on straight segments, per stride, with the scatter."""
    from ..evaluation.scale_eval import check_out_folder, score_metricnet, write_scale_report
    from ..progress import console

    if split not in ("all", "train", "test"):
        fail(f"--split {split!r}: use all, train or test")
    check_out_folder(out)
    for d in data:
        if not (Path(d) / "manifest.json").is_file():
            fail(f"--data {d}: not a dataset folder (no manifest.json)")
    fig, pred = score_metricnet(run, list(data), split, batch_size, workers, say=console.print)
    page = write_scale_report(out, fig, pred)
    t, st = fig["turning"], fig["straight"]
    ratio = fig["mae_over_mean_baseline"]
    console.print(f"{fig['samples']} segments: MAE {fig['mae_m']:.4f} m, {ratio if ratio is None else round(ratio, 3)}x the "
                  f"mean-phi baseline ({fig['baseline_mean_mae_m']:.4f} m); relative error {fig['rel_err']:.3f} "
                  f"(turning {t.get('rel_err', float('nan')):.3f} over {t['samples']}, straight "
                  f"{st.get('rel_err', float('nan')):.3f} over {st['samples']})")
    console.print(f"report: {page}")
