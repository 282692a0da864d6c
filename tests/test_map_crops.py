"""Map crops: the node's frustum crop reused, hidden surfaces removed, the prior's error."""
import numpy as np
import pytest

from a2si_core.data.map_crops import MapCropConfig, crop_map, visible_mask
from a2si_core.geometry import invert_transform, make_transform, rotation_error_deg
from a2si_core.localization import frustum_mask

K = np.array([[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]])
SIZE = (120, 160)
SPACING = 0.025
EXACT = dict(prior_max_translation=0.0, prior_max_rotation_deg=0.0)


def _plane(z: float, half: float) -> np.ndarray:
    axis = np.arange(-half, half + 1e-9, SPACING)
    x, y = (a.ravel() for a in np.meshgrid(axis, axis))
    return np.stack([x, y, np.full_like(x, z)], 1)


def _project(points: np.ndarray) -> np.ndarray:
    return (points @ K.T)[:, :2] / points[:, 2:3]


@pytest.fixture
def scene():
    """In a camera at the map origin (identity pose): a wall 4 m ahead, a 40 cm panel 2 m
    ahead hiding part of it, and points the frustum must drop: behind the camera, far to
    the side, beyond the depth range."""
    wall, panel = _plane(4.0, 3.0), _plane(2.0, 0.2)
    outside = np.array([[0.0, 0.0, -1.0], [10.0, 0.0, 2.0], [0.0, 0.0, 8.0], [0.0, 0.0, 0.05]])
    points = np.concatenate([wall, panel, outside]).astype(np.float32)
    labels = np.repeat([0, 1, 2], [len(wall), len(panel), len(outside)])
    return points, labels


def test_crop_is_the_node_frustum_crop_without_visibility(scene):
    points, labels = scene
    T = make_transform(np.eye(3), [0.1, -0.05, 0.0])       # T_cam_from_map
    cfg = MapCropConfig(remove_hidden=False, **EXACT)
    crop = crop_map(points, T, K, SIZE, np.random.default_rng(0), cfg, SPACING)
    expected = np.flatnonzero(frustum_mask(points, T, K, SIZE, cfg.depth_min, cfg.depth_max,
                                           cfg.margin))
    assert np.array_equal(crop.indices, expected)
    assert not np.isin(crop.indices, np.flatnonzero(labels == 2)).any()
    assert np.array_equal(crop.points, points[crop.indices])       # still in the map frame


def test_crop_drops_a_hidden_surface_behind_a_nearer_one(scene):
    points, labels = scene
    crop = crop_map(points, np.eye(4), K, SIZE, np.random.default_rng(0),
                    MapCropConfig(**EXACT), SPACING)
    kept = np.zeros(len(points), bool)
    kept[crop.indices] = True
    in_frustum = frustum_mask(points, np.eye(4), K, SIZE, 0.1, 6.0, MapCropConfig().margin)
    assert not (kept & ~in_frustum).any()                          # only frustum points
    assert kept[(labels == 1) & in_frustum].all()                  # the near panel stays
    uv = _project(points[labels == 0])
    panel_uv = _project(points[labels == 1])
    lo, hi = panel_uv.min(0), panel_uv.max(0)
    wall_kept = kept[labels == 0]
    behind = np.all((uv > lo + 4) & (uv < hi - 4), axis=1)         # well inside its shadow
    beside = ~np.all((uv > lo - 8) & (uv < hi + 8), axis=1) & in_frustum[labels == 0]
    assert behind.sum() > 50 and not wall_kept[behind].any()
    assert wall_kept[beside].all()


def test_visible_mask_keeps_a_lone_surface_whole():
    wall = _plane(3.0, 1.0)
    assert visible_mask(wall, K, SIZE, 0.25, SPACING, MapCropConfig()).all()
    with pytest.raises(ValueError, match="in front"):
        visible_mask(wall - [0, 0, 5.0], K, SIZE, 0.25, SPACING, MapCropConfig())


def test_prior_error_is_bounded_and_seeded(scene):
    points, _ = scene
    cfg = MapCropConfig(prior_max_translation=0.1, prior_max_rotation_deg=5.0)
    T = make_transform(np.eye(3), [0.0, 0.0, 0.5])
    moves, turns = [], []
    for seed in range(20):
        crop = crop_map(points, T, K, SIZE, np.random.default_rng(seed), cfg, SPACING)
        A, B = invert_transform(T), invert_transform(crop.T_cam_from_map_prior)
        moves.append(np.linalg.norm(A[:3, 3] - B[:3, 3]))
        turns.append(rotation_error_deg(A[:3, :3], B[:3, :3]))
    assert max(moves) <= 0.1 and max(turns) <= 5.0 and max(moves) > 0.05
    a = crop_map(points, T, K, SIZE, np.random.default_rng(7), cfg, SPACING)
    b = crop_map(points, T, K, SIZE, np.random.default_rng(7), cfg, SPACING)
    assert np.array_equal(a.indices, b.indices)
    # too few points left: no crop
    assert crop_map(points[:10], T, K, SIZE, np.random.default_rng(0), cfg, SPACING) is None
    with pytest.raises(ValueError, match="depth_min"):
        MapCropConfig(depth_min=7.0)
