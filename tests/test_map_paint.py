"""Painting a map without colours from the camera's images (a2si_core.map_paint) and the
Localizer's use of it: the textured plane of test_flow_tracking, whose map points carry no
colours, seen from known poses."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from a2si_core.geometry import make_transform
from a2si_core.localizer import REGISTERED, Localizer
from a2si_core.map_paint import MapPaint, PaintConfig
from a2si_core.node_params import defaults
from tests.test_flow_tracking import (K, SECOND, SHAPE, _errors, _plane_points, _pose,
                                      _Registrar, _texture, _view)


def _two_planes() -> np.ndarray:
    """The plane z = DEPTH, and a second one 1 m behind it that the camera cannot see."""
    front = _plane_points(0.01)
    back = front + [0.0, 0.0, 1.0]
    return np.vstack([front, back]).astype(np.float32)


def _projection(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(pixel rows and columns of ``points`` seen by the identity camera), not rounded."""
    uv = points[:, :2] / points[:, 2:] * K[0, 0] + K[:2, 2]
    return uv[:, 1], uv[:, 0]


def test_the_points_in_front_take_the_images_colours_and_the_hidden_ones_none():
    texture = _texture()
    points = _two_planes()
    n_front = len(points) // 2
    paint = MapPaint(len(points), PaintConfig(enabled=True))
    num = paint.paint(np.dstack([texture] * 3), K, np.eye(4), points, np.arange(len(points)),
                      0.01)
    assert num == paint.num_painted > 1000
    assert not paint.painted[n_front:].any()             # behind the front plane
    painted = np.flatnonzero(paint.painted)
    rows, cols = _projection(points[painted])
    # the image's colour where each point projects (between pixels: interpolated), away
    # from the border
    expected = cv2.remap(texture, cols.astype(np.float32)[None], rows.astype(np.float32)[None],
                         cv2.INTER_LINEAR)[0]
    assert np.abs(paint.colors[painted, 0].astype(int) - expected).max() <= 1
    b = paint.cfg.border_px
    assert cols.min() >= b and cols.max() <= SHAPE[1] - 1 - b
    assert rows.min() >= b and rows.max() <= SHAPE[0] - 1 - b
    # every front point well inside the image is painted
    rows, cols = _projection(points[:n_front])
    inner = (cols > b + 1) & (cols < SHAPE[1] - b - 2) & (rows > b + 1) & (rows < SHAPE[0] - b - 2)
    assert paint.painted[:n_front][inner].all()


def test_a_painted_point_keeps_its_first_colour():
    texture = _texture()
    points = _two_planes()
    paint = MapPaint(len(points), PaintConfig(enabled=True))
    paint.paint(np.dstack([texture] * 3), K, np.eye(4), points, np.arange(len(points)), 0.01)
    before = paint.colors.copy()
    # a grey image, from a camera moved sideways: only the points it newly sees are painted
    moved = _pose(0.0, [-0.2, 0.0, 0.0])
    num = paint.paint(255 - texture, K, moved, points, np.arange(len(points)), 0.01)
    assert 0 < num < 0.3 * paint.num_painted
    old = before.any(axis=1)
    assert np.array_equal(paint.colors[old], before[old])
    new = paint.painted & ~old
    assert (paint.colors[new, 0] == paint.colors[new, 2]).all()       # grey as grey


def test_the_view_is_the_painted_part_of_a_crop():
    texture = _texture()
    points = _two_planes()
    paint = MapPaint(len(points), PaintConfig(enabled=True))
    crop = np.arange(len(points))
    view_points, view_colors = paint.view(points, crop)
    assert view_colors is None and len(view_points) == len(points)
    paint.paint(np.dstack([texture] * 3), K, np.eye(4), points, crop, 0.01)
    view_points, view_colors = paint.view(points, crop)
    assert len(view_points) == len(view_colors) == paint.num_painted
    assert np.array_equal(view_colors, paint.colors[paint.painted])


