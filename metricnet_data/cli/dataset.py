"""Dataset commands: inspect, stats, verify, features, index, merge (``export gnm``: ``cli/exporting.py``)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer
from rich.table import Table

from ..progress import out as console
from .common import EXIT_PROBLEMS, user_errors

@user_errors
def inspect(dataset: Path = typer.Argument(..., help="Dataset folder (format v1).")):
    """What is in a dataset: datasets, trajectories, frames, segments, cameras, phi_gt summary."""
    from ..store.summary import dataset_stats

    s = dataset_stats(dataset)
    t = s["totals"]
    console.print(f"[bold]{s['name']}[/bold]  format v{s['format_version']}  (tool {s['tool_version']}, {s['created']})")
    console.print(f"{t['trajectories']} trajectories, {t['frames']} frames, {t['segments']} segments, {t['shards']} shards; "
                  f"sources {t['sources_ok']} ok / {t['sources_rejected']} rejected; "
                  f"excluded: {t['excluded_stationary']} stationary, {t['excluded_after_collision']} after collision")
    tab = Table("dataset", "traj", "frames", "km", "h", "step m", "segments", "train/test", "phi mean", "phi p05-p95", "env")
    for ds, d in s["datasets"].items():
        p = d["phi_gt"]
        tab.add_row(ds, str(d["trajectories"]), str(d["frames"]), f"{d['length_km']:.2f}", f"{d['hours']:.2f}",
                    f"{d['mean_step_m']:.3f}", str(d["segments"]),
                    f"{d['segments_per_split'].get('train', 0)}/{d['segments_per_split'].get('test', 0)}",
                    f"{p['mean']:.3f}" if p["mean"] is not None else "-",
                    f"{p['p05']:.3f}-{p['p95']:.3f}" if p["mean"] is not None else "-", ",".join(d["environment"]))
    console.print(tab)
    console.print("cameras: " + ", ".join(f"{k} ({v})" for k, v in s["cameras"].items()))
    lab = s["labels"]
    console.print(f"labels: horizon {lab['horizon']}, context {lab['context']}, strides {lab['strides']}, min phi {lab['min_phi']} m")
    for r in s["rejected"]:
        console.print(f"[red]rejected[/red] {r['source']}: {r['reason']}", highlight=False)


@user_errors
def stats(dataset: Path = typer.Argument(...), as_json: bool = typer.Option(False, "--json", help="Print JSON.")):
    """Statistics of a dataset (per source, per stride, phi_gt, action deltas)."""
    from ..store.summary import dataset_stats

    s = dataset_stats(dataset)
    if as_json:
        typer.echo(json.dumps(s, indent=2, sort_keys=True))
        return
    for ds, d in s["datasets"].items():
        console.print(f"[bold]{ds}[/bold]: {json.dumps(d, sort_keys=True)}", highlight=False)
    console.print(f"delta min/max: {s['delta']}", highlight=False)


@user_errors
def verify(dataset: Path = typer.Argument(...), no_images: bool = typer.Option(False, "--no-images", help="Skip decoding every image."),
           as_json: bool = typer.Option(False, "--json")):
    """Re-hash every shard, check the schema, decode every image, check poses and segments. Exit 1 on problems."""
    from ..store.verify import verify_dataset

    rep = verify_dataset(dataset, decode_images=not no_images)
    if as_json:
        typer.echo(json.dumps({"ok": rep.ok, "problems": rep.problems, "checked": rep.checked}, indent=2))
    else:
        for p in rep.problems:
            console.print(f"[red]problem[/red] {p}", highlight=False)
        if rep.ok:
            c = rep.checked
            console.print(f"[green]ok[/green] {dataset}: {c['shards']} shards, {c['trajectories']} trajectories, "
                          f"{c['frames']} frames, {c['images_decoded']} images decoded")
    if not rep.ok:
        raise typer.Exit(EXIT_PROBLEMS)


@user_errors
def index(dataset: Path = typer.Argument(...),
          strides: Optional[str] = typer.Option(None, help="Strides, e.g. '1-5' or '1,2,4'."),
          horizon: Optional[int] = typer.Option(None, help="Future waypoints T_A."),
          context: Optional[int] = typer.Option(None, help="Context frames including the current one."),
          min_phi: Optional[float] = typer.Option(None, help="Stationary threshold (m)."),
          seed: Optional[int] = typer.Option(None, help="Split seed."),
          test_fraction: Optional[float] = typer.Option(None)):
    """Rebuild segments.parquet with other labelling parameters, without touching the shards."""
    from ..store.finalize import reindex

    labels = {k: v for k, v in dict(strides=strides, horizon=horizon, context=context, min_phi=min_phi, seed=seed,
                                    test_fraction=test_fraction).items() if v is not None}
    m = reindex(dataset, labels)
    console.print(f"{dataset}: {m['totals']['segments']} segments (strides {m['labels']['strides']}, horizon {m['labels']['horizon']})")


@user_errors
def features(dataset: List[Path] = typer.Argument(..., help="Dataset folders (format v1)."),
             encoder: str = typer.Option("lite0", "--encoder", help="Frozen encoder: lite0 (installed with the package)."),
             input_size: str = typer.Option("128x96", "--input-size", help="WxH the 4:3 frame is resized to."),
             layer: str = typer.Option("trunk", "--layer",
                                       help="Feature layer: trunk (320 ch at 1/32), stride16 (112 ch at 1/16, the "
                                            "policies' CPU recipes) or stage6 (192 ch at 1/32, the input of Lite0's "
                                            "last block)."),
             weights: Optional[Path] = typer.Option(None, "--weights",
                                                    help="Lite0 weight file (default: the one installed with the "
                                                         "package); a run trained with model.features.weights reads "
                                                         "features made with the same file."),
             mirror: bool = typer.Option(False, "--mirror",
                                         help="Also cache the frames flipped left-right (the policies' data.mirror)."),
             force: bool = typer.Option(False, "--force", help="Re-encode every shard (a damaged cache)."),
             workers: int = typer.Option(1, "--workers", min=1,
                                         help="Processes encoding shards in parallel, the cores shared out "
                                              "between them (one process already encodes on every core with "
                                              "threads); the same bytes either way.")):
    """Encode every frame once with a frozen encoder and cache the features beside the shards (resumable)."""
    from ..models.encoders.frame_encoder import FrameEncoder
    from ..training.features import build_cache

    try:
        w, h = (int(v) for v in input_size.lower().split("x"))
    except ValueError:
        raise typer.BadParameter(f"--input-size {input_size!r}: expected WxH, e.g. 128x96")
    try:
        enc = FrameEncoder(encoder, (w, h), str(weights) if weights else None, layer=layer)
    except ValueError as e:
        raise typer.BadParameter(str(e))
    encoders = [enc] + ([FrameEncoder.for_spec(enc.spec.mirrored(), str(weights) if weights else None)] if mirror else [])
    for d in dataset:
        for e in encoders:
            out = build_cache(d, e, say=console.print, force=force, workers=workers)
            what = "mirrored features" if e.spec.is_mirrored else "features"
            console.print(f"{d}: {encoder} {what} {e.spec.key} in {out}")


@user_errors
def merge(out: Path = typer.Argument(..., help="Dataset folder to complete."),
          parts: Optional[List[Path]] = typer.Argument(None, help="Slice folders written elsewhere (omit if slices share OUT).")):
    """Combine slices (--num-shards/--shard-index runs) into one complete dataset and write its manifest."""
    from ..store.finalize import merge_slices

    m = merge_slices(out, list(parts or []))
    t = m["totals"]
    console.print(f"{out}: {t['trajectories']} trajectories, {t['frames']} frames, {t['segments']} segments in {t['shards']} shards")


def register(app: typer.Typer) -> None:
    app.command("inspect")(inspect)
    app.command("stats")(stats)
    app.command("verify")(verify)
    app.command("features")(features)
    app.command("index")(index)
    app.command("merge")(merge)
