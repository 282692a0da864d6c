"""The node's per-image policy without ROS (a2si_core.localizer, issue 20 item 9 / issue 22):
what an offline evaluator drives. A stand-in registrar returns chosen results, so each test
checks the gate, the outcome kinds and the map-mode state the node relies on."""
from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import pytest

from a2si_core.geometry import make_transform
from a2si_core.localizer import NOT_REGISTERED, REGISTERED, REJECTED, Localizer
from a2si_core.map_alignment import map_spacing
from a2si_core.node_params import defaults

K = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]])
IMAGE = np.zeros((120, 160, 3), np.uint8)
SECOND = 10**9


class Registrar:
    """Hands out the queued results; records the points each call was given."""

    def __init__(self, *results):
        self.results, self.calls, self.tracking = list(results), [], None
        self.hypothesis_flags, self.image_caches, self.view_flags = [], [], []
        self.view_first, self.view_spacings = [], []

    def register(self, image, K_, points, colors=None, prior=None, global_hypothesis=None,
                 image_cache=None, view_match=None, view_first=False, view_spacing=None,
                 view_widen=0.0):
        self.calls.append((np.asarray(points), prior))
        self.view_flags.append(view_match)
        self.view_first.append(view_first)
        self.view_spacings.append(view_spacing)
        self.hypothesis_flags.append(global_hypothesis)
        self.image_caches.append(image_cache)
        return self.results.pop(0)


def result(x: float, inliers: int = 50, registered: bool = True):
    return SimpleNamespace(registered=registered, reason="" if registered else "too few matches",
                           T_cam_from_cloud=make_transform(np.eye(3), [x, 0.0, 0.0]),
                           num_inliers=inliers, inlier_ratio=0.5, pnp_iterations=10,
                           pnp_seeding="no prior", points=np.zeros((0, 3)),
                           inliers=np.zeros(0, bool))


def test_fragment_outcomes_and_the_jump_gate():
    reg = Registrar(result(0.0), result(5.0), result(0.2, inliers=3),
                    result(0.0, registered=False), result(5.0))
    loc = Localizer(reg, defaults(), map_mode=False)
    cloud = np.zeros((100, 3), np.float32)
    first = loc.localize(IMAGE, K, 1 * SECOND, cloud, "world")
    assert first.status == REGISTERED and first.message == "registered with 50 inliers"
    assert loc.accepted[0] == SECOND and first.cloud_frame == "world"
    jump = loc.localize(IMAGE, K, 1 * SECOND + SECOND // 2, cloud, "world")
    assert jump.status == REJECTED and "implausible jump of 5.00 m" in jump.message
    few = loc.localize(IMAGE, K, 2 * SECOND, cloud, "world")
    assert few.status == REJECTED and "3 inliers < min_inliers 20" in few.message
    miss = loc.localize(IMAGE, K, 3 * SECOND, cloud, "world")
    assert miss.status == NOT_REGISTERED and miss.message == "not registered: too few matches"
    # past jump_timeout (2 s) the old pose no longer constrains: accepted
    assert loc.localize(IMAGE, K, 4 * SECOND, cloud, "world").status == REGISTERED


def test_map_mode_needs_a_map_then_follows_the_prior_and_goes_lost():
    p = {**defaults(), "mode": "map", "global_search": False, "max_rejections": 2}
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-1, 1, (3000, 2)), np.full(3000, 3.0)]).astype(np.float32)
    reg = Registrar(*[result(0.0, inliers=1)] * 3)
    loc = Localizer(reg, p, map_mode=True)
    out = loc.localize(IMAGE, K, SECOND)
    assert out.status == NOT_REGISTERED and "no map received" in out.message
    assert "indexed in" in loc.set_map(wall, None, "map")
    assert "index kept" in loc.set_map(wall.copy(), None, "map")       # same content
    assert loc.localize(IMAGE, K, SECOND).message == "no prior pose and global_search is off"
    loc.set_prior(np.eye(4))                                           # looking at the wall
    out = loc.localize(IMAGE, K, 2 * SECOND)
    assert out.status == REJECTED and "prior from topic, crop of" in out.message
    points, prior = reg.calls[0]
    assert np.allclose(points[:, 2], 3.0) and np.allclose(prior, np.eye(4))
    # the map's spacing, measured once in set_map, not per registration
    assert reg.view_spacings[0] == pytest.approx(map_spacing(wall))
    assert loc.tracker.state.value == "TRACKING"
    loc.localize(IMAGE, K, 3 * SECOND)                                 # second rejection
    assert loc.tracker.state.value == "LOST" and not loc.has_prior()


