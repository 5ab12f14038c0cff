"""Exact nearest-obstacle distances on a navigation grid: a compiled (numba) search over points bucketed by cell.

A ``NavGrid``'s clearance is the Euclidean distance from a point to the nearest of its obstacle points (mesh
cross-sections sampled every centimetre, plus floor-edge cells): hundreds of thousands of points, queried at every
candidate cell of the grid. ``Buckets`` sorts the points by the grid cell they fall in (CSR offsets over a box of
cells that holds every point); ``distances`` searches square rings of cells around each query, nearest ring first,
each side of a ring jumps from one non-empty bucket to the next (``next_j``, ``next_i``), a bucket whose nearest
possible point is farther than the best found is skipped, and the search stops once a ring's cells cannot hold a
point nearer than that. The best starts at a bound from the query before (its distance plus the step between the
two, a little enlarged against rounding): queries come in grid or path order, so most buckets beyond the bound
are skipped without reading their points, while the nearest point, which lies below the bound, is found: the
distance is exact. The distance of a point pair is computed as scipy's ``cKDTree.query`` computes it (the squared differences of x then y, summed in float64, square
root of the smallest sum), so the results are the same numbers, bit for bit, as a k-d tree query of the same points.

Queries more than a cell outside the box of buckets, and every query where numba is unavailable (``available()``
says whether the compiled search loads), are answered by a ``cKDTree`` of the same points.

The compiled search indexes its arrays without bounds checks, so ``Buckets`` validates its points once, when it
is made: non-finite points (or origin, or cell) are refused with a ValueError; points whose box of buckets would
exceed ``MAX_BUCKETS`` cells (memory), or that lie so far from zero (``MAX_MAGNITUDE_CELLS`` cells) that float64
rounding would eat the half-cell margins the search relies on, are answered by the k-d tree for every query.
Every index the search computes then lies inside its arrays: a query's cell is used only inside the box, and
queries more than a cell outside it never reach the search.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from .jit import compiled


@compiled
def _bucket(x, y, i, j, px, py, start, ox, oy, cell, ny, half, best):
    """The smallest squared distance from (x, y) to the points of bucket (i, j), or ``best`` when smaller."""
    b = i * ny + j
    m0 = start[b]
    m1 = start[b + 1]
    if best < np.inf:
        # every point of the bucket lies within half a cell of its centre (less a rounding margin): skip the
        # bucket when even its nearest possible point is farther than the best
        gx = abs(x - (ox + i * cell)) - half
        gy = abs(y - (oy + j * cell)) - half
        g2 = 0.0
        if gx > 0:
            g2 += gx * gx
        if gy > 0:
            g2 += gy * gy
        if g2 > best:
            return best
    for m in range(m0, m1):
        dx = x - px[m]
        dy = y - py[m]
        d2 = dx * dx + dy * dy
        if d2 < best:
            best = d2
    return best


@compiled
def _search(qx, qy, px, py, start, first, next_j, next_i, ox, oy, cell, nx, ny, out):
    """out[k] = distance from (qx[k], qy[k]) to the nearest point (px, py); points of bucket (i, j) (cell centre
    (ox + i * cell, oy + j * cell)) are px[start[i * ny + j] : start[i * ny + j + 1]]; first[i * ny + j] is the
    chessboard distance from bucket (i, j) to the nearest non-empty one; next_j[i * (ny + 1) + j] is the
    smallest j' >= j with bucket (i, j') non-empty (ny: none), next_i[j * (nx + 1) + i] the same along i.
    Queries are finite (``Buckets.distances`` checks); a non-finite one would get NaN."""
    half = 0.500001 * cell
    prev_x = prev_y = prev_d = np.nan
    for k in range(qx.shape[0]):
        x = qx[k]
        y = qy[k]
        if not (math.isfinite(x) and math.isfinite(y)):
            out[k] = np.nan
            continue
        ci = int(math.floor((x - ox) / cell + 0.5))
        cj = int(math.floor((y - oy) / cell + 0.5))
        # ring r (the cells r steps away in x or y) first meets the box at r0 and leaves it after ``far``; inside
        # the box, the rings before the nearest non-empty bucket (``first``) are skipped
        r = max(max(0, max(-ci, ci - (nx - 1))), max(-cj, cj - (ny - 1)))
        if r == 0:
            r = first[ci * ny + cj]
        far = max(max(ci, nx - 1 - ci), max(cj, ny - 1 - cj))
        best = np.inf
        if math.isfinite(prev_d):
            # the previous query's nearest point is at most its distance plus the step away (queries come in
            # grid or path order, a cell apart): a bound a little above that skips the buckets beyond it from the
            # start and leaves the nearest point, and so the result, as it is
            bound = (prev_d + math.sqrt((x - prev_x) * (x - prev_x) + (y - prev_y) * (y - prev_y))) * 1.000001
            best = bound * bound * 1.000001
        while r <= far:
            # the query and every point lie within half a cell of their buckets' centres, so the points of ring r
            # are at least r - 1 cells away along x or y (less a rounding margin)
            lim = (r - 1.000001) * cell
            if lim > 0 and lim * lim > best:
                break
            # the ring's two rows (i = ci -+ r, all its j) and two columns (j = cj -+ r, the i between), each
            # visiting only its non-empty buckets
            j0, j1 = max(cj - r, 0), min(cj + r, ny - 1)
            for side in range(2 if r > 0 else 1):
                i = ci - r + 2 * r * side
                if 0 <= i < nx:
                    j = next_j[i * (ny + 1) + j0]
                    while j <= j1:
                        best = _bucket(x, y, i, j, px, py, start, ox, oy, cell, ny, half, best)
                        j = next_j[i * (ny + 1) + j + 1]
            i0, i1 = max(ci - r + 1, 0), min(ci + r - 1, nx - 1)
            for j in (cj - r, cj + r):
                if 0 <= j < ny and r > 0:
                    i = next_i[j * (nx + 1) + i0]
                    while i <= i1:
                        best = _bucket(x, y, i, j, px, py, start, ox, oy, cell, ny, half, best)
                        i = next_i[j * (nx + 1) + i + 1]
            r += 1
        out[k] = math.sqrt(best)
        prev_x, prev_y, prev_d = x, y, out[k]


@compiled
def _cells_of(x, y, ox, oy, cell, f0, f1):
    """f0, f1 = floor((x - ox) / cell + 0.5), floor((y - oy) / cell + 0.5): each point's cell, as floats."""
    for m in range(x.shape[0]):
        f0[m] = np.floor((x[m] - ox) / cell + 0.5)
        f1[m] = np.floor((y[m] - oy) / cell + 0.5)


