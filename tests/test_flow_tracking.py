"""Map points followed by optical flow (a2si_core.flow_tracking) and the Localizer's use of it:
a textured plane seen from two known poses (the second image is the first warped by the
plane's homography), so the pose the flow gives can be checked against the truth."""
from __future__ import annotations

import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from a2si_core import localizer as localizer_module
from a2si_core.flow_tracking import AnchorCorrection, FlowConfig, FlowTracker, to_gray
from a2si_core.geometry import invert_transform, make_transform
from a2si_core.localizer import REGISTERED, Localizer
from a2si_core.node_params import defaults

K = np.array([[300.0, 0.0, 160.0], [0.0, 300.0, 120.0], [0.0, 0.0, 1.0]])
SHAPE = (240, 320)
DEPTH = 2.0                       # the plane z = 2 m of the map (= the first camera's) frame
SECOND = 10**9


def _texture() -> np.ndarray:
    rng = np.random.default_rng(0)
    noise = rng.uniform(0, 255, (SHAPE[0] // 4, SHAPE[1] // 4)).astype(np.float32)
    big = cv2.resize(noise, SHAPE[::-1], interpolation=cv2.INTER_CUBIC)
    return np.clip(cv2.GaussianBlur(big, (0, 0), 1.5), 0, 255).astype(np.uint8)


def _pose(angle_deg: float, t) -> np.ndarray:
    R = cv2.Rodrigues(np.array([0.0, np.deg2rad(angle_deg), 0.0]))[0]
    return make_transform(R, np.asarray(t, float))


def _view(first: np.ndarray, T_cam_from_map: np.ndarray) -> np.ndarray:
    """The plane seen from ``T_cam_from_map``, rendered from the first (identity) view."""
    R, t = T_cam_from_map[:3, :3], T_cam_from_map[:3, 3]
    H = K @ (R + np.outer(t, [0.0, 0.0, 1.0 / DEPTH])) @ np.linalg.inv(K)
    return cv2.warpPerspective(first, H, SHAPE[::-1], flags=cv2.INTER_CUBIC,
                               borderMode=cv2.BORDER_REFLECT)


def _plane_points(step: float = 0.01) -> np.ndarray:
    g = np.arange(-1.5, 1.5 + 1e-9, step)
    x, y = np.meshgrid(g, g)
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, DEPTH)])


def _errors(T: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    d = invert_transform(T_true) @ T
    angle = np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(invert_transform(T)[:3, 3] - invert_transform(T_true)[:3, 3])), \
        float(angle)


def test_the_flow_follows_a_known_motion():
    first = _texture()
    points = _plane_points()
    flow = FlowTracker(FlowConfig(enabled=True))
    assert flow.anchor(first, K, np.eye(4), np.zeros((0, 3)), points) > 100
    # tracks start where the pose projects their points
    uv = flow.points[:, :2] / flow.points[:, 2:] * K[0, 0] + K[:2, 2]
    assert np.abs(uv - flow.pixels).max() < 1e-3
    for step in range(1, 4):
        T_true = _pose(1.0 * step, [0.03 * step, -0.01 * step, 0.02 * step])
        res = flow.track(_view(first, T_true), K, None)
        assert res is not None and res.registered and res.num_inliers >= 100
        position, angle = _errors(res.T_cam_from_cloud, T_true)
        assert position < 0.01 and angle < 0.3, (step, position, angle)
        assert "optical flow" in res.pnp_seeding and res.timings_ms["flow"] > 0


def test_a_predicted_start_follows_a_motion_too_large_for_the_pyramid():
    """Half a second of motion between two images (a slow registration between them): from
    where the tracks were, Lucas-Kanade loses them; started where the predicted pose moves
    them (``predict``), it follows, and the pose is the truth, not the prediction."""
    first = _texture()
    points = _plane_points()
    T_true = _pose(6.0, [0.35, 0.05, 0.1])
    T_pred = _pose(5.1, [0.3, 0.0425, 0.085])          # a constant-velocity guess, 15 % short
    image = _view(first, T_true)
    plain = FlowTracker(FlowConfig(enabled=True, predict=False))
    plain.anchor(first, K, np.eye(4), np.zeros((0, 3)), points)
    assert plain.track(image, K, T_pred) is None
    predicted = FlowTracker(FlowConfig(enabled=True, predict=True))
    predicted.anchor(first, K, np.eye(4), np.zeros((0, 3)), points)
    res = predicted.track(image, K, T_pred)
    assert res is not None and res.num_inliers >= 100
    position, angle = _errors(res.T_cam_from_cloud, T_true)
    assert position < 0.01 and angle < 0.3, (position, angle)
    assert np.allclose(predicted.T, res.T_cam_from_cloud)       # the next start's reference
    # no prior: as without the setting
    again = FlowTracker(FlowConfig(enabled=True, predict=True))
    again.anchor(first, K, np.eye(4), np.zeros((0, 3)), points)
    assert again.track(image, K, None) is None


