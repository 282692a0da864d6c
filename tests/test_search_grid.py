"""a2si_core.search_grid: global-search crops over occupied cells, bounded whatever the extent,
the same crops as the dense grid of the committed ``localization.grid_crops``."""
import tracemalloc

import numpy as np
import pytest
from scipy.spatial import cKDTree

from a2si_core.search_grid import occupied_grid_crops


def dense_grid_crops(points, crop_size, stride, min_points, max_crops):
    """The committed ``localization.grid_crops`` (commit 6542ce2), kept here as the reference
    while that file changes: every centre ``lo + stride * k`` of the bounding box, the points
    within ``crop_size / 2`` of it on every axis (a KD-tree's Chebyshev ball), the most
    populated first (ties in grid order), at least ``min_points``."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    counts = np.floor((hi - lo) / stride).astype(int) + 1
    axes = [lo[d] + stride * np.arange(counts[d]) for d in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    tree = cKDTree(points)
    sizes = tree.query_ball_point(centres, r=crop_size / 2, p=np.inf, return_length=True)
    order = [i for i in np.argsort(-sizes, kind="stable") if sizes[i] >= min_points][:max_crops]
    crops = tree.query_ball_point(centres[order], r=crop_size / 2, p=np.inf)
    return [np.asarray(sorted(c), dtype=np.int64) for c in crops]


@pytest.mark.parametrize("crop_size,stride,dtype,stray", [
    (4.0, 2.0, np.float64, False),      # the node's defaults
    (3.0, 1.0, np.float32, False),      # float32 maps, as the node holds them
    (2.5, 0.7, np.float64, True),       # crop not a multiple of the stride, far points
    (1.5, 2.0, np.float32, True),       # crops smaller than the pitch: some points in none
])
def test_same_crops_as_the_dense_grid(crop_size, stride, dtype, stray):
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 10, (4000, 3)).astype(dtype)
    if stray:
        pts[:10] += 25.0               # far enough to leave most dense centres empty
    dense = dense_grid_crops(pts, crop_size, stride, min_points=10, max_crops=1000)
    sparse = occupied_grid_crops(pts, crop_size, stride, min_points=10, max_crops=1000)
    assert len(dense) == len(sparse) > 0
    for a, b in zip(dense, sparse):
        np.testing.assert_array_equal(a, b)
    few = occupied_grid_crops(pts, crop_size, stride, min_points=10, max_crops=3)
    assert len(few) == min(3, len(dense))
    for a, b in zip(dense, few):
        np.testing.assert_array_equal(a, b)


def test_a_stray_point_400_m_away_costs_nothing():
    rng = np.random.default_rng(2)
    pts = rng.uniform(0, 6, (100_000, 3)).astype(np.float32)   # a 6 m room
    pts[0] = (400.0, 400.0, 400.0)
    # The dense grid would have 201^3 = 8.1 M centres; the occupied cells need a few hundred
    # (centre, cell) pairs, so a bound of 5,000 pairs is never reached.
    tracemalloc.start()
    try:
        crops = occupied_grid_crops(pts, 4.0, 2.0, min_points=50, max_crops=1000,
                                    max_pairs=5_000)
        peak_mb = tracemalloc.get_traced_memory()[1] / 2 ** 20
    finally:
        tracemalloc.stop()
    assert len(crops) == 64                    # centres 0, 2, 4, 6 m per axis over the room
    assert all(0 not in c for c in crops)      # the stray point is in no kept crop
    assert all(len(c) >= 50 for c in crops)
    assert peak_mb < 60, peak_mb               # ~7 MB of output crops, the rest temporaries
    # the stray point alone is one candidate crop, dropped by min_points
    assert occupied_grid_crops(pts, 4.0, 2.0, min_points=1, max_crops=1000)[-1].tolist() == [0]


def test_bounded_cost_is_enforced_and_inputs_are_checked():
    pts = np.random.default_rng(3).uniform(0, 20, (20_000, 3))
    with pytest.raises(ValueError, match="max_pairs"):
        occupied_grid_crops(pts, 4.0, 0.25, 10, 50, max_pairs=100_000)
    with pytest.raises(ValueError, match="min_points"):
        occupied_grid_crops(pts, 4.0, 2.0, 0, 50)
    with pytest.raises(ValueError, match="NaN"):
        occupied_grid_crops(np.array([[0.0, 0.0, np.nan]]), 4.0, 2.0, 1, 50)
    with pytest.raises(ValueError, match="non-empty"):
        occupied_grid_crops(np.zeros((0, 3)), 4.0, 2.0, 1, 50)
    with pytest.raises(ValueError, match="int64"):
        occupied_grid_crops(np.array([[0.0, 0, 0], [1e7, 1e7, 1e7]]), 4.0, 0.05, 1, 5)
