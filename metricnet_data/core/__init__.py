"""Pure functions, no I/O: SE(2) geometry, labels, normalisation statistics, splits."""
