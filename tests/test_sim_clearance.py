"""The compiled obstacle-distance search of navigation grids gives a k-d tree's numbers, bit for bit."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

clearance_kernel = pytest.importorskip("metricnet_data.sim.clearance_kernel")


def _points(rng):
    # wall-like samples every centimetre along random segments, plus scattered cell centres, as a grid holds
    a, b = rng.uniform(0, 6, (40, 2)), rng.uniform(0, 6, (40, 2))
    t = np.linspace(0, 1, 300)[:, None, None]
    walls = (a + t * (b - a)).reshape(-1, 2)
    return np.concatenate([walls, np.round(rng.uniform(0, 6, (200, 2)) / 0.05) * 0.05])


def test_distances_equal_a_kd_tree_query():
    assert clearance_kernel.available()
    rng = np.random.default_rng(0)
    pts = _points(rng)
    origin, cell = np.array([-0.3, -0.2]), 0.05
    ij = np.stack(np.meshgrid(np.arange(130), np.arange(126), indexing="ij"), -1).reshape(-1, 2)
    cells = origin + ij * cell  # cell centres, as build_navgrids queries them
    scattered = rng.uniform(-1, 7, (3000, 2))  # arbitrary points, as NavGrid.clearance queries them
    far = rng.uniform(-50, 50, (200, 2))  # well outside the grid
    q = np.concatenate([cells, scattered, far, pts[:50]])
    got = clearance_kernel.Buckets(pts, origin, cell).distances(q)
    assert np.array_equal(got, cKDTree(pts).query(q)[0])


def test_a_single_far_point_and_non_finite_queries():
    b = clearance_kernel.Buckets(np.array([[1e9, 1e9]]), np.zeros(2), 0.05)
    q = np.array([[0.0, 0.0], [3.0, -2.0]])
    assert np.array_equal(b.distances(q), cKDTree(np.array([[1e9, 1e9]])).query(q)[0])
    with pytest.raises(ValueError, match="finite"):
        b.distances(np.array([[np.nan, 0.0]]))


def test_sparse_buckets_and_queries_at_the_box_edge_equal_a_kd_tree_query():
    # a few points far apart: long runs of empty buckets along every side of the rings, and queries up to a cell
    # outside the box of buckets (searched, not handed to the k-d tree)
    rng = np.random.default_rng(3)
    pts = np.concatenate([rng.uniform(0, 4, (7, 2)), [[0.0, 0.0], [4.0, 4.0], [0.0, 4.0]], rng.normal(2, 0.01, (40, 2))])
    origin, cell = np.array([0.013, -0.021]), 0.05
    ij = np.stack(np.meshgrid(np.arange(-1, 82), np.arange(-1, 82), indexing="ij"), -1).reshape(-1, 2)
    q = np.concatenate([origin + ij * cell, rng.uniform(-0.04, 4.04, (2000, 2))])
    got = clearance_kernel.Buckets(pts, origin, cell).distances(q)
    assert np.array_equal(got, cKDTree(pts).query(q)[0])


def test_queries_in_path_order_repeated_and_on_the_points_equal_a_kd_tree_query():
    # each query starts from a bound given by the one before it (its distance plus the step): steps of a few
    # millimetres, repeats, queries on obstacle points (distance 0) and jumps across the grid
    rng = np.random.default_rng(5)
    pts = _points(rng)
    origin, cell = np.array([0.01, -0.02]), 0.05
    walk = np.cumsum(np.concatenate([[[3.0, 3.0]], rng.normal(0, 0.004, (3000, 2))]), axis=0)
    on = pts[rng.integers(len(pts), size=300)]
    q = np.concatenate([walk, walk[::-1], np.repeat(walk[:50], 3, axis=0), on, np.repeat(on[:20], 2, axis=0),
                        rng.permutation(np.concatenate([walk[:500], on]))])
    got = clearance_kernel.Buckets(pts, origin, cell).distances(q)
    assert np.array_equal(got, cKDTree(pts).query(q)[0])


# ---------------------------------------------------------------------------------------------- hostile point sets
# The compiled search has no bounds checks: every crafted point set either gives a k-d tree's numbers or a
# ValueError when the buckets are made, never a crash or a read outside its arrays.

def _kd(pts, q):
    return cKDTree(np.asarray(pts, np.float64).reshape(-1, 2)).query(q)[0]


def _queries(rng, lo, hi, cell):
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    inside = rng.uniform(lo - 2 * cell, hi + 2 * cell, (500, 2))
    far = np.array([[1e30, -1e30], [-1e30, 1e30], [1e300, 0.0], [0.0, -1e300], [1e6, 1e6]])
    return np.concatenate([inside, far])


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_points_origin_or_cell_are_refused(bad):
    pts = np.array([[0.0, 0.0], [1.0, bad], [2.0, 2.0]])
    with pytest.raises(ValueError, match="finite"):
        clearance_kernel.Buckets(pts, np.zeros(2), 0.05)
    with pytest.raises(ValueError, match="finite"):
        clearance_kernel.Buckets(np.zeros((3, 2)), np.array([bad, 0.0]), 0.05)
    with pytest.raises(ValueError, match="cell"):
        clearance_kernel.Buckets(np.zeros((3, 2)), np.zeros(2), bad)
    with pytest.raises(ValueError, match="cell"):
        clearance_kernel.Buckets(np.zeros((3, 2)), np.zeros(2), 0.0)


def test_huge_coordinates_and_huge_boxes_are_answered_as_a_kd_tree():
    rng = np.random.default_rng(5)
    near = rng.uniform(0, 3, (200, 2))
    cases = {
        "a 1e30 vertex": np.concatenate([near, [[1e30, 0.5]]]),
        "everything at 1e30": np.array([[1e30, 1e30], [1e30 + 1e15, 1e30]]),
        "a box of 36 M cells": np.concatenate([near, [[300.0, 300.0]]]),
        "a thin box 1e7 m long": np.array([[0.0, 0.0], [1e7, 0.0]]),
    }
    for what, pts in cases.items():
        b = clearance_kernel.Buckets(pts, np.zeros(2), 0.05)
        assert b.tree_only, what
        q = _queries(rng, [0, 0], [3, 3], 0.05)
        assert np.array_equal(b.distances(q), _kd(pts, q)), what


def test_degenerate_point_sets_equal_a_kd_tree_query():
    rng = np.random.default_rng(7)
    origin, cell = np.array([0.013, -0.021]), 0.05
    edges = origin + (np.arange(-3, 30)[:, None] + 0.5) * cell  # exactly on the boundaries between buckets
    cases = {
        "one point": np.array([[1.0, 1.0]]),
        "duplicates in one cell": np.repeat([[0.51, 0.49]], 50, axis=0),
        "a cloud inside one cell": 0.5 + rng.uniform(-0.02, 0.02, (300, 2)),
        "points on bucket edges": np.c_[edges[:, 0], edges[::-1, 1]],
        "a grid of bucket corners": np.stack(np.meshgrid(edges[::4, 0], edges[::4, 1]), -1).reshape(-1, 2),
        "a zero-area sliver (collinear)": np.c_[np.linspace(0, 1, 101), 0.3 + np.linspace(0, 1, 101) * 1e-12],
        "one row of buckets": np.c_[np.linspace(-1, 2, 400), np.full(400, 0.2)],
        "far from zero, inside the margin": 4e4 + rng.uniform(0, 2, (300, 2)),
    }
    for what, pts in cases.items():
        b = clearance_kernel.Buckets(pts, origin, cell)
        assert not b.tree_only, what
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        q = np.concatenate([_queries(rng, lo, hi, cell), pts, edges, pts + cell / 2, pts - cell / 2])
        assert np.array_equal(b.distances(q), _kd(pts, q)), what


def test_an_empty_point_set_and_empty_queries():
    b = clearance_kernel.Buckets(np.zeros((0, 2)), np.zeros(2), 0.05)
    assert b.empty and b.tree_only
    q = np.array([[0.0, 0.0], [5.0, -3.0]])
    assert np.array_equal(b.distances(q), _kd([[1e9, 1e9]], q))
    assert b.distances(np.zeros((0, 2))).shape == (0,)
    assert clearance_kernel.Buckets(np.ones((4, 2)), np.zeros(2), 0.05).distances(np.zeros((0, 2))).shape == (0,)


def test_compiled_section_samples_and_bucket_order_equal_numpys():
    """The compiled loops that sample cross-sections and sort points into buckets give numpy's arrays: the same
    samples (zero-length and centimetre-long segments too), a stable sort's order and the bucket offsets."""
    from metricnet_data.sim.navgrid import _sample_segments

    rng = np.random.default_rng(2)
    seg = rng.uniform(-3, 7, (500, 2, 2))
    seg[:20, 1] = seg[:20, 0]  # zero length
    seg[20:40, 1] = seg[20:40, 0] + 0.004
    assert np.array_equal(_sample_segments(seg, 0.01), _sample_segments(seg, 0.01, compiled=False))
    assert _sample_segments(seg[:0], 0.01).shape == (0, 2)
    pts = np.concatenate([_points(rng), np.repeat(_points(rng)[:30], 3, axis=0)])
    origin, cell = np.array([-0.3, -0.2]), 0.05
    b = clearance_kernel.Buckets(pts, origin, cell)
    ij = np.floor((pts - origin) / cell + 0.5).astype(np.int64)
    lo = ij.min(axis=0)
    key = (ij[:, 0] - lo[0]) * b.ny + (ij[:, 1] - lo[1])
    order = np.argsort(key, kind="stable")
    assert np.array_equal(b.px, pts[order, 0]) and np.array_equal(b.py, pts[order, 1])
    assert np.array_equal(b.start, np.concatenate([[0], np.cumsum(np.bincount(key, minlength=b.nx * b.ny))]))