def test_without_seeding_the_crop_is_still_registered_in_the_priors_camera_frame():
    """pnp_seeded_iterations 0 turns seeding off in the registrar's tracking config; the
    prior still goes with the crop, which the registrar moves into that camera's frame (a
    crop in the map's frame is outside what the model trained on)."""
    p = {**defaults(), "mode": "map", "global_search": False, "pnp_seeded_iterations": 0}
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-1, 1, (3000, 2)), np.full(3000, 3.0)]).astype(np.float32)
    reg = Registrar(result(0.0, inliers=1))
    loc = Localizer(reg, p, map_mode=True)
    loc.set_map(wall, None, "map")
    prior = make_transform(np.eye(3), [0.1, 0.0, 0.0])
    loc.set_prior(prior)
    loc.localize(IMAGE, K, SECOND)
    assert np.allclose(reg.calls[0][1], prior) and reg.tracking.seeded_iterations == 0


def test_the_global_search_runs_without_the_second_hypothesis():
    """Each map crop is a hypothesis of its own: the search asks the registrar for one pose per
    crop (global_hypothesis=False), with one image cache for all of them; registering at a
    prior leaves the choice to the model."""
    p = {**defaults(), "mode": "map", "global_search": True, "global_max_crops": 4,
         "network_search": True}
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-1, 1, (3000, 2)), np.full(3000, 3.0)]).astype(np.float32)
    reg = Registrar(*[result(0.0, inliers=1)] * 8)
    loc = Localizer(reg, p, map_mode=True)
    loc.set_map(wall, None, "map")
    loc.localize(IMAGE, K, SECOND)                                     # no prior: search
    searched = len(reg.calls)
    assert searched >= 1 and reg.hypothesis_flags == [False] * searched
    assert reg.image_caches[0] is not None
    assert all(c is reg.image_caches[0] for c in reg.image_caches)
    loc.set_prior(np.eye(4))
    loc.localize(IMAGE, K, 2 * SECOND)
    assert reg.hypothesis_flags[searched:] == [None]


def test_lost_map_mode_recovers_around_the_last_accepted_pose_before_the_search():
    """LOST after max_rejections: recovery_frames images are registered at the crop of the
    last accepted pose (given as the prior), then the global search; a recovered pose tracks
    again. Without the global search the recovery goes on."""
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-1, 1, (3000, 2)), np.full(3000, 3.0)]).astype(np.float32)
    for search in (True, False):
        p = {**defaults(), "mode": "map", "global_search": search, "global_max_crops": 1,
             "max_rejections": 1, "recovery_frames": 2, "network_search": True}
        reg = Registrar(result(0.0), *[result(0.0, inliers=1)] * 4, result(0.1))
        loc = Localizer(reg, p, map_mode=True)
        loc.set_map(wall, None, "map")
        loc.set_prior(np.eye(4))
        assert loc.localize(IMAGE, K, SECOND).status == REGISTERED
        assert loc.localize(IMAGE, K, 2 * SECOND).status == REJECTED     # -> LOST
        assert loc.tracker.state.value == "LOST"
        for n in (1, 2):
            out = loc.localize(IMAGE, K, (2 + n) * SECOND)
            assert out.status == REJECTED and f"recovery {n}, the pose accepted" in out.message
            points, prior = reg.calls[-1]
            assert np.allclose(prior, np.eye(4)) and np.allclose(points[:, 2], 3.0)
            assert loc.tracker.state.value == "LOST"
        out = loc.localize(IMAGE, K, 5 * SECOND)
        if search:                                    # spent: the global search, as before
            assert out.status == REJECTED and "global search" in out.message
            assert loc.tracker.state.value == "SEARCHING"
        else:                                         # nothing else to do: it goes on
            assert "recovery 3, the pose accepted 4.00 s before" in out.message
        out = loc.localize(IMAGE, K, 6 * SECOND)
        assert out.status == REGISTERED and loc.tracker.state.value == "TRACKING"


