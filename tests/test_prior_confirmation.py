"""Registrations around an initial pose re-initialise: on a map with colours a network pose
they do not confirm is refused, as a recovery's or a search's is, and the map is searched by
its views at once (``confirm_initial_pose``: a2si_core.localizer ``seed_unconfirmed``,
``_search_after_prior``). The textured plane of test_map_alignment; the camera at the
identity."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from a2si_core import frames
from a2si_core.localizer import REGISTERED, REJECTED
from tests.test_flow_tracking import K, SECOND, _errors, _pose, _Registrar, _texture
from tests.test_map_alignment import _colored_plane, _localizer

ROUGH = frames.PlanarUncertainty(0.5, 0.26)          # RViz's 2D Pose Estimate: 0.5 m, 15 deg
PRIOR = _pose(0.0, [0.3, 0.0, 0.0])                  # a rough start, 0.3 m off
LOOK_ALIKE = _pose(0.0, [0.9, 0.0, 0.0])             # another patch of the random texture


def _run(reg, images=1, with_colors=True, search=None, **params):
    """(the Localizer, the outcomes of ``images`` images of the camera at the identity after
    the rough ``PRIOR``); ``search``: what the view search returns (None = it does not run:
    global_search off)."""
    texture = _texture()
    points, colors = _colored_plane(texture)
    loc = _localizer(reg, **{"global_search": search is not None, "view_matching": "on",
                             "confirm_initial_pose": True, **params})
    if search is not None:
        loc._search_views = lambda *args: search
    loc.set_map(points.astype(np.float32), colors if with_colors else None, "map")
    loc.set_prior(PRIOR, ROUGH, np.eye(4))
    outs = [loc.localize(np.dstack([texture] * 3), K, SECOND + i * SECOND // 10)
            for i in range(images)]
    return loc, outs


def test_a_network_pose_the_colours_do_not_confirm_is_refused_around_an_initial_pose():
    _, outs = _run(_Registrar(LOOK_ALIKE, LOOK_ALIKE), images=2)
    # the next image is held to the colours too: no pose was accepted since the prior
    for out in outs:
        assert out.status == REJECTED and "do not confirm" in out.message, out.message


def test_without_colours_or_when_off_the_network_pose_stands():
    _, (out,) = _run(_Registrar(LOOK_ALIKE), with_colors=False)
    assert out.status == REGISTERED, out.message
    _, (out,) = _run(_Registrar(LOOK_ALIKE), confirm_initial_pose=False)
    assert out.status == REGISTERED, out.message


def test_a_pose_the_colours_confirm_is_accepted_and_ends_the_re_initialisation():
    near = _pose(1.0, [0.05, 0.0, 0.0])
    loc, (out,) = _run(_Registrar(near))
    assert out.status == REGISTERED and "aligned to the map's colours" in out.message
    assert _errors(out.T_cam_from_cloud, np.eye(4))[0] < 0.015
    assert not loc.seed_unconfirmed


def test_the_map_is_searched_by_its_views_when_the_registration_is_unconfirmed():
    found = SimpleNamespace(registered=True, reason="", T_cam_from_cloud=_pose(0.5, [0.03, 0, 0]),
                            points=np.zeros((0, 3)), inliers=np.zeros(0, bool), num_inliers=80,
                            inlier_ratio=0.5, pnp_iterations=10, pnp_seeding="no prior",
                            pose_source="view", view_inliers=80)
    _, (out,) = _run(_Registrar(LOOK_ALIKE), search=(found, "map", " (view search, view 3)"))
    assert out.status == REGISTERED, out.message
    assert "around the initial pose" in out.message and "view search" in out.message
    assert _errors(out.T_cam_from_cloud, np.eye(4))[0] < 0.015
    # a search that finds nothing leaves the refusal, saying so
    _, (out,) = _run(_Registrar(LOOK_ALIKE), search=(None, "", "view search: no view matched"))
    assert out.status == REJECTED and "no view matched" in out.message


@pytest.mark.parametrize("trust", [True, False])
def test_a_trusted_initial_pose_is_the_pose_when_the_registration_is_unconfirmed(trust):
    _, (out,) = _run(_Registrar(LOOK_ALIKE), trust_initial_pose=trust)
    assert (out.status == REGISTERED) == trust, out.message
    if trust:
        assert "the initial pose, trusted" in out.message
        assert np.allclose(out.T_cam_from_cloud, PRIOR)
