"""One reader per raw format. ``REGISTRY[name] = (discover, read, default pipeline)``.

``discover(src, cfg) -> (input_root, [Source])`` lists the sources under SRC (sorted, never leaving the root);
``read(source, cfg) -> Iterator[Trajectory]`` converts one of them (module-level, so workers can pickle it) and
raises ``SourceError(path, reason)`` for bad input.
"""

from __future__ import annotations

from .gnm import discover_gnm, read_gnm
from .recon import discover_recon, read_recon
from .rosbag import discover_bags, read_bag

REGISTRY = {
    "recon": (discover_recon, read_recon, "recon"),
    "scand": (discover_bags, read_bag, "scand"),
    "tartandrive": (discover_bags, read_bag, "tartandrive"),
    "sacson": (discover_bags, read_bag, "sacson"),
    "gostanford": (discover_gnm, read_gnm, "gostanford"),
    "gnm": (discover_gnm, read_gnm, "gnm"),
}

__all__ = ["REGISTRY", "discover_bags", "discover_gnm", "discover_recon", "read_bag", "read_gnm", "read_recon"]
