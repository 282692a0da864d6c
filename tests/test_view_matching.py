"""The view step (a2si_core.view_matching, ``cfg.view``): a textured plane whose cloud carries
the texture's colours, seen from known poses (the images are the first view warped by the
plane's homography, as in test_flow_tracking), so the pose from the matches to the cloud's
renderings can be checked against the truth; and how the Registrar uses it."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from a2si_core.config import ModelConfig, ViewMatchConfig, apply_inference_overrides, make_config
from a2si_core.registrar import Registrar
from a2si_core.view_matching import (ViewMatch, ViewMatcher, _canvas_pad, _mutual_nearest,
                                      front_depth, ring_viewpoints)
from tests.test_flow_tracking import K, _errors, _pose, _texture, _view
from tests.test_map_alignment import _colored_plane

needs_wheel = pytest.mark.usefixtures("weights_installed")     # tests/conftest.py


def _rgb(gray: np.ndarray) -> np.ndarray:
    return np.repeat(gray[..., None], 3, axis=2)


@pytest.fixture(scope="module")
def plane():
    texture = _texture()
    points, colors = _colored_plane(texture)
    return texture, points, colors


@needs_wheel
@pytest.mark.parametrize("matcher", ["lightglue", "nearest"])
def test_a_view_far_from_the_viewpoint_is_posed_by_the_matches(plane, matcher):
    texture, points, colors = plane
    T_true = _pose(8.0, [0.25, -0.05, 0.1])
    image = _rgb(_view(texture, T_true))
    assert _errors(np.eye(4), T_true)[0] > 0.25
    matcher_ = ViewMatcher(ViewMatchConfig(enabled=True, matcher=matcher, max_keypoints=512))
    out = matcher_.register(image, K, points, colors, [np.eye(4)], spacing=0.01)
    assert out.matched, out.reason
    position, angle = _errors(out.T_cam_from_cloud, T_true)
    # matched at half size (120 x 160 px): a few centimetres at 2 m
    assert position < 0.03 and angle < 1.0, (position, angle)
    assert out.num_inliers >= 30 and len(out.points) == len(out.pixels) == out.num_inliers
    # the inliers' points lie on the plane, where the pose projects them to their pixels
    assert np.allclose(out.points[:, 2], 2.0, atol=0.03)
    cam = out.points @ out.T_cam_from_cloud[:3, :3].T + out.T_cam_from_cloud[:3, 3]
    uv = cam[:, :2] / cam[:, 2:] * K[0, 0] + K[:2, 2]
    assert np.median(np.linalg.norm(uv - out.pixels, axis=1)) < 2.0
    assert out.viewpoint == 0 and out.ms > 0


@needs_wheel
@pytest.mark.parametrize("turn", [54.0, -50.0])
def test_a_camera_turned_beyond_the_viewpoints_view_is_found_on_a_widened_canvas(plane, turn):
    """The camera at the identity, the viewpoint turned away from it (a rough start's yaw):
    its rendering shares too little with the image, the widened one holds it."""
    texture, points, colors = plane
    image = _rgb(texture)
    viewpoint = _pose(turn, [0.0, 0.0, 0.0])
    matcher = ViewMatcher(ViewMatchConfig(enabled=True, max_keypoints=512))
    plain = matcher.register(image, K, points, colors, [viewpoint], spacing=0.01)
    assert not plain.matched, plain.num_inliers
    wide = matcher.register(image, K, points, colors, [viewpoint], spacing=0.01, widen=0.8)
    assert wide.matched, wide.reason
    position, angle = _errors(wide.T_cam_from_cloud, np.eye(4))
    assert position < 0.02 and angle < 0.5, (position, angle)


def test_a_widened_canvas_grows_by_its_fractions_on_each_side():
    assert _canvas_pad((240, 320), 0.0, 0.15) == (0, 0)
    assert _canvas_pad((240, 320), 0.5, 0.15) == (36, 160)
    assert _canvas_pad((120, 160), 0.8, 0.0) == (0, 128)


@needs_wheel
def test_the_same_image_again_reuses_its_keypoints(plane, monkeypatch):
    """A searched image is matched to the map's views and then registered at their poses:
    its keypoints are found once, and another image (or a changed pixel) gets its own."""
    texture, _, _ = plane
    image = _rgb(_view(texture, _pose(3.0, [0.05, 0.0, 0.0])))
    matcher = ViewMatcher(ViewMatchConfig(enabled=True, max_keypoints=256))
    extracted = []
    real = matcher._features
    monkeypatch.setattr(matcher, "_features", lambda im: extracted.append(1) or real(im))
    first = matcher.image_features(image)
    assert matcher.image_features(image.copy()) is first and len(extracted) == 1
    changed = image.copy()
    changed[0, 0, 0] ^= 1
    other = matcher.image_features(changed)
    assert other is not first and len(extracted) == 2
    assert torch.equal(matcher.image_features(image).descriptors, first.descriptors)


@needs_wheel
def test_keypoints_still_being_found_on_another_thread_give_the_same_pose(plane):
    """The Registrar hands the image's keypoints over as a Future of its worker thread; the
    first rendering's are found meanwhile, and the pose is the one computed in line."""
    from concurrent.futures import ThreadPoolExecutor
    texture, points, colors = plane
    image = _rgb(_view(texture, _pose(8.0, [0.25, -0.05, 0.1])))
    cfg = ViewMatchConfig(enabled=True, max_keypoints=512)
    inline = ViewMatcher(cfg).register(image, K, points, colors, [np.eye(4)], spacing=0.01)
    matcher = ViewMatcher(cfg)
    with ThreadPoolExecutor(1) as pool:
        later = pool.submit(matcher.image_features, image)
        out = matcher.register(image, K, points, colors, [np.eye(4)], spacing=0.01,
                               features=later)
    assert inline.matched and out.matched and out.num_inliers == inline.num_inliers
    assert np.allclose(out.T_cam_from_cloud, inline.T_cam_from_cloud)


@needs_wheel
def test_viewpoints_are_tried_in_order_and_useless_ones_say_why(plane):
    texture, points, colors = plane
    T_true = _pose(3.0, [0.05, 0.0, 0.0])
    image = _rgb(_view(texture, T_true))
    behind = _pose(180.0, [0.0, 0.0, 0.0])          # looks away from the plane
    matcher = ViewMatcher(ViewMatchConfig(enabled=True, matcher="nearest", max_keypoints=512))
    out = matcher.register(image, K, points, colors, [behind, np.eye(4)], spacing=0.01)
    assert out.matched and out.viewpoint == 1
    assert _errors(out.T_cam_from_cloud, T_true)[0] < 0.03
    # the first viewpoint that gives a pose is kept, the later ones are not tried ...
    first = matcher.register(image, K, points, colors, [np.eye(4), T_true], spacing=0.01)
    assert first.matched and first.viewpoint == 0
    # ... unless all are asked for: then the most inliers win
    every = ViewMatcher(dataclasses.replace(matcher.cfg, all_viewpoints=True)).register(
        image, K, points, colors, [behind, np.eye(4), T_true], spacing=0.01)
    assert every.matched and every.viewpoint in (1, 2)
    alone = matcher.register(image, K, points, colors, [behind], spacing=0.01)
    assert not alone.matched and "covers 0 %" in alone.reason
    assert np.array_equal(alone.T_cam_from_cloud, np.eye(4))


@needs_wheel
def test_a_blank_cloud_gives_no_pose(plane):
    texture, points, _ = plane
    image = _rgb(_view(texture, np.eye(4)))
    out = ViewMatcher(ViewMatchConfig(enabled=True, matcher="nearest")).register(
        image, K, points, np.full((len(points), 3), 90, np.uint8), [np.eye(4)], spacing=0.01)
    assert not out.matched and "viewpoint 0" in out.reason


def test_points_and_colours_must_pair(plane):
    _, points, colors = plane
    with pytest.raises(ValueError, match="one colour per point"):
        ViewMatcher().register(np.zeros((240, 320, 3), np.uint8), K, points, colors[:-1],
                               [np.eye(4)])
    out = ViewMatcher().register(np.zeros((240, 320, 3), np.uint8), K, points[:3], colors[:3],
                                 [np.eye(4)])
    assert not out.matched and "3 points" in out.reason


def test_mutual_nearest_keeps_only_pairs_that_choose_each_other():
    d0 = torch.nn.functional.normalize(torch.tensor([[1.0, 0, 0], [0, 1, 0], [0.9, 0.1, 0]]), dim=1)
    d1 = torch.nn.functional.normalize(torch.tensor([[0, 0.95, 0.05], [1.0, 0, 0.0]]), dim=1)
    pairs = _mutual_nearest(d0, d1, 0.0).tolist()
    assert sorted(pairs) == [[0, 1], [1, 0]]      # point 2 prefers 1, which prefers point 0
    assert _mutual_nearest(d0, d1, 0.999).tolist() == [[0, 1]]
    assert _mutual_nearest(d0[:0], d1, 0.0).shape == (0, 2)


def test_front_depth_drops_holes_and_occluding_edges():
    depth = np.full((10, 10), 2.0, np.float32)
    depth[:, 6:] = 3.0                              # a step: an occluding edge at column 5/6
    depth[2, 2] = 0.0                               # a hole
    pixels = np.array([[3.0, 5.0], [5.0, 5.0], [2.0, 3.0], [8.0, 8.0], [3.4, 5.2]])
    got = front_depth(depth, pixels, 0.05)
    assert got.tolist() == [2.0, 0.0, 0.0, 3.0, 2.0]


def test_config_is_an_inference_section_and_old_checkpoints_load_without_it():
    data = make_config("live", "M8").to_dict()
    data.pop("view")
    cfg = ModelConfig.from_dict(data)
    assert cfg.view == ViewMatchConfig()
    cfg = apply_inference_overrides(cfg, ["view.enabled=true", "view.min_inliers=50",
                                          "view.matcher=nearest"])
    assert cfg.view.enabled and cfg.view.min_inliers == 50 and cfg.view.matcher == "nearest"


@pytest.mark.parametrize("field, value", [("scale", 0.0), ("scale", 1.5), ("rounds", 0),
                                          ("min_inliers", 3), ("matcher", "sift"),
                                          ("min_coverage", 2.0), ("widen_max", 2.5),
                                          ("widen_vertical", -0.1)])
def test_config_refuses_bad_values(field, value):
    with pytest.raises(ValueError, match=f"view.{field}"):
        ViewMatchConfig(**{field: value})


class _FakeMatcher:
    """Stands in for the Registrar's ViewMatcher: records the viewpoints, returns ``result``."""

    def __init__(self, result: ViewMatch, cfg: ViewMatchConfig):
        self.result, self.cfg, self.viewpoints, self.calls = result, cfg, None, []
        self.widths = []                 # each call's ``widen``

    def image_features(self, image):
        return "features of " + str(image.shape)

    def register(self, image, K, points, colors, viewpoints, spacing=None, features=None,
                 widen=0.0):
        # the image's keypoints, as a Future of the Registrar's worker thread
        assert features.result() == "features of " + str(image.shape)
        self.viewpoints = [np.asarray(v) for v in viewpoints]
        self.calls.append(self.viewpoints)
        self.widths.append(widen)
        result = self.result(widen) if callable(self.result) else self.result
        return dataclasses.replace(result)


def _registrar(enabled: bool) -> Registrar:
    cfg = make_config("live", "M8")
    return Registrar.from_config(dataclasses.replace(cfg, view=ViewMatchConfig(enabled=enabled)))


def _fragment(rng):
    points = rng.uniform([-1, -1, 1.5], [1, 1, 3], (3000, 3)).astype(np.float32)
    colors = rng.integers(0, 255, (3000, 3)).astype(np.uint8)
    image = rng.integers(0, 255, (240, 320, 3)).astype(np.uint8)
    return image, points, colors


def test_the_registrar_takes_the_view_steps_pose_when_it_matches(monkeypatch):
    rng = np.random.default_rng(0)
    image, points, colors = _fragment(rng)
    reg = _registrar(True)
    T_view = _pose(5.0, [0.1, 0.0, 0.0])
    fake = _FakeMatcher(ViewMatch(True, T_view, 80, ms=12.0), reg.cfg.view)
    monkeypatch.setattr(reg, "_view_matcher", fake)
    res = reg.register(image, K, points, colors)
    assert res.registered and res.pose_source == "view" and res.view_inliers == 80
    assert np.allclose(res.T_cam_from_cloud, T_view) and res.timings_ms["view"] == 12.0
    # the cloud's own frame is always the first viewpoint, the network's pose the second
    # when it has one
    assert np.allclose(fake.viewpoints[0], np.eye(4)) and len(fake.viewpoints) <= 2
    # a prior: the view step works in the prior's camera frame; the pose comes back in the
    # cloud's
    prior = _pose(0.0, [0.0, 0.0, 0.5])
    res = reg.register(image, K, points, colors, prior=prior)
    assert res.pose_source == "view" and np.allclose(res.T_cam_from_cloud, T_view @ prior)


def test_the_registrar_keeps_the_network_when_the_view_step_fails_or_cannot_run(monkeypatch):
    rng = np.random.default_rng(1)
    image, points, colors = _fragment(rng)
    reg = _registrar(True)
    fake = _FakeMatcher(ViewMatch(False, np.eye(4), reason="viewpoint 0: 3 matches"),
                        reg.cfg.view)
    monkeypatch.setattr(reg, "_view_matcher", fake)
    res = reg.register(image, K, points, colors)
    assert res.pose_source == "network" and res.view_inliers == 0
    if not res.registered:
        assert "view step: viewpoint 0: 3 matches" in res.reason
    # no colours, or the step off for the call: not run at all
    fake.viewpoints = None
    res = reg.register(image, K, points)
    assert fake.viewpoints is None and "view" not in res.timings_ms
    res = reg.register(image, K, points, colors, view_match=False)
    assert fake.viewpoints is None and "view" not in res.timings_ms
    # off in the config (the paper's pipeline): not run unless asked for
    off = _registrar(False)
    fake.cfg = off.cfg.view
    monkeypatch.setattr(off, "_view_matcher", fake)
    off.register(image, K, points, colors)
    assert fake.viewpoints is None


def test_view_first_skips_the_network_when_the_clouds_frame_gives_a_pose(monkeypatch):
    rng = np.random.default_rng(2)
    image, points, colors = _fragment(rng)
    reg = _registrar(True)
    T_view = _pose(4.0, [0.05, 0.0, 0.0])
    pixels, cloud_points = rng.uniform(0, 200, (40, 2)), rng.uniform(-1, 1, (40, 3))
    fake = _FakeMatcher(ViewMatch(True, T_view, 40, pixels, cloud_points, ms=9.0), reg.cfg.view)
    monkeypatch.setattr(reg, "_view_matcher", fake)
    monkeypatch.setattr(reg.model, "forward", lambda *a, **k: pytest.fail("the network ran"))
    prior = _pose(0.0, [0.0, 0.0, 0.5])
    res = reg.register(image, K, points, colors, prior=prior, view_first=True)
    assert res.registered and res.pose_source == "view" and res.num_inliers == 40
    assert np.allclose(res.T_cam_from_cloud, T_view @ prior)
    assert len(fake.calls) == 1 and np.allclose(fake.calls[0][0], np.eye(4))
    # its correspondences are the view step's, in the cloud's frame
    assert np.allclose(res.pixels, pixels) and res.inliers.all()
    back = res.points @ prior[:3, :3].T + prior[:3, 3]      # into the prior's camera frame
    assert np.allclose(back, cloud_points, atol=1e-5)


def test_view_first_falls_back_to_the_network_without_retrying_the_clouds_frame(monkeypatch):
    rng = np.random.default_rng(3)
    image, points, colors = _fragment(rng)
    reg = _registrar(True)
    fake = _FakeMatcher(ViewMatch(False, np.eye(4), reason="viewpoint 0: 2 matches", ms=5.0),
                        reg.cfg.view)
    monkeypatch.setattr(reg, "_view_matcher", fake)
    ran = []
    forward = reg.model.forward
    monkeypatch.setattr(reg.model, "forward", lambda *a, **k: ran.append(1) or forward(*a, **k))
    res = reg.register(image, K, points, colors, view_first=True)
    assert ran and res.pose_source == "network"
    # first the cloud's frame alone; after the network only its pose, when it has one
    assert np.allclose(fake.calls[0][0], np.eye(4)) and len(fake.calls[0]) == 1
    assert all(not np.allclose(c[0], np.eye(4)) for c in fake.calls[1:]) and len(fake.calls) <= 2
    if not res.registered:
        assert "view step: viewpoint 0: 2 matches" in res.reason



def test_view_first_widens_the_priors_rendering_before_the_network(monkeypatch):
    """A rough prior (``view_widen``): when its rendering gives no pose, the widened one is
    tried before the network, and its pose is the result; without a prior, or with
    ``view_widen`` 0, nothing is widened."""
    rng = np.random.default_rng(5)
    image, points, colors = _fragment(rng)
    reg = _registrar(True)
    T_view = _pose(15.0, [0.2, 0.0, 0.0])
    pixels, cloud_points = rng.uniform(0, 200, (40, 2)), rng.uniform(-1, 1, (40, 3))
    fake = _FakeMatcher(lambda widen: ViewMatch(True, T_view, 40, pixels, cloud_points, ms=9.0)
                        if widen > 0 else ViewMatch(False, np.eye(4), reason="22 < 30", ms=3.0),
                        reg.cfg.view)
    monkeypatch.setattr(reg, "_view_matcher", fake)
    monkeypatch.setattr(reg.model, "forward", lambda *a, **k: pytest.fail("the network ran"))
    prior = _pose(0.0, [0.0, 0.0, 0.5])
    res = reg.register(image, K, points, colors, prior=prior, view_first=True, view_widen=1.5)
    assert res.registered and res.pose_source == "view"
    assert np.allclose(res.T_cam_from_cloud, T_view @ prior)
    # the prior's own canvas first, then widened, at most view.widen_max
    assert fake.widths == [0.0, reg.cfg.view.widen_max]
    assert "widened by 0.80" in res.pnp_seeding and res.timings_ms["view"] == 12.0
    monkeypatch.delattr(reg.model, "forward")          # the network may run from here on
    for kwargs in ({"prior": prior}, {"view_widen": 0.8}):
        fake.widths = []
        reg.register(image, K, points, colors, view_first=True, **{"view_widen": 0.0, **kwargs})
        assert 0.8 not in fake.widths and all(w == 0.0 for w in fake.widths), kwargs


def test_the_ring_looks_at_the_clouds_median_point_from_around_its_frame():
    rng = np.random.default_rng(4)
    points = np.column_stack([rng.uniform(-1, 1, (500, 2)), np.full(500, 2.0)])
    ring = ring_viewpoints(points, 0.2)
    assert len(ring) == 8
    pivot = np.median(points, axis=0)
    distances = []
    for T in ring:
        R, t = T[:3, :3], T[:3, 3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0)
        centre = -R.T @ t
        assert abs(centre[2]) < 1e-9                          # beside the frame, not ahead
        distances.append(np.linalg.norm(centre))
        seen = R @ pivot + t                                  # the median point, camera frame
        assert np.allclose(seen[:2], 0.0, atol=1e-9) and seen[2] > 0
        assert abs(R[0] @ [0.0, 1.0, 0.0]) < 1e-9             # upright: image x stays level
    # 0.2 x the median point's 2 m: 0.4 m sideways or up/down, 0.4 * sqrt(2) diagonally
    assert sorted(np.round(distances, 6)) == [0.4] * 4 + [round(0.4 * np.sqrt(2), 6)] * 4
    assert ring_viewpoints(points, 0.0) == []
    assert ring_viewpoints(points * [1, 1, -1], 0.2) == []    # the cloud behind its frame


def _ring_registrar(ring_offset: float) -> Registrar:
    cfg = make_config("live", "M8")
    view = ViewMatchConfig(enabled=True, ring_offset=ring_offset)
    return Registrar.from_config(dataclasses.replace(cfg, view=view))


@pytest.mark.parametrize("view_first", [False, True])
def test_a_cloud_without_a_prior_is_tried_from_the_ring_when_its_frame_fails(monkeypatch,
                                                                             view_first):
    rng = np.random.default_rng(5)
    image, points, colors = _fragment(rng)
    reg = _ring_registrar(0.2)
    fake = _FakeMatcher(ViewMatch(False, np.eye(4), reason="viewpoint 0: 2 matches", ms=5.0),
                        reg.cfg.view)
    monkeypatch.setattr(reg, "_view_matcher", fake)
    res = reg.register(image, K, points, colors, view_first=view_first)
    ring = ring_viewpoints(points, 0.2)
    assert len(fake.calls[-1]) == 8
    assert all(np.allclose(a, b) for a, b in zip(fake.calls[-1], ring))
    assert res.timings_ms["view"] == pytest.approx(5.0 * len(fake.calls))
    if not res.registered:
        assert "8 viewpoints around the cloud's frame: no pose" in res.reason
    # a prior (map mode): the crop is in the prior's frame, the ring is not tried
    fake.calls.clear()
    reg.register(image, K, points, colors, prior=_pose(0.0, [0.0, 0.0, 0.2]),
                 view_first=view_first)
    assert all(len(c) < 8 for c in fake.calls)
    # off: not tried
    off = _ring_registrar(0.0)
    fake.calls.clear()
    monkeypatch.setattr(off, "_view_matcher", fake)
    off.register(image, K, points, colors, view_first=view_first)
    assert all(len(c) < 8 for c in fake.calls)


def test_the_first_ring_viewpoint_that_gives_a_pose_is_the_result(monkeypatch):
    rng = np.random.default_rng(6)
    image, points, colors = _fragment(rng)
    reg = _ring_registrar(0.2)
    T_ring = _pose(3.0, [0.4, 0.0, 0.0])
    results = iter([ViewMatch(False, np.eye(4), reason="viewpoint 0: 2 matches", ms=5.0)] * 2)

    class Matcher(_FakeMatcher):
        def register(self, image, K, points, colors, viewpoints, spacing=None, features=None,
                     widen=0.0):
            self.calls.append(list(viewpoints))
            if len(viewpoints) == 8:
                return ViewMatch(True, T_ring, 60, ms=7.0, viewpoint=2)
            return next(results)

    fake = Matcher(None, reg.cfg.view)
    monkeypatch.setattr(reg, "_view_matcher", fake)
    res = reg.register(image, K, points, colors, view_first=True)
    assert res.registered and res.pose_source == "view" and res.view_inliers == 60
    assert np.allclose(res.T_cam_from_cloud, T_ring)
