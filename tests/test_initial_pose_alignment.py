"""``align_initial_pose``: the image after an initial pose takes that pose aligned to the
map's colours, without a registration, when the alignment confirms it (moves it less than
``AlignConfig.confirm_m`` / ``confirm_deg``); otherwise it is registered around the pose as
before. The textured plane of test_map_alignment, seen from known poses."""
from __future__ import annotations

import numpy as np
import pytest

from a2si_core.localizer import ALIGNED_INITIAL_POSE, REGISTERED
from a2si_core.map_alignment import AlignConfig
from tests.test_flow_tracking import K, SECOND, _errors, _pose, _Registrar, _texture, _view
from tests.test_map_alignment import _colored_plane, _localizer


def _first_image(prior, with_colors=True, reg=None, align_cfg=None, **params):
    """(the Localizer, its registrar, the first image's outcome) for a camera at the
    identity, given ``prior`` as its initial pose."""
    texture = _texture()
    points, colors = _colored_plane(texture)
    reg = reg or _Registrar(np.eye(4), np.eye(4))
    loc = _localizer(reg, **{"align_initial_pose": True, **params})
    if align_cfg is not None:
        loc.flow.aligner.cfg = align_cfg
    loc.set_map(points.astype(np.float32), colors if with_colors else None, "map")
    loc.set_prior(prior)
    return loc, reg, loc.localize(np.dstack([texture] * 3), K, SECOND)


def test_a_start_the_alignment_confirms_is_the_pose_without_a_registration():
    loc, reg, out = _first_image(_pose(1.0, [0.04, 0.0, 0.0]))     # 4 cm / 1 deg off
    assert out.status == REGISTERED and reg.calls == 0, out.message
    assert out.res.pose_source == ALIGNED_INITIAL_POSE
    assert "aligned to the map's colours" in out.message and "prior from topic" in out.message
    position, angle = _errors(out.T_cam_from_cloud, np.eye(4))
    assert position < 0.015 and angle < 0.5
    # the flow follows from it, and the tracker tracks: the next image costs no registration
    T_true = _pose(0.5, [0.02, 0.0, 0.0])
    out = loc.localize(np.dstack([_view(_texture(), T_true)] * 3), K, SECOND + SECOND // 10)
    assert out.status == REGISTERED and "optical flow" in out.message, out.message
    assert reg.calls == 0 and _errors(out.T_cam_from_cloud, T_true)[0] < 0.015


def test_a_start_the_alignment_moves_too_far_is_registered_as_before():
    # the alignment brings this 8 cm start back; with confirm_m below that it is not trusted
    start = _pose(0.0, [0.08, 0.0, 0.0])
    _, reg, out = _first_image(start, align_cfg=AlignConfig(enabled=True, confirm_m=0.05))
    assert out.status == REGISTERED and reg.calls == 1, out.message
    assert getattr(out.res, "pose_source", "") != ALIGNED_INITIAL_POSE
    _, reg, out = _first_image(start)             # within the default 0.15 m
    assert out.status == REGISTERED and reg.calls == 0, out.message
    assert out.res.pose_source == ALIGNED_INITIAL_POSE


@pytest.mark.parametrize("with_colors, align", [(False, True), (True, False)])
def test_without_colours_or_when_off_the_image_is_registered(with_colors, align):
    _, reg, out = _first_image(_pose(1.0, [0.04, 0.0, 0.0]), with_colors,
                               align_initial_pose=align)
    assert reg.calls == 1 and getattr(out.res, "pose_source", "") != ALIGNED_INITIAL_POSE, out.message


def test_a_start_that_does_not_align_is_registered():
    far = _pose(0.0, [0.9, 0.0, 0.0])             # another patch of the random texture
    _, reg, out = _first_image(far, reg=_Registrar(far))
    assert reg.calls == 1 and getattr(out.res, "pose_source", "") != ALIGNED_INITIAL_POSE, out.message


def test_only_the_image_after_an_initial_pose_is_aligned_this_way():
    # a blank image loses the flow; the image after it is registered at the prediction,
    # not taken from an alignment of it (that is the network's job while tracking)
    loc, reg, out = _first_image(_pose(1.0, [0.04, 0.0, 0.0]))
    assert reg.calls == 0
    loc.localize(np.full((*_texture().shape, 3), 128, np.uint8), K, SECOND + SECOND // 10)
    assert reg.calls == 1