def test_a_wrong_prediction_falls_back_to_where_the_tracks_were():
    """The camera stopped, but the motion model still moves on (or its velocity spans a
    correction of the pose): the predicted starts lose most tracks, so they are also followed
    from where they were, and those are kept."""
    first = _texture()
    flow = FlowTracker(FlowConfig(enabled=True, predict=True))
    flow.anchor(first, K, np.eye(4), np.zeros((0, 3)), _plane_points())
    T_true = _pose(0.5, [0.02, 0.0, 0.0])
    res = flow.track(_view(first, T_true), K, _pose(5.0, [0.3, 0.0, 0.0]))
    assert res is not None and res.num_inliers >= 100
    position, angle = _errors(res.T_cam_from_cloud, T_true)
    assert position < 0.01 and angle < 0.3, (position, angle)


def test_no_pose_without_tracks_or_texture():
    first = _texture()
    flow = FlowTracker(FlowConfig(enabled=True))
    assert flow.track(first, K, None) is None                       # nothing anchored yet
    flow.anchor(first, K, np.eye(4), np.zeros((0, 3)), _plane_points())
    assert flow.active
    assert flow.track(np.full(SHAPE, 128, np.uint8), K, None) is None   # nothing to follow
    assert not flow.active and len(flow.points) == 0
    flow.anchor(first, K, np.eye(4), np.zeros((0, 3)), _plane_points())
    assert flow.track(np.zeros((100, 100), np.uint8), K, None) is None  # another size


def test_an_anchor_keeps_only_the_tracks_its_pose_agrees_with():
    first = _texture()
    points = _plane_points()
    flow = FlowTracker(FlowConfig(enabled=True, corners=0))
    # the registration's inliers only (no corners): points on a coarse grid
    inliers = points[::997]
    n = flow.anchor(first, K, np.eye(4), inliers, points)
    assert 0 < n <= len(inliers)
    # re-anchored at a pose 20 cm away, none of the old tracks agree: only the new ones stay
    far = _pose(0.0, [0.2, 0.0, 0.0])
    kept = flow.anchor(first, K, far, inliers[:5], points)
    assert kept <= 5 and np.all(flow.born == flow.anchors)


def test_occluded_points_are_not_tracked():
    first = _texture()
    near = _plane_points(0.02)
    behind = near.copy()
    behind[:, 2] += 1.0                     # a second surface 1 m behind the first
    flow = FlowTracker(FlowConfig(enabled=True, corners=0))
    flow.anchor(first, K, np.eye(4), np.concatenate([near[::50], behind[::50]]),
                np.concatenate([near, behind]))
    assert len(flow.points) and np.allclose(flow.points[:, 2], DEPTH)


@pytest.mark.parametrize("field, value", [("window", 20), ("levels", 0), ("corners", -1),
                                          ("reprojection_px", 0.0), ("min_tracks", 0)])
def test_config_refuses_bad_values(field, value):
    with pytest.raises(ValueError, match=field):
        FlowConfig(**{field: value})


def test_to_gray_takes_rgb_and_gray():
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 255
    assert to_gray(rgb).shape == (4, 5) and to_gray(rgb)[0, 0] == 76
    assert to_gray(rgb[..., 0]).shape == (4, 5)


class _Registrar:
    """Registers every image at the queued pose, with the map points given as its inliers."""

    def __init__(self, *poses):
        self.poses, self.calls, self.tracking = list(poses), 0, None

    def register(self, image, K_, points, colors=None, prior=None, global_hypothesis=None,
                 image_cache=None, view_match=None, view_first=False, view_spacing=None,
                 view_widen=0.0):
        self.calls += 1
        pts = np.asarray(points, np.float64)[::200]
        return SimpleNamespace(registered=True, reason="", T_cam_from_cloud=self.poses.pop(0),
                               points=pts, inliers=np.ones(len(pts), bool), num_inliers=len(pts),
                               inlier_ratio=1.0, pnp_iterations=10, pnp_seeding="no prior")


