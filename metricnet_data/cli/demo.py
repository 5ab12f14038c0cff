"""`metricnet-data demo`: the whole mission end to end on procedural scenes (no downloads)."""

from __future__ import annotations

from pathlib import Path

import typer


def demo(out: Path = typer.Option(Path("demo-out"), "--out", help="Folder for data, runs, evaluation and reports."),
         workers: int = typer.Option(2, "--workers", help="Processes for synth and eval."),
         fresh: bool = typer.Option(False, "--fresh", help="Delete OUT first instead of resuming."),
         scale: float = typer.Option(1.0, "--scale", help="Multiply the amount of synthetic data."),
         quick: bool = typer.Option(False, "--quick", help="Tiny sizes (about a minute): check the stages work."),
         profile: str = typer.Option("default", "--profile",
                                     help="default (about 15 min on 2 cores) | small (the default's data / 2-4, "
                                          "16 runs a cell) | full (the default trained longer, about 75 min) | quick.")):
    """procedural scenes -> synth -> features -> train scalenet + nomad + flownav (CPU recipes) -> eval sim -> reports."""
    from ..demo import run_demo

    if profile not in ("default", "small", "full", "quick"):
        raise typer.BadParameter(f"--profile {profile!r}: choose default, small, full or quick")
    raise typer.Exit(run_demo(out, workers=workers, fresh=fresh, scale=scale, quick=quick, profile=profile))


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)
