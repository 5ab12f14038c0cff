"""The ``metricnet-data`` console script."""

from __future__ import annotations

import typer

from . import dataset as dataset_cmds

app = typer.Typer(
    name="metricnet-data",
    help="Datasets, training and closed-loop evaluation for metric-scale generative navigation policies.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

dataset_cmds.register(app)


def _register_optional() -> None:
    """Command groups living in their own modules (each exposes ``register(app)``)."""
    import importlib

    for name in ("ingest", "synth", "train", "importing", "episodes_io", "evaluate", "report", "demo"):
        try:
            mod = importlib.import_module(f"metricnet_data.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"metricnet_data.cli.{name}":
                continue
            raise
        mod.register(app)


_register_optional()


if __name__ == "__main__":  # pragma: no cover
    app()
