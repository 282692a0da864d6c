"""Bag replay (rclpy, serialized bytes as-is) and a2si-bag-eval offline vs live."""
from __future__ import annotations

import csv
import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from a2si_core.checkpoint import save_checkpoint
from a2si_core.config import make_config
from a2si_core.registrar import Registrar
from bags import evaluate
from bags.replay import Replayer, _messages
from _bags import ros_env, tiny_bag  # noqa: F401 (fixtures)

REPO = Path(__file__).resolve().parents[1]


def test_replay_publishes_bytes_as_is_at_rate(ros_env, tiny_bag):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile
    from rclpy.qos import DurabilityPolicy
    from sensor_msgs.msg import Image, PointCloud2
    from tf2_msgs.msg import TFMessage          # ./run setup builds it into .venv
    types = {"/camera/image_raw": Image, "/cloud/fragment": PointCloud2,
             "/tf_static": TFMessage}
    expected = {t: [bytes(raw) for _, _, raw in _messages(tiny_bag, [t])] for t in types}
    assert len(expected["/tf_static"]) == 1                  # the bag's map -> cloud frames
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("replay_test", context=ctx)
        got = {t: [] for t in expected}
        for topic, cls in types.items():
            # /tf_static as tf2's static listener subscribes: latched (transient local)
            qos = QoSProfile(depth=50, durability=DurabilityPolicy.TRANSIENT_LOCAL
                             if topic == "/tf_static" else DurabilityPolicy.VOLATILE)
            node.create_subscription(cls, topic, lambda b, t=topic: got[t].append(bytes(b)),
                                     qos, raw=True)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        spin = threading.Thread(target=ex.spin, daemon=True)
        spin.start()
        rep = Replayer(node, tiny_bag, rate=2.0)
        assert rep.skipped == [] and "/tf_static" in rep.publishers     # replayed too
        assert rep.wait_for_subscribers(list(types), 10.0)
        t0 = time.monotonic()
        sent = rep.run()
        elapsed = time.monotonic() - t0
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline and any(len(got[t]) < len(expected[t]) for t in got):
            time.sleep(0.05)
        ex.shutdown(timeout_sec=1.0)
    finally:
        rclpy.try_shutdown(context=ctx)
    assert sent == sum(len(v) for v in expected.values()) + 2 * 5      # + camera_info, GT
    assert sent == 5 * 4 + 1                             # every message of the bag, /clock aside
    assert got == expected                                             # byte for byte, in order
    bag_span = 4 * 10 / 30                                             # 5 images, 10 frames apart
    assert bag_span / 2 * 0.9 <= elapsed <= bag_span / 2 + 1.0


def _read_csv(path: Path) -> list[dict]:
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_offline_and_live_agree(ros_env, tiny_bag, tmp_path):
    # Random (seeded) live weights with permissive matching and PnP, so frames do register and
    # the comparison is not all-failed; both paths load this one checkpoint.
    cfg = make_config("live", "M8")
    cfg.matching.fine_min_similarity = -1.0
    cfg.pnp.reprojection_error = 60.0
    cfg.pnp.iterations = 500
    ckpt = save_checkpoint(tmp_path / "permissive.pt", Registrar.from_config(cfg).model, cfg)
    # The node's plausibility gates (inlier floor, jump limits) are off in both runs (offline
    # applies the node's gates with the same -p values): a frame live drops would otherwise
    # change the jump reference of the frames after it.
    gates = ["-p", "min_inliers:=0", "-p", "max_translation_jump:=0.0",
             "-p", "max_rotation_jump:=0.0"]
    off = evaluate.run_evaluation(tiny_bag, tmp_path / "off" / "off.json", checkpoint=str(ckpt),
                                  node_args=gates, progress=False)
    live = evaluate.run_evaluation(tiny_bag, tmp_path / "live" / "live.json", live=True,
                                   rate=0.1, checkpoint=str(ckpt), node_args=gates,
                                   progress=False)
    for s, d in ((off, "off"), (live, "live")):
        written = json.loads((tmp_path / d / f"{d}.json").read_text())
        for key in ("frames", "registered", "RR", "RRE_median", "RTE_median"):
            assert key in written
        assert written["frames"] == 5
        for key in ("csv", "trajectory_plot", "error_plot"):
            assert Path(s[key]).stat().st_size > 1000
    assert "latency_ms_median" in live and "dropped" in live
    assert live["node_exit_code"] == 0                      # stopped cleanly by SIGINT
    rows_off = _read_csv(Path(off["csv"]))
    rows_live = _read_csv(Path(live["csv"]))
    assert [r["stamp_ns"] for r in rows_off] == [r["stamp_ns"] for r in rows_live]
    assert off["registered"] > 0                            # the comparison is not vacuous
    # Dropping depends on this machine's load; what the node did answer must agree.
    answered = [(a, b) for a, b in zip(rows_off, rows_live) if b["status"] != "dropped"]
    assert answered and len(answered) + live["dropped"] == 5
    assert live["node_counts"]["dropped.busy"] <= live["dropped"]
    for a, b in answered:
        assert (a["status"] == "registered") == (b["status"] == "registered"), (a, b)
        if a["status"] == "registered":
            for k in ("est_x", "est_y", "est_z"):
                assert abs(float(a[k]) - float(b[k])) < 1e-3
            assert int(b["num_inliers"]) == int(a["num_inliers"])
    assert all(float(b["latency_ms"]) > 0 for _, b in answered)


