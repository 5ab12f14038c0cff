"""Models on disk: run folders and checkpoints (``checkpoint``), local pretrained weights (``weights``), the
authors' released checkpoints in and out (``released``, ``released_export``) and the inference handles over a run
folder (``handles``)."""
