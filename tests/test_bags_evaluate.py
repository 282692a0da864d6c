"""Bag replay (rclpy, serialized bytes as-is) and a2si-bag-eval offline vs live."""
from __future__ import annotations

import csv
import json
import threading
import time
from pathlib import Path

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from a2si_core.checkpoint import save_checkpoint
from a2si_core.config import make_config
from a2si_core.geometry import make_transform
from a2si_core.localizer import Localizer
from a2si_core.registrar import Registrar
from bags import evaluate
from bags.replay import Replayer, _messages
from _bags import ros_env, tiny_bag, tiny_map_bag  # noqa: F401 (fixtures)

REPO = Path(__file__).resolve().parents[1]
K = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]])
IMAGE = np.zeros((120, 160, 3), np.uint8)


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


class _Registrar:
    """A stand-in Registrar: hands out ``results`` in turn (the last one again when they run
    out) and records the prior each call was given."""

    def __init__(self, *results):
        self.results, self.priors, self.tracking = list(results), [], None
        self.cfg = make_config("live", "M8")

    def register(self, image, K, points, colors=None, prior=None, global_hypothesis=None,
                 image_cache=None, view_match=None, view_first=False, view_spacing=None,
                 view_widen=0.0):
        self.priors.append(prior)
        return self.results.pop(0) if len(self.results) > 1 else self.results[0]