class _Result:
    def __init__(self, inliers, ratio, x):
        self.num_inliers, self.inlier_ratio = inliers, ratio
        self.T_cam_from_cloud = np.eye(4)
        self.T_cam_from_cloud[0, 3] = -x              # camera centre at x in the cloud


def test_offline_gate_is_the_nodes():
    params = evaluate.node_parameters(["-p", "min_inliers:=10", "-p", "max_translation_jump:=0.5"])
    assert params["min_inliers"] == 10 and params["max_translation_jump"] == 0.5
    assert params["max_rotation_jump"] == 45.0                     # untouched default
    with pytest.raises(ValueError, match="no parameter 'min_inlier'"):
        evaluate.node_parameters(["-p", "min_inlier:=3"])
    with pytest.raises(ValueError, match=r"min_inliers=-5 is outside \[0, 1000000\]"):
        evaluate.node_parameters(["-p", "min_inliers:=-5"])
    with pytest.raises(ValueError, match="min_inliers must be of type int"):
        evaluate.node_parameters(["-p", "min_inliers:=many"])
    with pytest.raises(ValueError, match="mode must be one of"):
        evaluate.node_parameters(["-p", "mode:=both"])
    assert evaluate.node_parameters(["-p", "max_rotation_jump:=10"])["max_rotation_jump"] == 10
    gate, s = evaluate.AcceptanceGate(params), 10**9
    assert gate.rejection(0, _Result(9, 0.5, 0.0), "f") == "9 inliers < min_inliers 10"
    assert gate.rejection(s, _Result(20, 0.5, 0.0), "f") == ""     # first accepted pose
    assert gate.rejection(s + s // 5, _Result(20, 0.5, 0.8), "f") == (
        "implausible jump of 0.80 m > max_translation_jump 0.5")
    assert gate.rejection(s + s // 2, _Result(20, 0.5, 0.3), "f") == ""   # small step: accepted
    assert gate.rejection(10 * s, _Result(20, 0.5, 9.0), "f") == ""  # older than jump_timeout
    assert gate.rejection(10 * s + 1, _Result(20, 0.5, -5.0), "g") == ""  # other cloud frame
    assert gate.rejection(10 * s + 2, _Result(20, 0.5, 0.0), "g").startswith("implausible")


def test_trajectory_view_keeps_the_path_visible():
    gt = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 0.2]])
    est = np.array([[0.1, 0.1], [40.5, 80.0], [np.nan, np.nan]])
    lo, hi, shown, outside = evaluate.trajectory_view(gt, est)
    np.testing.assert_allclose(lo, [0.5 - 1.5, 0.1 - 1.5])        # GT extent 1 m + 1 m margin
    np.testing.assert_allclose(hi, [0.5 + 1.5, 0.1 + 1.5])
    assert outside.tolist() == [False, True, False]
    np.testing.assert_allclose(shown[0], est[0])                    # inside: where it is
    assert shown[1][1] == pytest.approx(hi[1])                      # on the border it crosses
    d_est, d_shown = est[1] - gt[1], shown[1] - gt[1]               # in the estimate's direction
    assert abs(d_est[0] * d_shown[1] - d_est[1] * d_shown[0]) < 1e-9 and d_shown @ d_est > 0
    assert np.isnan(shown[2]).all()
