"""One check for a number read from a file or a config: finite, in range, not a bool in disguise.

Every reader of untrusted numbers (episode attributes, scene and nav specs, camera models, checkpoint meta, model
configs) asks the same question; this is the one place that answers it, so that a NaN, an infinity, ``True`` or a
string never slips past one copy of the test that another copy catches.
"""
from __future__ import annotations

import math
import numbers


def is_real(v, lo: float = -math.inf, hi: float = math.inf, *, integer: bool = False, lo_open: bool = False,
            hi_open: bool = False) -> bool:
    """True when ``v`` is a finite real number (Python or NumPy, not a bool) within [lo, hi].

    ``lo_open`` / ``hi_open`` exclude the bound itself; ``integer`` also asks for a whole number (``3.0`` passes).
    """
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        return False
    try:
        x = float(v)
    except (TypeError, ValueError, OverflowError):
        return False
    if not math.isfinite(x):
        return False
    if x < lo or (lo_open and x == lo) or x > hi or (hi_open and x == hi):
        return False
    return not integer or x.is_integer()
