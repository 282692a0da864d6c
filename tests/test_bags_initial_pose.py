"""``a2si-bag-eval [--live] --initial-pose`` / ``a2si-demo`` (map mode): the node gets
the first image's true pose on its prior topic before the replay, so map mode starts tracking
at once instead of searching the map (what a user's RViz "2D Pose Estimate" does)."""
from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from a2si_core.config import make_config
from a2si_core.geometry import invert_transform
from a2si_core.registrar import Registrar
from bags import demo, evaluate
from bags.replay import initial_prior, inspect_bag, read_frames
from _bags import ros_env, tiny_bag, tiny_map_bag  # noqa: F401 (fixtures)


def test_the_prior_is_the_first_images_ground_truth_in_the_map_frame(tiny_map_bag):
    frame, T_map_from_cam = initial_prior(tiny_map_bag, inspect_bag(tiny_map_bag))
    first = next(read_frames(tiny_map_bag))
    assert frame == first.cloud_frame == "map"
    np.testing.assert_allclose(T_map_from_cam, invert_transform(first.T_cam_from_cloud_gt))


def test_an_initial_pose_error_moves_and_turns_the_camera(tiny_map_bag, tmp_path):
    info = inspect_bag(tiny_map_bag)
    _, T_true = initial_prior(tiny_map_bag, info)
    _, T_rough = initial_prior(tiny_map_bag, info, (0.5, 15.0))
    # the camera moved 0.5 m along its own x axis and turned 15 deg about its own y axis
    np.testing.assert_allclose(T_rough[:3, 3], T_true[:3, 3] + 0.5 * T_true[:3, 0], atol=1e-9)
    R = T_true[:3, :3].T @ T_rough[:3, :3]
    assert np.isclose(np.degrees(np.arccos((np.trace(R) - 1) / 2)), 15.0)
    np.testing.assert_allclose(R[:, 1], [0, 1, 0], atol=1e-12)
    assert evaluate.initial_pose_text(True, (0.5, 15.0)) == (
        "ground truth of the first image moved 0.5 m sideways and turned 15 deg")
    # the flag needs --initial-pose and two numbers (live too: the test below)
    out = str(tmp_path / "x.json")
    assert evaluate.main([str(tiny_map_bag), "--json", out, "--initial-pose-error", "0.5,15"]) == 2
    assert evaluate.main([str(tiny_map_bag), "--json", out, "--initial-pose",
                          "--initial-pose-error", "0.5"]) == 2


def test_offline_a_rough_initial_pose_comes_with_its_uncertainty(tiny_map_bag, monkeypatch):
    from a2si_core.localizer import Localizer
    from bags.evaluate_offline import ROUGH_POSE_UNCERTAINTY
    got = []
    monkeypatch.setattr(Localizer, "set_prior",
                        lambda self, T, uncertainty=None, extrinsic=None:
                        got.append((T, uncertainty, extrinsic)))
    monkeypatch.setattr(Registrar, "from_checkpoint",
                        lambda *a, **k: Registrar.from_config(make_config("live", "M8")))
    info = inspect_bag(tiny_map_bag)
    evaluate.evaluate_offline(tiny_map_bag, progress=False, initial_pose=True,
                              initial_pose_error=(0.5, 15.0))
    _, T_rough = initial_prior(tiny_map_bag, info, (0.5, 15.0))
    np.testing.assert_allclose(got[0][0], invert_transform(T_rough))
    assert got[0][1] == ROUGH_POSE_UNCERTAINTY and got[0][2].shape == (4, 4)
    assert np.isclose(ROUGH_POSE_UNCERTAINTY.sigma_xy, 0.5)
    assert np.isclose(np.degrees(ROUGH_POSE_UNCERTAINTY.sigma_yaw), 15.0, atol=0.01)
    got.clear()
    evaluate.evaluate_offline(tiny_map_bag, progress=False, initial_pose=True)
    assert got[0][1] is None                    # the true pose: exact


def test_an_initial_pose_needs_a_map_bag(tiny_bag, tmp_path):
    with pytest.raises(ValueError, match="needs a map bag"):
        initial_prior(tiny_bag, inspect_bag(tiny_bag))
    assert evaluate.main([str(tiny_bag), "--json", str(tmp_path / "x.json"),
                          "--initial-pose"]) == 2
    with pytest.raises(SystemExit):      # the demo's start without a pose is map mode's
        demo.main(["--search", "--fragment", "--out-dir", str(tmp_path / "demo")])


