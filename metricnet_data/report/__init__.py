"""Self-contained HTML reports with PNG figures, for datasets, training runs and evaluations."""
