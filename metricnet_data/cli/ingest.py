"""``metricnet-data ingest {recon,scand,tartandrive,sacson,gostanford,gnm} SRC --out DATASET``."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import List, Optional

import typer

from ..progress import console
from .common import fail, parse_sets, user_errors

KINDS = {
    "recon": "RECON HDF5 files (one per trajectory; JPEG frames copied byte for byte).",
    "scand": "SCAND ROS1 bags (Spot / Jackal; CompressedImage + Odometry).",
    "tartandrive": "TartanDrive ROS1 bags (raw Image encoded once; yaw offset pi/2).",
    "sacson": "SACSoN / HuRoN ROS1 bags (spherical camera, wheel odometry).",
    "gostanford": "GoStanford2 in the GNM layout (0.jpg ..., traj_data.pkl).",
}


def _run(kind: str, src: Path, out: Path, workers: int, pipeline: Optional[str], sets: Optional[List[str]],
         num_shards: int, shard_index: int, executor: str, force: bool, name: Optional[str] = None,
         splits: Optional[Path] = None) -> None:
    from ..sources.ingest import ingest

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    if workers < 1:
        fail("--workers must be at least 1")
    res = ingest(kind, src, out, pipeline=pipeline, overrides=parse_sets(sets), name=name, splits=splits,
                 workers=workers, num_shards=num_shards, shard_index=shard_index, executor=executor, force=force)
    from ..store.builder import print_summary

    print_summary(res.build)
    if res.build.complete:
        for source, warning in res.warnings:
            console.print(f"WARNING {source}: {warning}", style="yellow", highlight=False, markup=False)
        console.print(res.spacing_line(), highlight=False, markup=False)
    raise typer.Exit(res.exit_code)


def _command(kind: str):
    def command(
        src: Path = typer.Argument(..., help="folder (or one file) with the raw data"),
        out: Path = typer.Option(..., "--out", help="dataset folder to write"),
        workers: int = typer.Option(1, "--workers", help="processes on this machine"),
        pipeline: Optional[str] = typer.Option(None, "--pipeline", help=f"pipeline file (default pipelines/{kind}.yaml)"),
        sets: Optional[List[str]] = typer.Option(None, "--set", help="override a pipeline key: key.sub=value"),
        num_shards: int = typer.Option(1, "--num-shards", help="split the work into K slices (cluster arrays)"),
        shard_index: int = typer.Option(0, "--shard-index", help="which slice this process converts (0..K-1)"),
        executor: str = typer.Option("local", "--executor", help="local or ray"),
        force: bool = typer.Option(False, "--force", help="overwrite an existing dataset"),
    ) -> None:
        user_errors(_run)(kind, src, out, workers, pipeline, sets, num_shards, shard_index, executor, force)

    command.__doc__ = KINDS[kind]
    return command


def gnm(
    src: Path = typer.Argument(..., help="folder of GNM trajectory folders"),
    out: Path = typer.Option(..., "--out", help="dataset folder to write"),
    name: str = typer.Option(..., "--name", help="dataset name (e.g. go_stanford, cory_hall, seattle)"),
    splits: Optional[Path] = typer.Option(None, "--splits", help="folder with <name>/{train,test}/traj_names.txt"),
    workers: int = typer.Option(1, "--workers"),
    pipeline: Optional[str] = typer.Option(None, "--pipeline", help="pipeline file (default pipelines/gnm.yaml)"),
    sets: Optional[List[str]] = typer.Option(None, "--set", help="override a pipeline key: key.sub=value"),
    num_shards: int = typer.Option(1, "--num-shards"),
    shard_index: int = typer.Option(0, "--shard-index"),
    executor: str = typer.Option("local", "--executor", help="local or ray"),
    force: bool = typer.Option(False, "--force"),
) -> None:
    """Any dataset in the GNM layout (traj_data.pkl read with a restricted unpickler)."""
    user_errors(_run)("gnm", src, out, workers, pipeline, sets, num_shards, shard_index, executor, force, name, splits)


def register(app: typer.Typer) -> None:
    sub = typer.Typer(help="Convert raw robot logs into a format-v1 dataset.", no_args_is_help=True)
    for kind in KINDS:
        sub.command(kind)(_command(kind))
    sub.command("gnm")(gnm)
    app.add_typer(sub, name="ingest")