def test_a_prediction_that_sees_none_of_the_map_recovers_at_an_anchor_that_sees_it():
    """The predicted crop is empty (the camera turned away from the wall): LOST at once, and
    in the same image the recovery skips the anchors whose crops are empty too."""
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-1, 1, (3000, 2)), np.full(3000, 3.0)]).astype(np.float32)
    p = {**defaults(), "mode": "map", "global_search": True, "max_rotation_jump": 0.0}
    turned = result(0.0)
    turned.T_cam_from_cloud = make_transform(np.diag([-1.0, 1.0, -1.0]), [0.0, 0.0, 0.0])
    reg = Registrar(result(0.0), turned, result(0.0))
    loc = Localizer(reg, p, map_mode=True)
    loc.set_map(wall, None, "map")
    loc.set_prior(np.eye(4))
    assert loc.localize(IMAGE, K, SECOND).status == REGISTERED         # facing the wall
    # turned away, 1.5 s later: too long a gap for a velocity, the prediction stays turned
    assert loc.localize(IMAGE, K, 5 * SECOND // 2).status == REGISTERED
    out = loc.localize(IMAGE, K, 3 * SECOND)
    assert out.status == REGISTERED, out.message
    assert "recovery 1, the pose accepted 2.00 s before" in out.message
    assert np.allclose(reg.calls[-1][1], np.eye(4))                    # the anchor that sees it
    assert loc.tracker.state.value == "TRACKING"


def test_map_mode_publishes_smoothed_poses_and_tracks_the_registered_ones():
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-1, 1, (3000, 2)), np.full(3000, 3.0)]).astype(np.float32)
    p = {**defaults(), "mode": "map", "global_search": False, "smoothing_position_sigma": 0.05}
    xs = [0.0, 0.01, 0.02, 0.05, 0.04]                        # a noisy camera moving along x
    reg = Registrar(*[result(x) for x in xs])
    loc = Localizer(reg, p, map_mode=True)
    loc.set_map(wall, None, "map")
    loc.set_prior(np.eye(4))
    outs = [loc.localize(IMAGE, K, SECOND + i * SECOND // 10) for i in range(len(xs))]
    assert all(o.status == REGISTERED for o in outs)
    for o, x in zip(outs[:2], xs):                             # the seed's first two: as is
        assert np.allclose(o.T_cam_from_cloud[0, 3], x)
    assert not np.isclose(outs[3].T_cam_from_cloud[0, 3], 0.05)   # blended with the prediction
    assert np.isclose(outs[3].res.T_cam_from_cloud[0, 3], 0.05)   # the result keeps its own
    assert np.isclose(loc.tracker.history[-1][1][0, 3], 0.04)     # the tracker, the registered
    loc.set_prior(np.eye(4))                                      # a re-initialisation
    reg.results.append(result(0.15))                              # (within prior_gate's 0.2 m)
    out = loc.localize(IMAGE, K, 2 * SECOND)
    assert np.isclose(out.T_cam_from_cloud[0, 3], 0.15)           # restarted: as registered


def test_prior_gate_holds_the_first_registration_to_the_prior():
    from a2si_core.frames import PlanarUncertainty
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-1, 1, (3000, 2)), np.full(3000, 3.0)]).astype(np.float32)
    p = {**defaults(), "mode": "map", "global_search": False, "prior_gate": True}
    reg = Registrar(result(0.8), result(0.1), result(0.8))
    loc = Localizer(reg, p, map_mode=True)
    loc.set_map(wall, None, "map")
    loc.set_prior(np.eye(4))
    out = loc.localize(IMAGE, K, SECOND)                  # 0.8 m from a prior without covariance
    assert out.status == REJECTED and "implausible jump of 0.80 m" in out.message
    out = loc.localize(IMAGE, K, SECOND + SECOND // 10)    # near it: accepted, the gate is the
    assert out.status == REGISTERED                        # last accepted pose's again
    assert loc.accepted_slack is None
    # an initialpose's covariance widens the limits by its 2-sigma reach
    loc.set_prior(np.eye(4), PlanarUncertainty(sigma_xy=0.5, sigma_yaw=0.1))
    assert loc.localize(IMAGE, K, 3 * SECOND).status == REGISTERED
    # off: a prior resets the jump check, as before
    reg = Registrar(result(0.8))
    loc = Localizer(reg, {**p, "prior_gate": False}, map_mode=True)
    loc.set_map(wall, None, "map")
    loc.set_prior(np.eye(4))
    assert loc.localize(IMAGE, K, SECOND).status == REGISTERED


def test_the_view_matching_switch_reaches_the_registrar():
    """model: the checkpoint's setting (None) in both modes; on / off force it. Both modes
    try the view step before the network."""
    cloud = np.zeros((100, 3), np.float32)
    for switch, want in (("model", None), ("on", True), ("off", False)):
        reg = Registrar(result(0.0))
        Localizer(reg, {**defaults(), "view_matching": switch}, map_mode=False).localize(
            IMAGE, K, SECOND, cloud, "world")
        assert reg.view_flags == [want], switch
        assert reg.view_first == [True]          # the view step before the network
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-1, 1, (3000, 2)), np.full(3000, 3.0)]).astype(np.float32)
    for switch, want in (("model", None), ("on", True), ("off", False)):
        reg = Registrar(result(0.0))
        p = {**defaults(), "mode": "map", "global_search": False, "view_matching": switch,
             "flow_tracking": False, "map_alignment": False}
        loc = Localizer(reg, p, map_mode=True)
        loc.set_map(wall, None, "map")
        loc.set_prior(np.eye(4))
        loc.localize(IMAGE, K, SECOND)
        assert reg.view_flags[:1] == [want], switch
        assert reg.view_first[:1] == [True]


