"""metricnet-data: datasets, training and closed-loop evaluation for metric-scale navigation policies."""

__version__ = "0.1.0"
FORMAT_VERSION = 1
