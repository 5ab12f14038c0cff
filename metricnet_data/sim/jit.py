"""The one way the renderer's and the navigation grid's numba kernels are compiled."""

from __future__ import annotations

import numba


def compiled(fn):
    """``fn`` compiled without the GIL, cached on disk where a cache directory is writable (in memory elsewhere),
    with strict IEEE arithmetic (no fastmath: the kernels must give the numpy paths' bytes); helpers take scalars
    only (no array reference counting per call)."""
    try:
        return numba.njit(cache=True, nogil=True, fastmath=False)(fn)
    except RuntimeError:  # no writable cache location: compile in memory
        return numba.njit(cache=False, nogil=True, fastmath=False)(fn)


def inlined(fn):
    """A helper of a ``compiled`` kernel, inlined into each caller at numba's IR level (``inline="always"``):
    the same operations in the same order, without a call per use (LLVM keeps helpers that return tuples as
    calls otherwise). Strict IEEE arithmetic as ``compiled``."""
    try:
        return numba.njit(cache=True, nogil=True, fastmath=False, inline="always")(fn)
    except RuntimeError:
        return numba.njit(cache=False, nogil=True, fastmath=False, inline="always")(fn)