@compiled
def _sort_into_buckets(f0, f1, lo0, lo1, ny, x, y, start, px, py):
    """A stable counting sort of the points (x, y) by bucket (f0 - lo0) * ny + (f1 - lo1): ``start`` (n + 1,) the
    CSR offsets, px, py the points in bucket order (within a bucket, in their input order): what
    ``argsort(key, kind="stable")`` gives."""
    n = start.shape[0] - 1
    for m in range(x.shape[0]):
        start[(np.int64(f0[m]) - lo0) * ny + (np.int64(f1[m]) - lo1) + 1] += 1
    for b in range(n):
        start[b + 1] += start[b]
    fill = start[:n].copy()
    for m in range(x.shape[0]):
        b = (np.int64(f0[m]) - lo0) * ny + (np.int64(f1[m]) - lo1)
        px[fill[b]] = x[m]
        py[fill[b]] = y[m]
        fill[b] += 1


@compiled
def _sample_segments(seg, k, out):
    """Points along each segment ``seg[i]`` (S, 2, 2) at fractions 0, 1/k[i], ..., 1 of its length into ``out``,
    in order, computed as ``navgrid._sample_segments`` computes them in numpy (a + t * (b - a), t = j / k)."""
    m = 0
    for i in range(seg.shape[0]):
        ki = k[i]
        ax = seg[i, 0, 0]
        ay = seg[i, 0, 1]
        dx = seg[i, 1, 0] - ax
        dy = seg[i, 1, 1] - ay
        for j in range(ki + 1):
            t = j / ki
            out[m, 0] = ax + t * dx
            out[m, 1] = ay + t * dy
            m += 1


def sample_segments(seg: np.ndarray, k: np.ndarray) -> np.ndarray:
    """(sum(k + 1), 2) points: k[i] + 1 evenly spaced along segment i, both ends included (k >= 1)."""
    seg = np.ascontiguousarray(seg, dtype=np.float64)
    k = np.ascontiguousarray(k, dtype=np.int64)
    out = np.empty((int((k + 1).sum()), 2), np.float64)
    _sample_segments(seg, k, out)
    return out


def _next_nonempty(nonempty: np.ndarray) -> np.ndarray:
    """(n, m + 1) int64: for each row, the smallest column >= c holding True (m where none), flattened."""
    n, m = nonempty.shape
    idx = np.where(nonempty, np.arange(m, dtype=np.int64), m)
    idx = np.concatenate([idx, np.full((n, 1), m, np.int64)], axis=1)
    return np.ascontiguousarray(np.minimum.accumulate(idx[:, ::-1], axis=1)[:, ::-1]).reshape(-1)


MAX_BUCKETS = 1 << 24  # cells in the box of buckets (about 0.7 GB of index arrays); a larger box: the k-d tree
MAX_MAGNITUDE_CELLS = 2.0 ** 20  # |coordinate| / cell beyond which float64 rounding nears the margins: the k-d tree


