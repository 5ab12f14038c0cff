"""Moved to :mod:`metricnet_data.models.io.checkpoint` (loading a trained model sits below training and evaluation).
Re-exported here for the code that imports it from its old place."""

from ..models.io.checkpoint import *  # noqa: F401,F403
