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