def test_the_localizer_registers_once_then_follows_the_flow():
    first = _texture()
    reg = _Registrar(np.eye(4), np.eye(4))
    p = {**defaults(), "mode": "map", "global_search": False, "flow_tracking": True}
    loc = Localizer(reg, p, map_mode=True)
    loc.set_map(_plane_points().astype(np.float32), None, "map")
    loc.set_prior(np.eye(4))
    out = loc.localize(np.dstack([first] * 3), K, SECOND)
    assert out.status == REGISTERED and reg.calls == 1 and loc.flow.tracks.active
    for step in range(1, 4):
        T_true = _pose(1.0 * step, [0.03 * step, 0.0, 0.0])
        out = loc.localize(np.dstack([_view(first, T_true)] * 3), K, SECOND + step * SECOND // 10)
        assert out.status == REGISTERED and "optical flow" in out.message, out.message
        position, angle = _errors(out.T_cam_from_cloud, T_true)
        assert position < 0.01 and angle < 0.3
    assert reg.calls == 1 and loc.tracker.state.value == "TRACKING"
    # a blank image: the flow has no pose, the network registers it (and anchors anew)
    out = loc.localize(np.full((*SHAPE, 3), 128, np.uint8), K, SECOND + 5 * SECOND // 10)
    assert reg.calls == 2 and "optical flow" not in out.message
    # a new prior is a re-initialisation: the tracks made before it are not followed
    loc.set_prior(np.eye(4))
    reg.poses.append(np.eye(4))
    loc.localize(np.dstack([first] * 3), K, 2 * SECOND)
    assert reg.calls == 3


class _NoPose(_Registrar):
    """A registrar that never finds the pose (the network in a room it never saw, on a map
    without colours)."""

    def register(self, *args, **kwargs):
        self.calls += 1
        return SimpleNamespace(registered=False, reason="too few matches",
                               T_cam_from_cloud=np.eye(4), points=np.zeros((0, 3)),
                               inliers=np.zeros(0, bool), num_inliers=0, inlier_ratio=0.0,
                               pnp_iterations=10, pnp_seeding="no prior")


@pytest.mark.parametrize("trust", [False, True])
def test_a_trusted_initial_pose_is_followed_when_no_registration_confirms_it(trust):
    first = _texture()
    p = {**defaults(), "mode": "map", "global_search": False, "flow_tracking": True,
         "trust_initial_pose": trust}
    loc = Localizer(_NoPose(), p, map_mode=True)
    loc.set_map(_plane_points().astype(np.float32), None, "map")      # no colours
    loc.set_prior(np.eye(4))
    out = loc.localize(np.dstack([first] * 3), K, SECOND)
    if not trust:
        assert out.status != REGISTERED and not loc.flow.tracks.active
        return
    assert out.status == REGISTERED and "the initial pose, trusted" in out.message
    assert np.allclose(out.T_cam_from_cloud, np.eye(4)) and loc.flow.tracks.active
    T_true = _pose(1.0, [0.03, 0.0, 0.0])
    out = loc.localize(np.dstack([_view(first, T_true)] * 3), K, SECOND + SECOND // 10)
    assert out.status == REGISTERED and "optical flow" in out.message, out.message
    position, angle = _errors(out.T_cam_from_cloud, T_true)
    assert position < 0.01 and angle < 0.3
    # only the image right after an initial pose: a later one that loses the flow is not
    # given the motion model's guess
    out = loc.localize(np.full((*SHAPE, 3), 128, np.uint8), K, SECOND + 2 * SECOND // 10)
    assert out.status != REGISTERED


class _SlowRegistrar(_Registrar):
    def register(self, *args, **kwargs):
        time.sleep(1.0)                   # slower than the test's _CATCH_UP_AFTER_S
        return super().register(*args, **kwargs)


def test_after_a_slow_registration_the_flow_follows_the_dropped_images(monkeypatch):
    """The node dropped images while the first registration ran: the flow follows them
    (Localizer.catch_up), so the newest image is tracked, not registered at a stale
    prediction; after a quick step there is nothing to catch up."""
    # a threshold no flow step reaches on a loaded CI machine (the five catch-ups' time
    # counts towards the next image's), and a registration slower than it
    monkeypatch.setattr(localizer_module, "_CATCH_UP_AFTER_S", 0.9)
    first = _texture()
    reg = _SlowRegistrar(np.eye(4))
    p = {**defaults(), "mode": "map", "global_search": False, "flow_tracking": True}
    loc = Localizer(reg, p, map_mode=True)
    loc.set_map(_plane_points().astype(np.float32), None, "map")
    loc.set_prior(np.eye(4))
    assert loc.catch_up(np.dstack([first] * 3), K, SECOND // 2) is None  # nothing yet
    assert loc.localize(np.dstack([first] * 3), K, SECOND).status == REGISTERED
    assert loc.slow_registration
    poses = [_pose(1.0 * step, [0.04 * step, 0.0, 0.0]) for step in range(1, 7)]
    for step, T_true in enumerate(poses[:-1], start=1):              # the dropped ones
        caught = loc.catch_up(np.dstack([_view(first, T_true)] * 3), K,
                              SECOND + step * SECOND // 30)
        assert caught.status == REGISTERED                           # a pose it may publish
        position, angle = _errors(caught.T_cam_from_cloud, T_true)
        assert position < 0.01 and angle < 0.3
    out = loc.localize(np.dstack([_view(first, poses[-1])] * 3), K, SECOND + 6 * SECOND // 30)
    assert out.status == REGISTERED and "optical flow" in out.message and reg.calls == 1
    position, angle = _errors(out.T_cam_from_cloud, poses[-1])
    assert position < 0.01 and angle < 0.3
    assert not loc.slow_registration                                 # a flow pose is quick
    assert loc.catch_up(np.dstack([first] * 3), K, SECOND + 7 * SECOND // 30) is None
    # ... unless catching up before it took long: the images dropped then are followed next
    loc._caught_up_s = 1.0
    T_next = _pose(7.0, [0.28, 0.0, 0.0])
    assert loc.localize(np.dstack([_view(first, T_next)] * 3), K,
                        SECOND + 8 * SECOND // 30).status == REGISTERED
    assert loc.slow_registration and loc._caught_up_s == 0.0


def _shift(x: float) -> np.ndarray:
    return make_transform(np.eye(3), [x, 0.0, 0.0])


def test_one_registration_alone_never_moves_the_correction():
    corr = AnchorCorrection(FlowConfig(correction_radius=0.1, correction_support=2))
    T_flow = _pose(10.0, [0.2, 0.1, 0.5])
    assert np.allclose(corr.estimate(T_flow)[0], np.eye(4))
    corr.add(T_flow, T_flow @ _shift(0.5))                  # one registration 0.5 m away
    D, support = corr.estimate(T_flow)
    assert support == 0 and np.allclose(D, np.eye(4))
    corr.add(T_flow, T_flow @ _shift(0.52))                 # a second that agrees with it
    D, support = corr.estimate(T_flow)
    assert support == 2 and np.allclose(D[:3, 3], [0.51, 0.0, 0.0], atol=1e-9)
    corr.add(T_flow, T_flow @ _shift(-2.0))                 # an outlier changes nothing
    assert np.allclose(corr.estimate(T_flow)[0], D)


def test_a_registration_that_agrees_with_the_anchor_averages_with_it():
    corr = AnchorCorrection(FlowConfig(correction_radius=0.1, correction_support=2))
    corr.add(np.eye(4), _shift(0.04))
    D, support = corr.estimate(np.eye(4))
    assert support == 2 and np.allclose(D[:3, 3], [0.02, 0.0, 0.0])
    corr = AnchorCorrection(FlowConfig(correction_samples=3))
    for x in (0.5, 0.5, 0.5):
        corr.add(np.eye(4), _shift(x))
    assert len(corr.samples) == 3                           # the anchor's sample aged out


class _Checks(_Registrar):
    """The first call anchors at a pose 30 cm off; every check registers at the truth."""

    def __init__(self, truth):
        super().__init__(_shift(0.3))
        self.truth, self.priors = truth, []

    def register(self, image, K_, points, colors=None, prior=None, global_hypothesis=None,
                 image_cache=None, view_match=None, view_first=False, view_spacing=None,
                 view_widen=0.0):
        self.priors.append(prior)
        if self.calls:
            self.poses.append(self.truth[0])
        return super().register(image, K_, points, colors, prior, global_hypothesis, image_cache)


@pytest.mark.parametrize("background", [False, True])
def test_checks_correct_a_wrong_anchor(background):
    first = _texture()
    truth = [np.eye(4)]
    reg = _Checks(truth)
    p = {**defaults(), "mode": "map", "global_search": False, "flow_tracking": True,
         "flow_check_interval": 2, "max_speed": 0.0, "max_translation_jump": 0.0}
    loc = Localizer(reg, p, map_mode=True, background_checks=background)
    loc.set_map(_plane_points().astype(np.float32), None, "map")
    loc.set_prior(np.eye(4))
    errors = []
    for step in range(12):
        truth[0] = _pose(0.2 * step, [0.01 * step, 0.0, 0.0])
        if background and loc.flow._job is not None:
            loc.flow._job[0].result()          # let the worker finish, as time would
        out = loc.localize(np.dstack([_view(first, truth[0])] * 3), K, SECOND + step * SECOND // 10)
        assert out.status == REGISTERED, out.message
        errors.append(_errors(out.T_cam_from_cloud, truth[0])[0])
    assert errors[0] > 0.25 and errors[1] > 0.25          # the anchor's error, kept by the flow
    assert max(errors[-3:]) < 0.02, errors                 # two checks agreed: corrected
    assert reg.calls >= 3 and loc.flow.tracks.active
