"""``metricnet-data export``: ``export gnm DATASET --out DEST`` (a dataset in the GNM layout) and
``export nomad | scalenet RUN --out FILE.pth`` (run folders in the authors' checkpoint layout).

The layouts and what their code reads are described in ``store/export_gnm.py`` and
``models/io/released_export.py``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..progress import console
from ..progress import out as stdout
from .common import fail, user_errors

export_app = typer.Typer(help="Write a dataset in another layout.", no_args_is_help=True)

_RUN = typer.Argument(..., help="Run folder (or one checkpoint folder) to export.")
_OUT = typer.Option(..., "--out", help="The .pth to write; its config goes beside it, named like it with .yaml "
                                       "(nomad.pth -> nomad.yaml).")
_FORCE = typer.Option(False, "--force", help="Overwrite the .pth and its .yaml if they exist.")


def _say(r: dict, what: str) -> None:
    console.print(f"wrote {r['out']}: {r['tensors']} tensors in the {what} layout ({r['weights']} weights of "
                  f"{r['file']})", highlight=False)
    console.print(f"config: {r['config']}", highlight=False)
    for k in ("pos_enc", "sa_layer"):
        if k in r:
            console.print(f"  {k}: {r[k]}", highlight=False)
    for name, why in (r.get("dropped") or {}).items():
        console.print(f"  dropped {name}: {why}", highlight=False)
    if r.get("action_stats_differ"):
        st = r["action_stats"]
        console.print(f"  note: the run's action statistics (min {st['min']}, max {st['max']}) differ from the "
                      "original's data_config.yaml (min [-2.5, -4.0], max [5.0, 4.0]); their deployment reads them "
                      "from train/vint_train/data/data_config.yaml action_stats: set them there", highlight=False)


def nomad(
    run: Path = _RUN,
    out: Path = _OUT,
    force: bool = _FORCE,
    weights: str = typer.Option("ema", "--weights", help="ema (what their deployment and our sampling use) or "
                                                         "model (the raw trained weights)."),
):
    """NoMaD as robodhruv/visualnav-transformer's nomad.pth (plain state dict) + its nomad.yaml settings."""
    from ..models.io.released_export import export_nomad

    _say(export_nomad(run, out, force=force, weights=weights), "visualnav-transformer NoMaD")


def scalenet(run: Path = _RUN, out: Path = _OUT, force: bool = _FORCE):
    """MetricNet as utn-air/metricnet's latest.pth (_orig_mod. keys) + the benchmark's scale: settings."""
    from ..models.io.released_export import export_metricnet

    _say(export_metricnet(run, out, force=force), "utn-air/metricnet MetricNet")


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
    stdout.print(f"{dest / r['name']}: {r['trajectories']} trajectories, {r['frames']} frames "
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
    app.add_typer(export_app, name="export")
    export_app.command("nomad")(user_errors(nomad))
    export_app.command("scalenet")(user_errors(scalenet))