def test_a_view_step_pose_is_judged_by_the_view_steps_inliers():
    """The network's matches say nothing of a pose the view step found: its own PnP inliers
    pass the gate, the network's ratio does not apply, and the message says where it came
    from."""
    view = result(0.0, inliers=2)
    view.pose_source, view.view_inliers, view.inlier_ratio = "view", 120, 0.01
    weak = result(0.0, inliers=2)
    weak.pose_source, weak.view_inliers = "view", 5
    reg = Registrar(view, weak)
    loc = Localizer(reg, {**defaults(), "min_inlier_ratio": 0.2}, map_mode=False)
    cloud = np.zeros((100, 3), np.float32)
    out = loc.localize(IMAGE, K, SECOND, cloud, "world")
    assert out.status == REGISTERED and out.message == "registered with 120 inliers (view step)"
    out = loc.localize(IMAGE, K, 2 * SECOND, cloud, "world")
    assert out.status == REJECTED and "5 inliers < min_inliers 20" in out.message



def test_without_a_prior_a_coloured_map_is_searched_by_its_views(monkeypatch):
    """A coloured map, view_search on and the view step on: the global search is the view
    search. The node builds the view index on a worker (images meanwhile are told so), then
    registers the image at the best hypothesis, as at a prior (its crop, the view step
    first); view_search off, or a colourless map, gets the network's crop search."""
    from a2si_core import view_index
    from a2si_core.view_index import Hypothesis
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-6, 6, (3000, 2)), np.full(3000, 3.0)]).astype(np.float32)
    colors = np.full((3000, 3), 128, np.uint8)
    T_hyp = make_transform(np.eye(3), [0.05, 0.0, 0.0])
    release = []

    class Index:
        key, num_views, partial = None, 7, False

        def retrieve(self, keypoints, descriptors, K_):
            return [Hypothesis(T_hyp, 80, 3, 20)]

    def build(points, colors_, K_, size, matcher, cfg, key, **kw):
        while not release:
            time.sleep(0.01)
        index = Index()
        index.key = key
        return index
    monkeypatch.setattr(view_index.ViewIndex, "build", staticmethod(build))
    features = SimpleNamespace(keypoints=None, descriptors=None)
    view = result(0.05)
    view.pose_source, view.view_inliers = "view", 90
    reg = Registrar(view)
    reg.cfg = SimpleNamespace(view=SimpleNamespace(enabled=True))
    reg.view_matcher = lambda: SimpleNamespace(image_features=lambda image: features)
    p = {**defaults(), "mode": "map", "flow_tracking": False, "map_alignment": False,
         "view_index_cache": "", "network_search": True}  # the stand-in index is not saved
    loc = Localizer(reg, p, map_mode=True, background_checks=True)
    loc.set_map(wall, colors, "map")
    first = loc.localize(IMAGE, K, SECOND)
    assert first.status == NOT_REGISTERED and "indexing the map's views" in first.message
    assert reg.calls == []                       # nothing registered while indexing
    release.append(1)
    for n in range(200):
        out = loc.localize(IMAGE, K, (2 + n) * SECOND)
        if "indexing" not in out.message:
            break
        time.sleep(0.01)
    assert out.status == REGISTERED and "view search, view 3 of 7 views" in out.message
    points, prior = reg.calls[0]
    assert np.allclose(prior, T_hyp) and len(points) < len(wall)   # the crop at the hypothesis
    assert reg.view_first == [True]
    # view_search off: the network's crop search, as for a colourless map
    for search, map_colors in ((False, colors), (True, None)):
        reg = Registrar(*[result(0.0, inliers=1)] * 8)
        reg.cfg = SimpleNamespace(view=SimpleNamespace(enabled=True))
        loc = Localizer(reg, {**p, "view_search": search, "global_max_crops": 2}, map_mode=True)
        loc.set_map(wall, map_colors, "map")
        out = loc.localize(IMAGE, K, SECOND)
        assert "global search, best of" in out.message and reg.hypothesis_flags[0] is False


