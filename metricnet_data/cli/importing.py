"""``metricnet-data import nomad | scalenet | flownav FILE --out RUN``: the authors' released checkpoints as run folders.

The run folder then works wherever a run folder does: ``eval sim --policy RUN``, ``eval sim --scale scalenet:RUN``,
and (NoMaD) as the start of a fine-tune: ``train nomad --config nomad-finetune --set train.init_from=RUN``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..progress import console
from .common import user_errors

import_app = typer.Typer(help="Import the authors' released checkpoints (NoMaD nomad.pth, MetricNet latest.pth, "
                              "FlowNav) as run folders, and their Habitat benchmark episodes as a dataset (episodes).",
                         no_args_is_help=True)

_FILE = typer.Argument(..., help="The released .pth (a plain state dict; read with torch.load(weights_only=True)).")
_OUT = typer.Option(..., "--out", help="Run folder to write (must not hold a run yet).")


def _done(folder: Path, kind: str) -> None:
    from ..models.io import checkpoint as ckpt

    meta = ckpt.read_meta(folder)
    imp = meta.weights["import"]
    console.print(f"imported {kind}: {imp['mapped']} tensors from {imp['file']} (sha256 {imp['sha256']})",
                  highlight=False)
    for name, why in (imp.get("dropped") or {}).items():
        console.print(f"  dropped {name}: {why}", highlight=False)
    console.print(f"run folder: {folder.parent.parent}", highlight=False)


@import_app.command("nomad")
@user_errors
def nomad(
    file: Path = _FILE,
    out: Path = _OUT,
    original_config: Optional[Path] = typer.Option(
        None, "--original-config",
        help="The original's train/config/nomad.yaml the file was trained with (context_size, image_size, "
             "encoding_size, down_dims, ...; an action_stats block is read too). Default: the released one."),
):
    """NoMaD (robodhruv/visualnav-transformer nomad.pth)."""
    from ..models.io.released import import_nomad

    _done(import_nomad(file, out, original_config), "nomad")


@import_app.command("scalenet")
@user_errors
def scalenet(file: Path = _FILE, out: Path = _OUT):
    """MetricNet (utn-air/metricnet releases latest.pth; keys carry torch.compile's _orig_mod. prefix)."""
    from ..models.io.released import import_metricnet

    _done(import_metricnet(file, out), "scalenet")


@import_app.command("flownav")
@user_errors
def flownav(file: Path = _FILE, out: Path = _OUT):
    """FlowNav (utn-air/flownav checkpoints as the MetricNet benchmark loads them: NoMaD_ViNT with a DINOv2 depth
    encoder). The run folder is a FlowNav with depth_branch nomad_vint, the same architecture train flownav
    builds from the paper recipe."""
    from ..models.io.released import import_flownav

    _done(import_flownav(file, out), "flownav")


def register(app: typer.Typer) -> None:
    app.add_typer(import_app, name="import")
