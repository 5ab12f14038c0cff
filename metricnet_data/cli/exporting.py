"""``metricnet-data export nomad | scalenet RUN --out FILE.pth``: run folders in the authors' checkpoint layout.

The commands join the ``export`` group of ``cli/dataset.py`` (which also holds ``export gnm``). The layouts and
what their code reads are described in ``models/released_export.py``.
"""

from __future__ import annotations

from pathlib import Path

import typer

from ..progress import console
from .common import user_errors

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


def register(app: typer.Typer) -> None:
    from .dataset import export_app

    export_app.command("nomad")(user_errors(nomad))
    export_app.command("scalenet")(user_errors(scalenet))
