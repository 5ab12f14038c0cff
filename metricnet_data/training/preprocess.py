"""Moved to :mod:`metricnet_data.models.preprocess` (preprocessing is shared by training and inference, and
``models`` sits below ``training``). Re-exported here: checkpoints name ``metricnet_data.training.preprocess``."""

from ..models.preprocess import *  # noqa: F401,F403
from ..models.preprocess import PREPROCESS_CONFIG  # noqa: F401