class Buckets:
    """Obstacle points (K, 2) sorted into grid cells of size ``cell`` centred on ``origin + (i, j) * cell``.

    ValueError for non-finite points, origin or cell (or a cell that is not positive). An empty point set,
    points spread over more than ``MAX_BUCKETS`` cells, or points, origin or cell centres farther than
    ``MAX_MAGNITUDE_CELLS`` cells from zero, give a ``Buckets`` whose every query the k-d tree answers
    (``self.tree_only``): the same numbers."""

    def __init__(self, points: np.ndarray, origin: np.ndarray, cell: float):
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        origin = np.asarray(origin, dtype=np.float64).reshape(2)
        self.cell = float(cell)
        self._tree = None
        if not (math.isfinite(self.cell) and self.cell > 0):
            raise ValueError(f"the bucket cell size must be a positive finite number (got {cell!r})")
        if not (np.isfinite(origin).all() and np.isfinite(pts).all()):
            raise ValueError("obstacle points and the grid origin must be finite; the scene holds NaN or "
                             "infinite coordinates")
        self.empty = len(pts) == 0
        if self.empty:
            pts = np.array([[1e9, 1e9]])
        # each point's cell, floor((p - origin) / cell + 0.5), column by column (compiled: one pass, no temporaries)
        x, y = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
        f0, f1 = np.empty(len(pts)), np.empty(len(pts))
        _cells_of(x, y, float(origin[0]), float(origin[1]), self.cell, f0, f1)
        lo_f = np.array([f0.min(), f1.min()])
        hi_f = np.array([f0.max(), f1.max()])
        reach = max(float(np.abs(x).max()), float(np.abs(y).max()), float(np.abs(origin).max())) / self.cell
        span = hi_f - lo_f + 1
        finite = bool(np.isfinite(lo_f).all() and np.isfinite(hi_f).all())  # min and max carry any inf or NaN
        self.tree_only = bool(self.empty or reach > MAX_MAGNITUDE_CELLS or not finite
                              or not float(span[0]) * float(span[1]) <= MAX_BUCKETS)  # NaN spans: the tree
        if self.tree_only:
            self._tree_only(pts)
            return
        lo = lo_f.astype(np.int64)
        self.nx, self.ny = (hi_f.astype(np.int64) - lo + 1).tolist()
        self.ox = float(origin[0] + lo[0] * self.cell)
        self.oy = float(origin[1] + lo[1] * self.cell)
        self.px, self.py = np.empty(len(pts)), np.empty(len(pts))
        self.start = np.zeros(self.nx * self.ny + 1, np.int64)
        _sort_into_buckets(f0, f1, int(lo[0]), int(lo[1]), self.ny, x, y, self.start, self.px, self.py)
        empty = (np.diff(self.start) == 0).reshape(self.nx, self.ny)
        self.next_j = _next_nonempty(~empty)
        self.next_i = _next_nonempty(np.ascontiguousarray(~empty.T))
        self.first = ndimage.distance_transform_cdt(empty, metric="chessboard").astype(np.int64).reshape(-1)

    def _tree_only(self, pts: np.ndarray) -> None:
        """No buckets: every query is answered by the k-d tree of ``pts``."""
        from scipy.spatial import cKDTree

        self.nx = self.ny = 0
        self.px, self.py = np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1])
        self._tree = cKDTree(pts)

    def distances(self, xy: np.ndarray) -> np.ndarray:
        """(N,) distance from each of the points ``xy`` (N, 2) to the nearest obstacle point."""
        q = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if not np.isfinite(q).all():  # as a k-d tree query refuses them
            raise ValueError("'x' must be finite, check for nan or inf values")
        if self.tree_only:
            return self._tree.query(q)[0] if len(q) else np.empty(0, np.float64)
        out = np.empty(len(q), np.float64)
        # queries more than a cell outside the box of buckets would scan rings of empty cells: a k-d tree
        # answers those (the same distances)
        lo = np.array([self.ox, self.oy]) - self.cell
        hi = np.array([self.ox + self.nx * self.cell, self.oy + self.ny * self.cell])
        outside = ((q < lo) | (q > hi)).any(axis=1)
        if outside.any():
            if self._tree is None:
                from scipy.spatial import cKDTree

                self._tree = cKDTree(np.c_[self.px, self.py])
            out[outside] = self._tree.query(q[outside])[0]
            q = q[~outside]
        if len(q):
            inside = out if not outside.any() else np.empty(len(q), np.float64)
            _search(np.ascontiguousarray(q[:, 0]), np.ascontiguousarray(q[:, 1]), self.px, self.py, self.start,
                    self.first, self.next_j, self.next_i, self.ox, self.oy, self.cell, self.nx, self.ny, inside)
            if outside.any():
                out[~outside] = inside
        return out


_OK: list = []


def available() -> bool:
    """True where the compiled search loads (compiled once, then from numba's cache)."""
    if not _OK:
        try:
            Buckets(np.zeros((1, 2)), np.zeros(2), 1.0).distances(np.zeros((1, 2)))
            _OK.append(True)
        except Exception:  # a broken numba / LLVM install: the k-d tree answers instead
            _OK.append(False)
    return _OK[0]


__all__ = ["Buckets", "available", "sample_segments"]
