"""a2si_core.localization: the per-map cell index's frustum crop equals the plain crop, looks
up a bounded number of cells whatever the map's size, and the global search's grid stays
bounded with a far outlier point."""
import tracemalloc

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from a2si_core.geometry import make_transform
from a2si_core.localization import MapIndex, frustum_mask, grid_crops, map_content_hash
from a2si_core.search_grid import occupied_grid_crops

K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
SIZE = (480, 640)


def _room(rng, n=60_000, dtype=np.float32):
    """Points on the walls, floor and clutter of a 8 m x 6 m x 3 m room, plus a stray point."""
    extent = np.array([8.0, 6.0, 3.0])
    walls = rng.uniform(0, extent, (n, 3))
    axis = rng.integers(0, 3, n)                      # each point pushed onto one face
    walls[np.arange(n), axis] = np.where(rng.random(n) < 0.5, 0.0, extent[axis])
    clutter = rng.uniform([1, 1, 0], [7, 5, 2], (n // 4, 3))
    return np.concatenate([walls, clutter, [[250.0, -40.0, 9.0]]]).astype(dtype)


def _poses(rng, count):
    for _ in range(count):
        R = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        centre = rng.uniform([-2, -2, -1], [10, 8, 4])
        yield make_transform(R, -R @ centre)       # T_cam_from_map of a camera at ``centre``


@pytest.mark.parametrize("dtype,cell", [(np.float32, 1.0), (np.float64, 0.37), (np.float32, 5.0)])
def test_index_crop_equals_the_plain_crop(dtype, cell):
    rng = np.random.default_rng(0)
    pts = _room(rng, dtype=dtype)
    index = MapIndex(pts, cell_size=cell)
    settings = [(0.1, 6.0, 0.25), (0.0, 2.0, 0.0), (1.0, 30.0, 1.0), (0.1, 300.0, 0.25)]
    nonempty = 0
    for i, T in enumerate(_poses(rng, 60)):
        d0, d1, margin = settings[i % len(settings)]
        plain = np.flatnonzero(frustum_mask(pts, T, K, SIZE, d0, d1, margin))
        np.testing.assert_array_equal(index.crop(T, K, SIZE, d0, d1, margin), plain)
        nonempty += len(plain) > 0
    assert nonempty > 20
    # points exactly on cell faces and the camera inside a cell change nothing
    grid = np.stack(np.meshgrid(*[np.arange(0, 4, 0.5)] * 3, indexing="ij"), -1).reshape(-1, 3)
    on_faces = MapIndex(grid, cell_size=1.0)
    T = make_transform(np.eye(3), [-1.5, -1.5, 0.25])
    np.testing.assert_array_equal(on_faces.crop(T, K, SIZE, 0.1, 6.0, 0.25),
                                  np.flatnonzero(frustum_mask(grid, T, K, SIZE, 0.1, 6.0, 0.25)))


def test_index_tests_the_same_cells_whatever_the_map_size():
    """Copies of the room 100 m apart: the crop at a pose in the first copy looks up and tests
    the same cells as in the room alone, and returns the same points."""
    rng = np.random.default_rng(1)
    room = _room(rng)[:-1]
    big = np.concatenate([room + np.float32([100.0 * k, 0, 0]) for k in range(40)])
    small_index, big_index = MapIndex(room), MapIndex(big)
    assert big_index.num_cells > 30 * small_index.num_cells
    T = make_transform(np.eye(3), [-4.0, -3.0, 1.0])    # camera at (4, 3, -1) looking along +z
    centre = np.array([4.0, 3.0, -1.0])
    radius = 12.0
    assert len(big_index._candidate_cells(centre, radius)) == \
        len(small_index._candidate_cells(centre, radius))
    np.testing.assert_array_equal(big_index.crop(T, K, SIZE, 0.1, 6.0, 0.25),
                                  small_index.crop(T, K, SIZE, 0.1, 6.0, 0.25))


def test_index_inputs_and_content_key():
    pts = np.random.default_rng(2).uniform(0, 5, (1000, 3)).astype(np.float32)
    assert MapIndex(pts).key == map_content_hash(pts.copy()) != map_content_hash(pts[:-1])
    assert map_content_hash(pts) != map_content_hash(pts.astype(np.float64))
    with pytest.raises(ValueError, match="NaN"):
        MapIndex(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match="non-empty"):
        MapIndex(np.zeros((0, 3)))
    with pytest.raises(ValueError, match="depth_min"):
        MapIndex(pts).crop(np.eye(4), K, SIZE, 5.0, 1.0, 0.0)


def test_global_search_grid_stays_bounded_with_a_far_outlier():
    """grid_crops is the occupied-cell search: a point 400 m from a 6 m room adds one candidate,
    not a 201^3 grid of centres (25 s and 830 MB with the dense grid it replaced)."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 6, (50_000, 3)).astype(np.float32)
    pts[0] = (400.0, 400.0, 400.0)
    tracemalloc.start()
    try:
        crops = grid_crops(pts, 4.0, 2.0, min_points=50, max_crops=50)
        peak_mb = tracemalloc.get_traced_memory()[1] / 2 ** 20
    finally:
        tracemalloc.stop()
    assert len(crops) == 50 and all(0 not in c for c in crops)
    assert peak_mb < 40, peak_mb
    for a, b in zip(crops, occupied_grid_crops(pts, 4.0, 2.0, 50, 50)):
        np.testing.assert_array_equal(a, b)