def _result(inliers: int, x: float = 0.0, T: np.ndarray | None = None):
    if T is None:
        T = np.eye(4)
        T[0, 3] = -x                                  # camera centre at x in the cloud
    return SimpleNamespace(registered=True, reason="", T_cam_from_cloud=T, num_inliers=inliers,
                           inlier_ratio=0.5, pnp_iterations=10, pnp_seeding="no prior",
                           points=np.zeros((0, 3)), inliers=np.zeros(0, bool))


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
    with pytest.raises(ValueError, match="crop_depth_min 7.0 must be < crop_depth_max 6.0"):
        evaluate.node_parameters(["-p", "crop_depth_min:=7.0"])    # the node's cross check
    assert evaluate.node_parameters(["-p", "max_rotation_jump:=10"])["max_rotation_jump"] == 10
    # offline drives the node's own policy object with these parameters
    s = 10**9
    loc = Localizer(_Registrar(_result(9), _result(20), _result(20, 0.8), _result(20, 0.3),
                               _result(20, 9.0), _result(20, -5.0), _result(20)),
                    params, map_mode=False)
    cloud = np.zeros((100, 3), np.float32)
    got = [loc.localize(IMAGE, K, t, cloud, frame).message for t, frame in (
        (0, "f"), (s, "f"), (s + s // 5, "f"), (s + s // 2, "f"), (10 * s, "f"),
        (10 * s + 1, "g"), (10 * s + 2, "g"))]
    assert got[0] == "rejected: 9 inliers < min_inliers 10"
    assert got[1] == "registered with 20 inliers"                   # first accepted pose
    assert got[2] == "rejected: implausible jump of 0.80 m > max_translation_jump 0.5"
    assert got[3] == "registered with 20 inliers"                   # small step: accepted
    assert got[4] == "registered with 20 inliers"                   # older than jump_timeout
    assert got[5] == "registered with 20 inliers"                   # other cloud frame
    assert got[6].startswith("rejected: implausible jump")


def test_the_speed_gate_scales_with_the_time_between_poses():
    """max_speed: a 0.5 m step 0.1 s after an accepted pose is refused (2 m/s x 0.1 s + 0.2 m
    = 0.4 m), the same step 0.5 s later (1.2 m allowed) is not; max_speed 0 keeps
    max_translation_jump's 1 m."""
    s = 10**9
    results = [_result(20), _result(20, 0.5), _result(20, 0.5)]
    loc = Localizer(_Registrar(*results), evaluate.node_parameters(
        ["-p", "max_speed:=2.0", "-p", "jump_noise:=0.2"]), map_mode=False)
    cloud = np.zeros((100, 3), np.float32)
    got = [loc.localize(IMAGE, K, t, cloud, "f").message for t in (0, s // 10, s // 2)]
    assert got[0] == got[2] == "registered with 20 inliers"
    assert got[1] == ("rejected: implausible jump of 0.50 m in 0.10 s > max_speed 2.0 m/s x "
                      "time + jump_noise 0.2 m")
    off = Localizer(_Registrar(*results), evaluate.node_parameters(["-p", "max_speed:=0.0"]),
                    map_mode=False)
    assert [off.localize(IMAGE, K, t, cloud, "f").status for t in (0, s // 10)] == [
        "registered", "registered"]


def test_offline_map_mode_follows_the_nodes_tracker(tiny_map_bag, monkeypatch):
    """Map mode offline is the node's Localizer: the first image searches the map globally
    (no prior), every later one registers once against the crop at the tracker's prediction
    (the constant-velocity model over the accepted poses), which seeds PnP; the reasons are
    the node's messages and the node's pnp_* parameters reach the registrar."""
    from a2si_core.motion_model import ConstantVelocityModel
    from bags.replay import read_frames
    frames = list(read_frames(tiny_map_bag))
    assert len(frames) == 5 and frames[0].cloud_frame == "map"
    truth = {f.image.tobytes(): f.T_cam_from_cloud_gt for f in frames}

    class Perfect(_Registrar):
        """Registers every image at its ground truth."""

        def register(self, image, K, points, colors=None, prior=None, global_hypothesis=None,
                     image_cache=None, view_match=None, view_first=False, view_spacing=None,
                     view_widen=0.0):
            self.priors.append(prior)
            return _result(50, T=truth[image.tobytes()])

    reg = Perfect(None)
    monkeypatch.setattr(Registrar, "from_checkpoint", lambda *a, **k: reg)
    # the registrations between which the optical flow tracks (tests/test_flow_tracking.py
    # has the flow): with it off, every image is registered; the alignment to the map's
    # colours (tests/test_map_alignment.py) would move the poses the prediction comes from
    records = evaluate.evaluate_offline(tiny_map_bag, progress=False,
                                        node_args=["-p", "flow_tracking:=false",
                                                   "-p", "map_alignment:=false",
                                                   "-p", "network_search:=true"])
    assert [r.status for r in records] == ["registered"] * 5 and all(r.success for r in records)
    assert all(r.reason == "" for r in records)
    searched = len(reg.priors) - 4                   # the first image: one call per map crop
    assert searched >= 1 and all(p is None for p in reg.priors[:searched])
    model = ConstantVelocityModel()
    for f, prior, before in zip(frames[1:], reg.priors[searched:], frames):
        model.update(before.stamp_ns * 1e-9, before.T_cam_from_cloud_gt)
        np.testing.assert_allclose(prior, model.predict(f.stamp_ns * 1e-9), atol=1e-9)
    assert reg.cfg.pnp == make_config("live", "M8").pnp    # no pnp_* parameter given
    # nothing accepted (the inlier floor): no prior ever, every image searches the map
    reg = Perfect(None)
    monkeypatch.setattr(Registrar, "from_checkpoint", lambda *a, **k: reg)
    # (a bare off is a YAML bool to the node's parser as to node_parameters: quoted; an
    # aligned registration's inliers would count for the floor: no alignment)
    records = evaluate.evaluate_offline(tiny_map_bag, progress=False, node_args=[
        "-p", "pnp_iterations:=77", "-p", "pnp_guided:='off'", "-p", "min_inliers:=60",
        "-p", "map_alignment:=false", "-p", "network_search:=true"])
    assert reg.cfg.pnp.iterations == 77 and reg.cfg.pnp.guided is False
    assert all(r.status == "failed" for r in records) and all(p is None for p in reg.priors)
    assert all(r.reason.startswith("rejected: 50 inliers < min_inliers 60 (global search, best of")
               for r in records)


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


def test_offline_fragment_mode_takes_the_camera_prior_from_tf_static(tiny_bag, monkeypatch):
    """As the node: where /tf_static links the image's frame to the fragment's, that
    T_camera_from_cloud is the registrar's prior; where it does not (the converter's bags),
    none is."""
    from a2si_core.tf_tree import TransformTree
    from bags import evaluate_offline
    from bags.replay import read_frames, read_static_transforms
    frames = list(read_frames(tiny_bag))
    assert frames[0].image_frame == "camera_color_optical_frame"
    reg = _Registrar(_result(50))
    monkeypatch.setattr(Registrar, "from_checkpoint", lambda *a, **k: reg)
    evaluate.evaluate_offline(tiny_bag, progress=False)
    assert len(reg.priors) == len(frames) and all(p is None for p in reg.priors)
    static = read_static_transforms(tiny_bag)
    T_map_from_body = make_transform(Rotation.from_euler("y", 0.3).as_matrix(), [0.5, 0.0, 1.0])
    linked = {**static, ("map", "camera_link"): T_map_from_body}
    monkeypatch.setattr(evaluate_offline, "read_static_transforms", lambda _bag: linked)
    reg = _Registrar(_result(50))
    monkeypatch.setattr(Registrar, "from_checkpoint", lambda *a, **k: reg)
    evaluate.evaluate_offline(tiny_bag, progress=False)
    tree = TransformTree()
    for (parent, child), T in linked.items():
        tree.set(parent, child, T, 0, static=True)
    for f, prior in zip(frames, reg.priors):
        want = tree.lookup(f.image_frame, f.cloud_frame)[0]
        np.testing.assert_allclose(prior, want, atol=1e-12)



def test_a_map_bag_from_before_the_z_up_maps_gets_its_up_axis():
    """Map bags converted before maps were turned z up (no a2si.map_from_world) keep a real
    recording's y-down world: the evaluation tells the node's view search so; newer bags,
    fragment bags and a caller's own map_up are left alone."""
    from bags.evaluate import legacy_map_up
    old = {"a2si.clouds": "map", "a2si.dataset": "7scenes"}
    assert legacy_map_up(old, None) == ["-p", "map_up:=[0.0, -1.0, 0.0]"]
    assert legacy_map_up(old, ["-p", "mode:=map"])[-2:] == ["-p", "map_up:=[0.0, -1.0, 0.0]"]
    assert legacy_map_up(old, ["-p", "map_up:=[0, 0, 1]"]) == ["-p", "map_up:=[0, 0, 1]"]
    new = {**old, "a2si.map_from_world": "turned so that the world's up [0.0, -1.0, 0.0] is +z"}
    assert legacy_map_up(new, None) is None
    assert legacy_map_up({"a2si.clouds": "fragments", "a2si.dataset": "7scenes"}, None) is None
    assert legacy_map_up({"a2si.clouds": "map"}, None) is None       # not from a2si-bag-convert