def test_a_map_whose_views_cannot_be_indexed_is_searched_by_the_network(monkeypatch):
    """A map too large for the view search's position budget: the index fails once (not
    again for this map) and the network's crop search runs instead."""
    from a2si_core import view_index
    rng = np.random.default_rng(0)
    wall = np.column_stack([rng.uniform(-6, 6, (3000, 2)), np.full(3000, 3.0)]).astype(np.float32)
    builds = []

    def build(*args, **kw):
        builds.append(1)
        raise ValueError("the map's extent needs 80000 camera positions")
    monkeypatch.setattr(view_index.ViewIndex, "build", staticmethod(build))
    reg = Registrar(*[result(0.0, inliers=1)] * 8)
    reg.cfg = SimpleNamespace(view=SimpleNamespace(enabled=True))
    reg.view_matcher = lambda: SimpleNamespace(image_features=lambda image: None)
    p = {**defaults(), "mode": "map", "flow_tracking": False, "map_alignment": False,
         "global_max_crops": 2, "network_search": True}
    loc = Localizer(reg, p, map_mode=True)
    loc.set_map(wall, np.full((3000, 3), 128, np.uint8), "map")
    for n in (1, 2):
        out = loc.localize(IMAGE, K, n * SECOND)
        assert "global search, best of" in out.message, out.message
    assert builds == [1]