def test_the_painted_cloud_is_the_painted_points_and_each_change_is_a_new_version():
    texture = _texture()
    points = _two_planes()
    paint = MapPaint(len(points), PaintConfig(enabled=True))
    other = MapPaint(len(points), PaintConfig(enabled=True))
    assert paint.version != other.version               # two maps' paints never share one
    empty_points, empty_colors = paint.painted_cloud(points)
    assert empty_points.shape == (0, 3) and empty_colors.shape == (0, 3)
    before = paint.version
    paint.paint(np.dstack([texture] * 3), K, np.eye(4), points, np.arange(len(points)), 0.01)
    assert paint.version != before
    cloud, colors = paint.painted_cloud(points)
    assert len(cloud) == len(colors) == paint.num_painted
    assert np.array_equal(cloud, points[paint.painted])
    assert np.array_equal(colors, paint.colors[paint.painted]) and colors.dtype == np.uint8
    # nothing new painted: the same version; cleared: a new one and nothing painted
    painted = paint.version
    assert paint.paint(np.dstack([texture] * 3), K, np.eye(4), points,
                       np.arange(len(points)), 0.01) == 0
    assert paint.version == painted
    paint.clear()
    assert paint.version != painted and len(paint.painted_cloud(points)[0]) == 0
    with pytest.raises(ValueError, match="map of"):
        paint.painted_cloud(points[:5])


def test_a_seed_paints_the_map_points_an_earlier_paint_holds():
    texture = _texture()
    points = _two_planes()
    earlier = MapPaint(len(points), PaintConfig(enabled=True))
    earlier.paint(np.dstack([texture] * 3), K, np.eye(4), points, np.arange(len(points)), 0.01)
    kept_points, kept_colors = earlier.painted_cloud(points)
    paint = MapPaint(len(points), PaintConfig(enabled=True))
    # the same map again, its points a little moved (fused anew): each takes its colour
    moved = points + np.float32([0.002, 0.0, 0.0])
    assert paint.seed(moved, kept_points, kept_colors, 0.005) == earlier.num_painted
    assert np.array_equal(paint.painted, earlier.painted)
    assert np.array_equal(paint.colors, earlier.colors)
    # painting goes on around what was seeded; a seed keeps what is painted
    assert paint.seed(moved, kept_points[:10], np.zeros((10, 3), np.uint8), 0.005) == 0
    with pytest.raises(ValueError, match="colours"):
        paint.seed(moved, kept_points, kept_colors[:3], 0.005)


def test_the_global_search_runs_on_the_paint_an_earlier_run_gave_the_map():
    texture = _texture()
    points = _plane_points(0.01).astype(np.float32)
    earlier = MapPaint(len(points), PaintConfig(enabled=True))
    earlier.paint(np.dstack([texture] * 3), K, np.eye(4), points, np.arange(len(points)), 0.01)
    kept = earlier.painted_cloud(points)
    p = {**defaults(), "mode": "map", "global_search": True, "view_matching": "on"}
    loc = Localizer(_Registrar(np.eye(4)), p, map_mode=True)
    searched = []
    loc._search_views = lambda image, K, pts, colors, index, frame: (
        searched.append((pts, colors)) or (None, "", "stand-in search"))
    message = loc.set_map(points, None, "map", kept)
    assert f"{len(kept[0])} points painted as before" in message
    assert loc.map_paint.num_painted == len(kept[0]) and loc.map_colors is None
    loc.localize(np.dstack([texture] * 3), K, SECOND)
    assert np.array_equal(searched[0][0], kept[0]) and np.array_equal(searched[0][1], kept[1])
    # the same map again keeps its paint; a map with colours takes none
    loc.set_map(points, None, "map", kept)
    assert loc.map_paint.num_painted == len(kept[0])
    with pytest.raises(ValueError, match="takes no paint"):
        loc.set_map(points, np.zeros((len(points), 3), np.uint8), "map", kept)


