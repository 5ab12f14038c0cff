"""``metricnet-data import episodes`` and ``metricnet-data export episodes``: benchmark episodes in and out of the
MetricNet authors' Habitat layout (``<dir>/<scene>/scene_config.yaml``, ``<dir>/<scene>/<NNNN>/config.npz`` and
``N.png``; ``sources/habitat_episodes.py`` documents it). Registered onto the existing ``import`` and ``export``
groups."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..progress import console
from .common import EXIT_REJECTED, user_errors
from .exporting import export_app
from .importing import import_app


@import_app.command("episodes")
@user_errors
def import_episodes_cmd(
    src: Path = typer.Argument(..., help="The benchmark folder (<scene>/scene_config.yaml, <scene>/<NNNN>/config.npz "
                                         "and N.png), e.g. generate_benchmark_data.py's --output_dir."),
    scenes: Path = typer.Option(..., "--scenes",
                                help="The folder holding the scenes (e.g. <scene>/<scene>.glb); each scene_config's "
                                     "glb_path is looked up only inside it. Pass the same folder to eval sim "
                                     "--scene-dir."),
    out: Path = typer.Option(..., "--out", help="Benchmark dataset to write (format v1, for eval sim --episodes)."),
    scene_up: str = typer.Option("z", "--scene-up",
                                 help="Up axis of a bare scene file: z (Habitat stages a bare .glb z-up: MP3D / HM3D "
                                      "scans) or y. A glb_path naming a stage config (.json) uses its own up."),
    jpeg_quality: int = typer.Option(95, "--jpeg-quality",
                                     help="JPEG quality the PNG topomap images are re-encoded at (the format stores "
                                          "JPEG); an N.jpg beside N.png with the same pixels is kept as it is."),
    name: str = typer.Option("habitat-benchmark", "--name", help="Dataset name recorded in the manifest."),
    workers: int = typer.Option(1, "--workers", min=1, help="Worker processes (same bytes as one)."),
    force: bool = typer.Option(False, "--force", help="Overwrite a dataset already in --out."),
):
    """The authors' Habitat benchmark episodes as a benchmark-episode dataset (exit 3: some were rejected)."""
    from ..sources.habitat_episodes import import_episodes
    from ..store.builder import print_summary

    res = import_episodes(src, scenes, out, scene_up=scene_up, jpeg_quality=jpeg_quality, name=name,
                          workers=workers, force=force)
    print_summary(res)
    if res.complete:
        console.print(f"run it: metricnet-data eval sim --episodes {out} --scene-dir {scenes} --out EVAL",
                      highlight=False, markup=False)
    raise typer.Exit(res.exit_code)


@export_app.command("episodes")
@user_errors
def export_episodes_cmd(
    dataset: Path = typer.Argument(..., help="Benchmark dataset (synth --purpose benchmark, or import episodes)."),
    out: Path = typer.Option(..., "--out", help="Folder to write the authors' layout in (benchmark_dir of their "
                                                "benchmark.yaml)."),
    scene_dir: Optional[Path] = typer.Option(None, "--scene-dir",
                                             help="The folder of the mesh scenes the episodes were made in (needed "
                                                  "for mesh scenes; their files are referenced, not copied)."),
    force: bool = typer.Option(False, "--force", help="Replace the scene folders an earlier export wrote in --out."),
):
    """Benchmark episodes in the authors' Habitat layout (scene_config.yaml, config.npz, N.png); procedural scenes
    are written as .glb with a stage config Habitat loads unrotated. Exit 3: some episodes were rejected."""
    from ..evaluation.episodes_export import export_episodes

    r = export_episodes(dataset, out, scene_dir=scene_dir, force=force)
    console.print(f"{r['out']}: {r['episodes']} episodes in {r['scenes']} scenes", highlight=False)
    if r["not_reproducible"]:
        counts: dict[str, int] = {}
        for why in r["not_reproducible"].values():
            for w in why:
                counts[w] = counts.get(w, 0) + 1
        console.print(f"{len(r['not_reproducible'])} episodes have a camera their benchmark.py does not rebuild "
                      f"exactly (it reads camera_height, fisheye_xi, fisheye_alpha and focal_length only): "
                      + "; ".join(f"{w}: {n}" for w, n in sorted(counts.items())), highlight=False, markup=False)
    for reason in r["rejected"]:
        console.print(f"[red]rejected[/red] {reason}", highlight=False)
    if r["rejected"]:
        raise typer.Exit(EXIT_REJECTED)


def register(app: typer.Typer) -> None:
    """The commands are on the ``import`` and ``export`` groups (registered by importing and dataset)."""