def test_offline_map_mode_starts_from_the_initial_pose(tiny_map_bag, monkeypatch):
    """Offline, the first image takes its true pose (the prior) aligned to the map's colours
    (align_initial_pose), or without that is registered at the crop around it; not searched
    for either way; without the flag it is searched for (the control)."""
    first = next(read_frames(tiny_map_bag))
    calls = []

    class Recorder:
        cfg, tracking = make_config("live", "M8"), None

        def register(self, image, K, points, colors=None, prior=None, global_hypothesis=None,
                     image_cache=None, view_match=None, view_first=False, view_spacing=None,
                     view_widen=0.0):
            calls.append((prior, image_cache))
            return SimpleNamespace(registered=False, reason="stand-in", num_inliers=0,
                                   inlier_ratio=0.0, T_cam_from_cloud=np.eye(4),
                                   pnp_iterations=0, pnp_seeding="")

    monkeypatch.setattr(Registrar, "from_checkpoint", lambda *a, **k: Recorder())
    records = evaluate.evaluate_offline(tiny_map_bag, progress=False, initial_pose=True)
    assert not calls and records[0].status == "registered" and records[0].success
    evaluate.evaluate_offline(tiny_map_bag, progress=False, initial_pose=True,
                              node_args=["-p", "align_initial_pose:=false"])
    np.testing.assert_allclose(calls[0][0], first.T_cam_from_cloud_gt, atol=1e-9)
    assert calls[0][1] is None                          # a crop registration, not the search
    calls.clear()
    evaluate.evaluate_offline(tiny_map_bag, progress=False,
                              node_args=["-p", "network_search:=true"])
    assert calls[0][0] is None and calls[0][1] is not None    # the global search's crops


def test_live_map_mode_starts_from_the_initial_pose(ros_env, tiny_map_bag, tmp_path):
    """The node logs the prior before the first image and never searches the map; the same
    run without it searches first (the control)."""
    records, extras = evaluate.evaluate_live(
        tiny_map_bag, rate=0.25, out_dir=tmp_path / "with", progress=False,
        node_args=["-p", "mode:=map", "-p", "min_inliers:=0"], initial_pose=True)
    log = Path(extras["node_log"]).read_text(errors="replace")
    assert extras["node_exit_code"] == 0, log
    assert extras["initial_pose"] == "ground truth of the first image"
    assert "prior pose received" in log and "global search" not in log, log
    assert len(records) == 5
    _, extras = evaluate.evaluate_live(
        tiny_map_bag, rate=0.25, out_dir=tmp_path / "without", progress=False,
        node_args=["-p", "mode:=map", "-p", "min_inliers:=0"])
    log = Path(extras["node_log"]).read_text(errors="replace")
    assert extras["initial_pose"] == "none"
    # the map has colours: the global search is the view search, which starts by indexing
    # the map's views (in the background: the node still stops at once, exit code 0)
    assert "prior pose received" not in log and "view search" in log, log
    assert extras["node_exit_code"] == 0, log


def test_live_a_rough_initial_pose_goes_to_initialpose_as_rviz_sends_it(ros_env, tiny_map_bag,
                                                                        tmp_path):
    """Live, a rough initial pose is the base's pose with RViz's covariance on /initialpose
    (only there: the node's "prior pose received" comes from its /initialpose callback)."""
    records, extras = evaluate.evaluate_live(
        tiny_map_bag, rate=0.25, out_dir=tmp_path, progress=False,
        node_args=["-p", "mode:=map", "-p", "min_inliers:=0"], initial_pose=True,
        initial_pose_error=(0.5, 15.0))
    log = Path(extras["node_log"]).read_text(errors="replace")
    assert extras["node_exit_code"] == 0, log
    assert extras["initial_pose"] == ("ground truth of the first image moved 0.5 m sideways "
                                      "and turned 15 deg")
    assert "prior pose received" in log and "initialpose:" not in log, log
    assert len(records) == 5


def test_the_view_index_can_be_built_before_a_live_replay(tiny_map_bag, tmp_path,
                                                           weights_installed):
    """a2si-demo --search: the first image searched offline with the node's parameters
    leaves the map's view index in view_index_cache, where the live node finds it."""
    from bags.evaluate_offline import build_view_index
    cache = tmp_path / "views"
    args = ["-p", "mode:=map", "-p", f"view_index_cache:={cache}",
            "-p", "view_search_max_views:=20"]
    outcome = build_view_index(tiny_map_bag, args)
    assert "view search" in outcome and "indexing" not in outcome, outcome
    assert len(list(cache.glob("*.npz"))) == 1
    with pytest.raises(ValueError, match="view_index_cache"):
        build_view_index(tiny_map_bag, ["-p", "mode:=map", "-p", 'view_index_cache:=""'])
