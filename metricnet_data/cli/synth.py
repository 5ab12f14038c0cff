"""``metricnet-data synth``: synthetic trajectories and evaluation episodes from procedural or scanned scenes."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import List, Optional

import typer

from .common import fail, parse_sets, user_errors


def _size(text: Optional[str]):
    if text is None:
        return None
    try:
        w, h = text.lower().split("x")
        return int(w), int(h)
    except ValueError:
        fail(f"--image-size expects WxH (e.g. 224x224), got {text!r}")


def _run(scenes, scene_dir, out, purpose, trajectories, per_scene, spacing, backend, seed, workers, image_size,
         pipeline, sets, force, name, executor="local", generator=None):
    from ..sim.synth import synthesize
    from ..store.builder import print_summary

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    if trajectories is not None and trajectories < 1:
        fail("--trajectories must be at least 1")
    if per_scene < 1:
        fail("--per-scene must be at least 1")
    if executor not in ("local", "ray"):
        fail(f"--executor must be local or ray, got {executor!r}")
    res = synthesize(out, scenes=scenes, scene_dir=scene_dir, purpose=purpose, trajectories=trajectories,
                     per_scene=per_scene, spacing=spacing, backend=backend, seed=seed, workers=workers,
                     image_size=_size(image_size), pipeline=pipeline, overrides=parse_sets(sets), force=force,
                     name=name, executor=executor, generator=generator)
    print_summary(res)
    raise typer.Exit(res.exit_code)


def synth(
    scenes: str = typer.Option(..., "--scenes", help="procedural, mp3d or hm3d"),
    out: Path = typer.Option(..., "--out", help="dataset folder to write"),
    scene_dir: Optional[Path] = typer.Option(None, "--scene-dir", help="folder of mp3d/hm3d scenes"),
    purpose: str = typer.Option("scalenet", "--purpose", help="scalenet (0.10 m), policy (0.25 m) or benchmark"),
    trajectories: Optional[int] = typer.Option(None, "--trajectories", help="total trajectories (default: 20 for "
                                               "procedural, per-scene x scenes for mp3d/hm3d)"),
    per_scene: int = typer.Option(20, "--per-scene", help="trajectories per scene"),
    spacing: Optional[float] = typer.Option(None, "--spacing", help="metres between frames (default by purpose)"),
    backend: str = typer.Option("embree", "--backend", help="embree (CPU ray casting) or habitat (habitat-sim)"),
    seed: int = typer.Option(0, "--seed", help="seed of every random choice"),
    workers: int = typer.Option(1, "--workers", help="processes (scenes in parallel)"),
    image_size: Optional[str] = typer.Option(None, "--image-size", help="WxH (default from the pipeline: 160x120)"),
    pipeline: Optional[str] = typer.Option(None, "--pipeline", help="pipeline file (default pipelines/synth.yaml)"),
    sets: Optional[List[str]] = typer.Option(None, "--set", help="override a pipeline key: key.sub=value"),
    force: bool = typer.Option(False, "--force", help="overwrite an existing dataset"),
    name: Optional[str] = typer.Option(None, "--name", help="dataset name (default sim-<scenes>-<purpose>, e.g. "
                                      "sim-procedural-policy)"),
    executor: str = typer.Option("local", "--executor", help="local (--workers processes) or ray (a task per "
                                 "scene on the Ray runtime RAY_ADDRESS names, or a local one)"),
    generator: Optional[str] = typer.Option(None, "--generator", help="procedural scenes: rooms-v2 (textured "
                                            "rooms and furniture; the pipeline's default) or rooms-v1 (flat-"
                                            "coloured boxes, as older datasets)"),
) -> None:
    """Render synthetic trajectories (format v1, environment sim) with depth, or evaluation episodes."""
    user_errors(_run)(scenes, scene_dir, out, purpose, trajectories, per_scene, spacing, backend, seed, workers,
                      image_size, pipeline, sets, force, name, executor, generator)


def register(app: typer.Typer) -> None:
    app.command("synth")(synth)