def test_bad_input_and_settings_are_named():
    with pytest.raises(ValueError, match="map of 10 points"):
        MapPaint(10).paint(_texture(), K, np.eye(4), np.zeros((11, 3)), np.arange(3), 0.01)
    for field, value in (("scale", 0.0), ("surface_tolerance", -1.0), ("min_view_points", 0)):
        with pytest.raises(ValueError, match=field):
            PaintConfig(**{field: value})


def _localizer(reg, **params):
    p = {**defaults(), "mode": "map", "global_search": False, "flow_tracking": True,
         "map_alignment": True, "trust_initial_pose": True, "paint_map": True, **params}
    loc = Localizer(reg, p, map_mode=True)
    loc.set_map(_plane_points(0.01).astype(np.float32), None, "map")     # no colours
    loc.set_prior(np.eye(4))
    return loc


@pytest.mark.parametrize("paint_map, trust", [(True, True), (False, True), (True, False)])
def test_a_trusted_start_is_the_pose_and_paints_the_map(paint_map, trust):
    texture = _texture()
    off = _pose(1.5, [0.08, 0.0, 0.0])           # the network's pose, 8 cm off the start
    reg = _Registrar(off)
    loc = _localizer(reg, paint_map=paint_map, trust_initial_pose=trust)
    out = loc.localize(np.dstack([texture] * 3), K, SECOND)
    assert out.status == REGISTERED, out.message
    position = _errors(out.T_cam_from_cloud, np.eye(4))[0]
    if paint_map and trust:
        # the trusted start is the pose, the network does not run
        assert position < 0.005 and reg.calls == 0, out.message
        assert "the initial pose, trusted" in out.message and "painted" in out.message
        assert loc.map_paint.num_painted > 1000
    else:
        # the network's pose as it was; the network alone paints nothing
        assert position == pytest.approx(0.08, abs=1e-6) and "aligned" not in out.message
        assert loc.map_paint.num_painted == 0


