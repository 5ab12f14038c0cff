"""Dataset commands: inspect, stats, verify, index, export gnm, merge."""

from __future__ import annotations

import json
from pathlib import Path
from typing import List, Optional

import typer
from rich.table import Table

from ..progress import out as console
from .common import EXIT_PROBLEMS, fail, user_errors

export_app = typer.Typer(help="Write a dataset in another layout.", no_args_is_help=True)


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
    from ..training.features import FrameEncoder, build_cache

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


@export_app.command("gnm")
@user_errors
def export_gnm_cmd(
        dataset: Path = typer.Argument(..., help="Dataset folder (format v1, complete)."),
        dest_arg: Optional[Path] = typer.Argument(None, metavar="[DEST]", show_default=False,
                                                  help="Deprecated: the folder to write; use --out DEST."),
        out: Optional[Path] = typer.Option(None, "--out", help="Folder to write (created if missing). Exports of "
                                           "several datasets share one folder, each under its own --name."),
        name: Optional[str] = typer.Option(None, "--name", help="Name of the export: its folder DEST/NAME, its split "
                                           "folders and its data_config.yaml key (default: the dataset's manifest "
                                           "name). Letters, digits, '_ . -', read by YAML as text."),
        split_folders: Optional[str] = typer.Option(None, "--split-folders", help="One split folder per loader, "
                                                    "e.g. 'vint,metricnet' (DEST/splits-vint/NAME, "
                                                    "DEST/splits-metricnet/NAME): their loaders cache images in "
                                                    "the split folder as dataset_NAME.lmdb with incompatible keys, "
                                                    "so one export serves both only this way. Default: one shared "
                                                    "DEST/splits/NAME."),
        force: bool = typer.Option(False, "--force", help="Replace an earlier export of this same dataset under "
                                   "NAME (stale frames, trajectories, split folders and the loaders' caches in "
                                   "them are removed); never touches another dataset's export.")):
    """The GNM layout (DEST/NAME/<traj>/N.jpg + traj_data.pkl, DEST/splits/NAME/{train,test}/traj_names.txt) read
    by the ViNT/NoMaD/FlowNav and MetricNet training code; prints the data_config.yaml entry and the datasets:
    entries of their training configs."""
    from ..store.export_gnm import CONSUMERS, DATA_CONFIG_FILES, TRAIN_CONFIGS, export_gnm, parse_split_folders

    if dest_arg is not None:
        if out is not None and Path(out).resolve() != Path(dest_arg).resolve():
            fail(f"DEST {dest_arg} and --out {out} name different folders; pass only --out DEST")
        typer.echo(f"note: the positional DEST is deprecated; use `metricnet-data export gnm {dataset} --out "
                   f"{dest_arg}`", err=True)
        out = out or dest_arg
    if out is None:
        fail("missing --out DEST (the folder to write)")
    consumers = parse_split_folders(split_folders)
    r = export_gnm(dataset, out, force=force, name=name, split_folders=consumers)
    dest = r["dest"]
    console.print(f"{dest / r['name']}: {r['trajectories']} trajectories, {r['frames']} frames "
                  f"({r['splits'].get('train', 0)} train / {r['splits'].get('test', 0)} test); split folders "
                  + ", ".join(str(p) for p in r["split_folders"].values())
                  + f"; {r['cut_at_collision']} trajectories cut at their first collision"
                  + (f" ({r['skipped']} left out: under two frames before it)" if r["skipped"] else "")
                  + (f"; {r['stale_removed']} stale trajectory folders removed" if r["stale_removed"] else "")
                  + (f"; {r['caches_removed']} stale loader caches removed" if r["caches_removed"] else ""),
                  highlight=False, markup=False, soft_wrap=True)
    # YAML blocks go through typer.echo: never wrapped or restyled, so they paste as printed
    typer.echo(f"\n# data_config.yaml entry (every export in {dest} is in {r['data_config_path']}); append it to "
               f"{', '.join(DATA_CONFIG_FILES)}:")
    typer.echo(r["data_config"].lstrip("\n"), nl=False)
    for c, entry in r["entries"].items():
        typer.echo(f"\n# {CONSUMERS[c]}: under datasets: in {TRAIN_CONFIGS[c]}")
        typer.echo(entry, nl=False)
        keys = f"len_traj_pred: {r['horizon']}" + (f", context_size: {r['context'] - 1}" if c == "vint" else "")
        typer.echo(f"# top-level keys of that config that match these labels: {keys}")
    if r["splits"].get("test", 0) == 0:
        typer.echo("# no test trajectories: the entries have no test: key", err=True)
    if r["shared_split_folder"]:
        typer.echo(f"warning: ViNT/NoMaD and MetricNet both cache images in <split folder>/dataset_{r['name']}.lmdb "
                   f"with different keys, so {dest / 'splits' / r['name']} can serve only one of them (the first to "
                   f"train writes the cache). To train both, export with --split-folders vint,metricnet.", err=True)
    if "$" in str(dest):
        typer.echo(f"warning: {dest} contains '$'; MetricNet expands environment variables in data_folder", err=True)


def register(app: typer.Typer) -> None:
    app.command("inspect")(inspect)
    app.command("stats")(stats)
    app.command("verify")(verify)
    app.command("features")(features)
    app.command("index")(index)
    app.command("merge")(merge)
    app.add_typer(export_app, name="export")
