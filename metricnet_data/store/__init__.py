"""The dataset on disk (format v1): shards, segment index, manifest; writer, reader, verify, export."""

from .layout import DatasetLayout, DatasetError  # noqa: F401
