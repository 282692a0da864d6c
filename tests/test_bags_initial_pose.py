"""``a2si-bag-eval --live --initial-pose`` / ``a2si-demo --map --initial-pose``: the node gets
the first image's true pose on its prior topic before the replay, so map mode starts tracking
at once instead of searching the map (what a user's RViz "2D Pose Estimate" does)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from a2si_core.geometry import invert_transform
from bags import demo, evaluate, evaluate_live
from bags.replay import inspect_bag, read_frames
from _bags import ros_env, tiny_bag, tiny_map_bag  # noqa: F401 (fixtures)


def test_the_prior_is_the_first_images_ground_truth_in_the_map_frame(tiny_map_bag):
    frame, T_map_from_cam = evaluate_live._initial_prior(tiny_map_bag, inspect_bag(tiny_map_bag))
    first = next(read_frames(tiny_map_bag))
    assert frame == first.cloud_frame == "map"
    np.testing.assert_allclose(T_map_from_cam, invert_transform(first.T_cam_from_cloud_gt))


def test_an_initial_pose_needs_a_map_bag_and_a_live_run(tiny_bag, tiny_map_bag, tmp_path):
    with pytest.raises(ValueError, match="needs a map bag"):
        evaluate_live._initial_prior(tiny_bag, inspect_bag(tiny_bag))
    with pytest.raises(ValueError, match="needs --live"):
        evaluate.run_evaluation(tiny_map_bag, tmp_path / "x.json", initial_pose=True)
    assert evaluate.main([str(tiny_map_bag), "--json", str(tmp_path / "x.json"),
                          "--initial-pose"]) == 2
    with pytest.raises(SystemExit):
        demo.main(["--initial-pose", "--out-dir", str(tmp_path / "demo")])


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
    assert "prior pose received" not in log and "global search" in log, log
