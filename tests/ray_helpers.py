"""Readers that Ray workers import by name (tests/ is on their PYTHONPATH, see test_ray_executor.py)."""

from __future__ import annotations

import os

from dataset_factory import read_fixture
from metricnet_data.store.source_files import Source

DEFAULTS = {"seed": 0, "size": [32, 24], "name": "fx", "split": "train", "noise": 8.0, "quality": 90}


def read_or_die(source: Source, cfg: dict):
    """The fixture reader, except that the worker process dies on a source marked ``die`` (not a data error:
    the kind of failure no reader can record, e.g. a node lost or a process killed for memory)."""
    if source.params.get("die"):
        os._exit(1)
    yield from read_fixture(Source(source.key, None, dict(DEFAULTS, **source.params)), cfg)
