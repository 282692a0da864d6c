"""The alignment of an image to a coloured map (a2si_core.map_alignment) and the Localizer's
use of it: a textured plane whose map points carry the texture's colours, seen from known
poses (the images are the first view warped by the plane's homography, as in
test_flow_tracking), so the refined pose can be checked against the truth."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from a2si_core.geometry import make_transform
from a2si_core.localizer import REGISTERED, REJECTED, Localizer
from a2si_core.map_alignment import AlignConfig, MapAligner, map_spacing
from a2si_core.node_params import defaults
from tests.test_flow_tracking import (DEPTH, K, SECOND, SHAPE, _errors, _plane_points, _pose,
                                      _Registrar, _texture, _view)


def _colored_plane(texture: np.ndarray, step: float = 0.01):
    """(N, 3) points of the plane z = DEPTH and (N, 3) uint8 colours: the texture where the
    identity camera sees each point (grey where it sees none)."""
    points = _plane_points(step)
    uv = np.round(points[:, :2] / DEPTH * K[0, 0] + K[:2, 2]).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < SHAPE[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < SHAPE[0])
    grey = np.full(len(points), 128, np.uint8)
    grey[inside] = texture[uv[inside, 1], uv[inside, 0]]
    return points, np.repeat(grey[:, None], 3, axis=1)


def test_a_pose_a_few_centimetres_off_comes_back_to_the_truth():
    texture = _texture()
    points, colors = _colored_plane(texture)
    T_true = _pose(2.0, [0.05, 0.0, 0.02])
    image = _view(texture, T_true)
    start = _pose(3.5, [0.13, -0.03, 0.0])
    assert _errors(start, T_true)[0] > 0.08
    out = MapAligner(AlignConfig(enabled=True)).align(image, K, start, points, colors, 0.01)
    assert out.aligned, out.reason
    position, angle = _errors(out.T_cam_from_map, T_true)
    assert position < 0.015 and angle < 0.5, (position, angle)
    assert out.num_inliers >= 30 and len(out.points) == len(out.pixels) == out.num_inliers
    # the inliers' map points lie on the plane, at the pixels the refined pose puts them
    assert np.allclose(out.points[:, 2], DEPTH, atol=0.02)
    cam = out.points @ out.T_cam_from_map[:3, :3].T + out.T_cam_from_map[:3, 3]
    uv = cam[:, :2] / cam[:, 2:] * K[0, 0] + K[:2, 2]
    assert np.median(np.linalg.norm(uv - out.pixels, axis=1)) < 1.5


def test_a_pose_far_off_is_left_alone():
    texture = _texture()
    points, colors = _colored_plane(texture)
    image = _view(texture, np.eye(4))
    far = _pose(0.0, [0.9, 0.0, 0.0])            # another patch of the random texture
    out = MapAligner(AlignConfig(enabled=True)).align(image, K, far, points, colors, 0.01)
    assert not out.aligned and out.reason and np.array_equal(out.T_cam_from_map, far)
    # a blank map: nothing to follow, said so
    out = MapAligner(AlignConfig(enabled=True)).align(image, K, np.eye(4), points,
                                                      np.full_like(colors, 90), 0.01)
    assert not out.aligned and "corners" in out.reason


def test_a_move_beyond_the_limit_is_refused():
    texture = _texture()
    points, colors = _colored_plane(texture)
    image = _view(texture, np.eye(4))
    start = _pose(0.0, [0.06, 0.0, 0.0])
    out = MapAligner(AlignConfig(enabled=True, max_correction_m=0.02)).align(
        image, K, start, points, colors, 0.01)
    assert not out.aligned and "would move the pose" in out.reason


def test_map_spacing_is_the_grid_step():
    assert map_spacing(_plane_points(0.02)) == pytest.approx(0.02)
    with pytest.raises(ValueError, match="2 points"):
        map_spacing(np.zeros((1, 3)))
    with pytest.raises(ValueError, match="duplicates"):
        map_spacing(np.zeros((5, 3)))


def test_points_and_colours_must_pair():
    with pytest.raises(ValueError, match="one colour per point"):
        MapAligner().align(_texture(), K, np.eye(4), np.zeros((4, 3)), np.zeros((3, 3)), 0.01)


@pytest.mark.parametrize("field, value", [("scale", 0.0), ("scale", 1.5), ("window", 8),
                                          ("min_inliers", 0), ("interval", -1),
                                          ("max_correction_m", 0.0)])
def test_config_refuses_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        AlignConfig(**{field: value})


def _localizer(reg, **params):
    # align_initial_pose off: these tests register the image after the prior (its own
    # tests: tests/test_initial_pose_alignment.py)
    p = {**defaults(), "mode": "map", "global_search": False, "flow_tracking": True,
         "map_alignment": True, "align_initial_pose": False, **params}
    return Localizer(reg, p, map_mode=True)


@pytest.mark.parametrize("with_colors", [True, False])
def test_the_localizer_aligns_a_registration_when_the_map_has_colours(with_colors):
    texture = _texture()
    points, colors = _colored_plane(texture)
    off = _pose(1.5, [0.08, 0.0, 0.0])            # the network's pose, 8 cm off the truth
    loc = _localizer(_Registrar(off))
    loc.set_map(points.astype(np.float32), colors if with_colors else None, "map")
    loc.set_prior(np.eye(4))
    out = loc.localize(np.dstack([texture] * 3), K, SECOND)
    assert out.status == REGISTERED, out.message
    position = _errors(out.T_cam_from_cloud, np.eye(4))[0]
    if with_colors:
        assert position < 0.015 and "aligned to the map's colours" in out.message
        assert loc.flow.spacing == pytest.approx(0.01)
    else:
        assert position == pytest.approx(0.08, abs=1e-6) and "aligned" not in out.message


@pytest.mark.parametrize("background", [False, True])
def test_one_flow_pose_in_interval_is_aligned_and_corrects_the_flow(background):
    texture = _texture()
    points, colors = _colored_plane(texture)
    p = {**defaults(), "mode": "map", "global_search": False, "flow_tracking": True,
         "map_alignment": True, "map_alignment_interval": 2, "max_speed": 0.0,
         "max_translation_jump": 0.0}
    loc = Localizer(_Registrar(np.eye(4)), p, map_mode=True, background_checks=background)
    loc.set_map(points.astype(np.float32), colors, "map")
    loc.set_prior(np.eye(4))
    assert loc.localize(np.dstack([texture] * 3), K, SECOND).status == REGISTERED
    # the flow's anchor made 8 cm off (as a registration the alignment could not mend)
    loc.flow.D = make_transform(np.eye(3), [0.08, 0.0, 0.0])
    errors, messages = [], []
    for step in range(1, 6):
        if background and loc.flow._job is not None:
            loc.flow._job[0].result()          # let the worker finish, as time would
        T_true = _pose(0.5 * step, [0.02 * step, 0.0, 0.0])
        out = loc.localize(np.dstack([_view(texture, T_true)] * 3), K,
                           SECOND + step * SECOND // 10)
        assert out.status == REGISTERED and "optical flow" in out.message, out.message
        errors.append(_errors(out.T_cam_from_cloud, T_true)[0])
        messages.append("aligned to the map's colours" in out.message)
    assert errors[0] > 0.07                                    # the anchor's error, kept
    # the second flow pose is aligned: at once offline, at the next image on the worker
    assert max(errors[3 if background else 1:]) < 0.015, errors
    assert messages == ([False, False, True, False, True] if background else
                        [False, True, False, True, False])
    assert loc.flow.aligned and loc.flow.tracks.active
    # off: the flow alone, no alignment
    loc.set_params({**loc.p, "map_alignment": False})
    out = loc.localize(np.dstack([_view(texture, _pose(3.0, [0.12, 0.0, 0.0]))] * 3), K,
                       2 * SECOND)
    assert "aligned" not in out.message


def test_a_round_that_barely_moves_the_pose_is_the_last(monkeypatch):
    import a2si_core.map_alignment as map_alignment
    texture = _texture()
    points, colors = _colored_plane(texture)
    renders = []
    render = map_alignment.render_view
    monkeypatch.setattr(map_alignment, "render_view",
                        lambda *args: (renders.append(1), render(*args))[1])
    aligner = MapAligner(AlignConfig(enabled=True, rounds=3))
    assert aligner.align(_view(texture, np.eye(4)), K, np.eye(4), points, colors, 0.01).aligned
    assert len(renders) == 1                       # at the truth already: one rendering
    renders.clear()
    assert aligner.align(_view(texture, np.eye(4)), K, _pose(2.0, [0.1, 0.0, 0.0]), points,
                         colors, 0.01).aligned
    assert len(renders) >= 2


@pytest.mark.parametrize("with_colors", [True, False])
def test_no_check_registrations_while_the_flow_is_anchored_at_aligned_poses(with_colors):
    texture = _texture()
    points, colors = _colored_plane(texture)
    reg = _Registrar(*[np.eye(4)] * 10)
    loc = _localizer(reg, flow_check_interval=2, map_alignment_interval=3)
    loc.set_map(points.astype(np.float32), colors if with_colors else None, "map")
    loc.set_prior(np.eye(4))
    loc.localize(np.dstack([texture] * 3), K, SECOND)
    for step in range(1, 7):
        T_true = _pose(0.3 * step, [0.01 * step, 0.0, 0.0])
        out = loc.localize(np.dstack([_view(texture, T_true)] * 3), K,
                           SECOND + step * SECOND // 10)
        assert out.status == REGISTERED, out.message
    # aligned: the first registration alone; colourless: a check every second image
    assert reg.calls == (1 if with_colors else 4)


class _Weak(_Registrar):
    """Registers at the queued poses with ``inliers`` inliers; None queued = not registered."""

    def __init__(self, inliers, *poses):
        super().__init__(*poses)
        self.inliers = inliers

    def register(self, image, K_, points, colors=None, prior=None, global_hypothesis=None,
                 image_cache=None, view_match=None, view_first=False, view_spacing=None,
                 view_widen=0.0):
        res = super().register(image, K_, points, colors, prior, global_hypothesis, image_cache)
        if res.T_cam_from_cloud is None:
            return SimpleNamespace(registered=False, reason="too few matches",
                                   T_cam_from_cloud=np.eye(4), num_inliers=0, inlier_ratio=0.0,
                                   pnp_iterations=10, pnp_seeding="no prior")
        res.num_inliers = self.inliers
        return res


@pytest.mark.parametrize("with_colors", [True, False])
def test_an_aligned_registration_passes_the_inlier_floor_on_the_alignments_inliers(with_colors):
    texture = _texture()
    points, colors = _colored_plane(texture)
    loc = _localizer(_Weak(5, _pose(1.0, [0.06, 0.0, 0.0])))       # 5 < min_inliers 20
    loc.set_map(points.astype(np.float32), colors if with_colors else None, "map")
    loc.set_prior(np.eye(4))
    out = loc.localize(np.dstack([texture] * 3), K, SECOND)
    if with_colors:
        assert out.status == REGISTERED and out.res.num_inliers >= 30, out.message
        assert _errors(out.T_cam_from_cloud, np.eye(4))[0] < 0.015
    else:
        assert out.status == REJECTED and "5 inliers < min_inliers" in out.message


def test_the_prediction_is_aligned_when_the_network_gives_no_pose():
    texture = _texture()
    points, colors = _colored_plane(texture)
    reg = _Weak(100, np.eye(4), None, None)
    loc = _localizer(reg, flow_tracking=False)         # every image goes to the network
    loc.set_map(points.astype(np.float32), colors, "map")
    loc.set_prior(np.eye(4))
    assert loc.localize(np.dstack([texture] * 3), K, SECOND).status == REGISTERED
    T_true = _pose(0.5, [0.02, 0.0, 0.0])
    out = loc.localize(np.dstack([_view(texture, T_true)] * 3), K, SECOND + SECOND // 10)
    assert out.status == REGISTERED and reg.calls == 2, out.message
    assert "the network: too few matches" in out.message
    assert out.res.pnp_seeding == "the prediction aligned to the map's colours"
    assert _errors(out.T_cam_from_cloud, T_true)[0] < 0.015
    # without colours the network's failure stands
    loc.set_map(points.astype(np.float32), None, "map")
    loc.set_prior(np.eye(4))
    reg.poses[:0] = [np.eye(4)]
    loc.localize(np.dstack([texture] * 3), K, 2 * SECOND)
    out = loc.localize(np.dstack([_view(texture, T_true)] * 3), K, 2 * SECOND + SECOND // 10)
    assert out.status != REGISTERED and "too few matches" in out.message


def test_the_prediction_is_aligned_when_the_gate_refuses_the_networks_pose():
    texture = _texture()
    points, colors = _colored_plane(texture)
    far = _pose(0.0, [0.9, 0.0, 0.0])      # the network's pose: a jump from the prior
    loc = _localizer(_Weak(100, far))
    loc.set_map(points.astype(np.float32), colors, "map")
    loc.set_prior(_pose(1.0, [0.04, 0.0, 0.0]))              # a prior 4 cm off the truth
    out = loc.localize(np.dstack([texture] * 3), K, SECOND)
    assert out.status == REGISTERED, out.message
    assert "the network: implausible jump" in out.message
    assert _errors(out.T_cam_from_cloud, np.eye(4))[0] < 0.015


class _Always(_Registrar):
    """Registers every call (every search crop) at one pose."""

    def __init__(self, T):
        super().__init__()
        self.T = T

    def register(self, image, K_, points, colors=None, prior=None, global_hypothesis=None,
                 image_cache=None, view_match=None, view_first=False, view_spacing=None,
                 view_widen=0.0):
        self.poses.append(self.T)
        return super().register(image, K_, points, colors, prior, global_hypothesis, image_cache)


@pytest.mark.parametrize("pose, with_colors, accepted", [
    ("near", True, True), ("far", True, False), ("far", False, True)])
def test_a_search_result_must_align_on_a_map_with_colours(pose, with_colors, accepted):
    texture = _texture()
    points, colors = _colored_plane(texture)
    T = _pose(1.0, [0.05, 0.0, 0.0]) if pose == "near" else _pose(0.0, [0.9, 0.0, 0.0])
    # the network's crop search (a coloured map's global search is otherwise the view search,
    # whose poses confirm themselves: tests/test_ros_localizer.py)
    p = {**defaults(), "mode": "map", "global_search": True, "global_max_crops": 2,
         "flow_tracking": True, "map_alignment": True, "view_search": False,
         "network_search": True}
    loc = Localizer(_Always(T), p, map_mode=True)
    loc.set_map(points.astype(np.float32), colors if with_colors else None, "map")
    out = loc.localize(np.dstack([texture] * 3), K, SECOND)          # no prior: the search
    assert (out.status == REGISTERED) == accepted, out.message
    if not accepted:
        assert out.status == REJECTED and "do not confirm" in out.message
    elif with_colors:
        assert _errors(out.T_cam_from_cloud, np.eye(4))[0] < 0.015
