"""`metricnet-data report PATH --out DIR`: HTML + PNG summary of a dataset, a training run or an evaluation."""

from __future__ import annotations

from pathlib import Path

import typer

from ..progress import out as console
from .common import fail, user_errors


def detect_kind(path: Path) -> str:
    if (path / "manifest.json").exists():
        return "dataset"
    if (path / "metrics.jsonl").exists() or (path / "config.yaml").exists() and (path / "checkpoints").exists():
        return "run"
    if any((path / n).exists() for n in ("results.csv", "results.json", "episodes.csv")):
        return "eval"
    return ""


@user_errors
def report(path: Path = typer.Argument(..., help="A dataset, a training run folder or an evaluation folder."),
           out: Path = typer.Option(..., "--out", help="Folder for index.html and figures/."),
           samples: int = typer.Option(6, help="Sample frames in a dataset report.")):
    """Write a self-contained HTML page with PNG figures."""
    if not path.exists():
        fail(f"{path}: no such file or folder")
    kind = detect_kind(path)
    if kind == "dataset":
        from ..report.dataset_report import dataset_report

        page = dataset_report(path, out, samples=samples)
    elif kind == "run":
        from ..report.run_report import run_report

        page = run_report(path, out)
    elif kind == "eval":
        from ..evaluation.report import combine_reports

        combine_reports([path], out)
        page = Path(out) / "index.html"
    else:
        fail(f"{path}: neither a dataset (manifest.json), a training run (metrics.jsonl) nor an evaluation (results.csv)")
    console.print(f"report: {page}")


def register(app: typer.Typer) -> None:
    app.command("report")(report)