def test_the_flow_is_aligned_to_the_painted_map_and_paints_further():
    texture = _texture()
    loc = _localizer(_Registrar(np.eye(4)), map_alignment_interval=2, max_speed=0.0,
                     max_translation_jump=0.0)
    assert loc.localize(np.dstack([texture] * 3), K, SECOND).status == REGISTERED
    painted_first = loc.map_paint.num_painted
    # the flow's anchor made 8 cm off, as a drift the colourless map could not mend
    loc.flow.D = make_transform(np.eye(3), [0.08, 0.0, 0.0])
    errors = []
    for step in range(1, 6):
        T_true = _pose(0.5 * step, [0.03 * step, 0.0, 0.0])
        out = loc.localize(np.dstack([_view(texture, T_true)] * 3), K,
                           SECOND + step * SECOND // 10)
        assert out.status == REGISTERED and "optical flow" in out.message, out.message
        errors.append(_errors(out.T_cam_from_cloud, T_true)[0])
    assert errors[0] > 0.07 and max(errors[1:]) < 0.015, errors
    # painted further after each alignment, from the corrected poses
    assert loc.map_paint.num_painted > painted_first
    # a new trusted start paints anew: nothing of the old colours is kept
    loc.flow.D = np.eye(4)
    loc.set_prior(_pose(0.0, [0.05, 0.0, 0.0]))
    out = loc.localize(np.full((*SHAPE, 3), 200, np.uint8), K, 2 * SECOND)
    assert out.status == REGISTERED and "the initial pose, trusted" in out.message
    assert (loc.map_paint.colors[loc.map_paint.painted] == 200).all()
    # the painted map: the painted points, their colours, the map's frame and its version
    points, colors, frame, version = loc.painted_map()
    assert len(points) == len(colors) == loc.map_paint.num_painted and frame == "map"
    assert np.array_equal(points, loc.map_points[loc.map_paint.painted])
    assert (colors == 200).all() and version == loc.map_paint.version
    # a new map (colourless) starts unpainted; a map with colours has no paint
    loc.set_map(_plane_points(0.02).astype(np.float32), None, "map")
    assert loc.map_paint.num_painted == 0 and loc.painted_map() is None
    points = _plane_points(0.02).astype(np.float32)
    loc.set_map(points, np.full((len(points), 3), 100, np.uint8), "map")
    assert loc.map_paint is None and loc.painted_map() is None


def test_a_network_pose_the_painted_colours_do_not_confirm_is_refused():
    texture = _texture()
    far = _pose(0.0, [0.6, 0.0, 0.0])            # the network's pose, 0.6 m off
    loc = _localizer(_Registrar(far, far), max_speed=0.0, max_translation_jump=0.0,
                     max_rotation_jump=0.0)
    assert loc.localize(np.dstack([texture] * 3), K, SECOND).status == REGISTERED
    # the flow's tracks are dropped (as when they are lost): the network registers the image
    T_true = _pose(0.3, [0.01, 0.0, 0.0])
    loc.flow_stale = True
    out = loc.localize(np.dstack([_view(texture, T_true)] * 3), K, SECOND + SECOND // 10)
    # refused; the prediction, aligned to the painted colours, is the pose
    assert out.status == REGISTERED, out.message
    assert "the colours painted on the map do not confirm it" in out.message
    assert _errors(out.T_cam_from_cloud, T_true)[0] < 0.015
    # an image the prediction does not align to either: rejected, saying why
    loc.flow_stale = True
    out = loc.localize(np.full((*SHAPE, 3), 128, np.uint8), K, SECOND + 2 * SECOND // 10)
    assert out.status != REGISTERED
    assert "the colours painted on the map do not confirm it" in out.message


def test_a_view_step_pose_the_painted_colours_do_not_confirm_is_refused_too():
    """A view-step pose (the search on an earlier run's paint) is held to the painted colours
    as a network pose is: a paint holds only what was seen, and its look-alikes fool the view
    step (a blank image here: nothing aligns)."""
    class _ViewRegistrar(_Registrar):
        def register(self, *args, **kwargs):
            res = super().register(*args, **kwargs)
            res.pose_source, res.view_inliers = "view", 100
            return res

    texture = _texture()
    off = _pose(0.0, [0.02, 0.0, 0.0])
    loc = _localizer(_ViewRegistrar(off, off), max_speed=0.0, max_translation_jump=0.0,
                     max_rotation_jump=0.0)
    assert loc.localize(np.dstack([texture] * 3), K, SECOND).status == REGISTERED
    loc.flow_stale = True
    out = loc.localize(np.full((*SHAPE, 3), 128, np.uint8), K, SECOND + SECOND // 10)
    assert out.status != REGISTERED
    assert "the colours painted on the map do not confirm it" in out.message


@pytest.mark.parametrize("network_search", [True, False])
def test_without_colours_or_paint_the_network_search_is_a_choice(network_search):
    """network_search off: a map without colours and no start gets no search (the network's
    is mostly wrong in unseen rooms), and the message says what would start it."""
    reg = _Registrar(np.eye(4))
    p = {**defaults(), "mode": "map", "global_search": True, "network_search": network_search,
         "global_crop_size": 4.0, "global_stride": 4.0, "global_max_crops": 1}
    loc = Localizer(reg, p, map_mode=True)
    loc.set_map(_plane_points(0.01).astype(np.float32), None, "map")
    out = loc.localize(np.dstack([_texture()] * 3), K, SECOND)
    if network_search:
        assert reg.calls >= 1 and "global search" in out.message, out.message
    else:
        assert reg.calls == 0 and out.status != REGISTERED
        assert "network_search is off" in out.message and "map_paint_file" in out.message
