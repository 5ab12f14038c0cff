"""Training: torch datasets over the store, preprocessing (and, later, the training loops and checkpoints)."""
