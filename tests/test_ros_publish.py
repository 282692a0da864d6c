"""The node's output path in-process (real rclpy, real Registrar object): a registration
result is published as the camera pose in the cloud frame (T_cam_from_cloud inverted), in the
optical or REP-103 body convention, with an SPD covariance and the match image; implausible
jumps and too few inliers are rejected with only a diagnostic.

The RegistrationResult here is built from the known pose, because a random-weight model
cannot register; the end-to-end tests in test_ros_node.py use the real registration."""
from __future__ import annotations

import numpy as np
import pytest

from _ros import ros, wait_for  # noqa: F401

rclpy = pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402

from a2si_core.geometry import invert_transform, make_transform, project, transform_points  # noqa: E402
from a2si_core.registrar import RegistrationResult  # noqa: E402
from a2si_ros.conversions import (image_to_numpy, ns_to_stamp, numpy_to_cloud,  # noqa: E402
                                  numpy_to_image, pose_to_matrix)
from a2si_ros.register_node import T_OPTICAL_FROM_BODY, Frame, RegisterNode  # noqa: E402

K = np.array([[200.0, 0, 80], [0, 200.0, 60], [0, 0, 1]])


def _result(T_cam_from_cloud, n=80, seed=0):
    rng = np.random.default_rng(seed)
    pts_cam = np.stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), rng.uniform(2, 4, n)], 1)
    pts = transform_points(invert_transform(T_cam_from_cloud), pts_cam)
    uv, _ = project(K, pts_cam)
    inl = np.ones(n, bool)
    inl[:5] = False
    return RegistrationResult(True, T_cam_from_cloud, uv + rng.normal(0, 0.5, uv.shape), pts,
                              np.ones(n), inl, int(inl.sum()), inl.mean(), {"total": 1.0}, "")


def _frame(ns):
    return Frame(ns, ns_to_stamp(ns), np.zeros((120, 160, 3), np.uint8), "cam", K, np.zeros(0),
                 "plumb_bob", (160, 120), "cam", None, "world")


@pytest.fixture
def extra_params():
    return []


@pytest.fixture
def node_and_client(ros, extra_params):
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros.domain, signal_handler_options=SignalHandlerOptions.NO)
    # inference_thread=False: these tests call the output path themselves
    node = RegisterNode(inference_thread=False, context=ctx, parameter_overrides=[
        Parameter("preset", value="live"), Parameter("publish_match_image", value=True),
        Parameter("min_inliers", value=20), *extra_params])
    client = rclpy.create_node("collector", context=ctx)
    got = {"pose": [], "cov": [], "diag": [], "match": []}
    for key, typ, topic in (("pose", PoseStamped, "pose"), ("cov", PoseWithCovarianceStamped,
                            "pose_with_covariance"), ("diag", DiagnosticArray, "/diagnostics"),
                            ("match", Image, "match_image")):
        client.create_subscription(typ, topic, got[key].append, 10)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(client)

    def spin_until(pred, timeout=10.0):
        return wait_for(lambda: (ex.spin_once(timeout_sec=0.02), pred())[1], timeout, 0.0)
    yield node, got, spin_until
    ex.shutdown()
    client.destroy_node()
    node.destroy_node()
    rclpy.try_shutdown(context=ctx)


def test_pose_is_camera_in_cloud_frame_with_covariance(node_and_client):
    node, got, spin_until = node_and_client
    R = make_transform(np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]), [0.3, -0.2, 1.5])
    res = _result(R)
    node._publish_pose(_frame(5_000_000_123), np.zeros((120, 160, 3), np.uint8), res, R,
                       "world")
    assert spin_until(lambda: got["pose"] and got["cov"] and got["match"])
    pose = got["pose"][0]
    assert pose.header.frame_id == "world"
    assert (pose.header.stamp.sec, pose.header.stamp.nanosec) == (5, 123)
    assert np.allclose(pose_to_matrix(pose.pose), invert_transform(R), atol=1e-9)
    C = np.reshape(got["cov"][0].pose.covariance, (6, 6))
    assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    assert np.all(np.diag(C)[:3] < 0.01), "75 inliers at 0.5 px should pin the position to cm"
    vis = image_to_numpy(got["match"][0])
    assert vis.shape == (120, 160, 3) and (vis[..., 1] == 255).sum() > 0


def test_body_convention_rotates_axes(node_and_client):
    node, got, spin_until = node_and_client
    node.set_parameters([Parameter("pose_convention", value="body")])
    T = make_transform(np.eye(3), [0, 0, 2.0])
    node._publish_pose(_frame(1), np.zeros((120, 160, 3), np.uint8), _result(T), T, "world")
    assert spin_until(lambda: got["pose"])
    T_world_from_body = pose_to_matrix(got["pose"][0].pose)
    assert np.allclose(T_world_from_body, invert_transform(T) @ T_OPTICAL_FROM_BODY, atol=1e-9)
    # body x (forward) is the optical z axis
    assert np.allclose(T_world_from_body[:3, 0], invert_transform(T)[:3, 2])


def test_rejections_only_diagnose(node_and_client):
    node, got, spin_until = node_and_client
    T0 = make_transform(np.eye(3), [0, 0, 2.0])
    node.localizer.accepted = (1_000_000_000, T0, "world")
    far = make_transform(np.eye(3), [5.0, 0, 2.0])
    reason = node.localizer.rejection(1_500_000_000, _result(far), "world")
    assert "implausible jump" in reason
    # once the reference is older than jump_timeout the same pose is accepted
    assert node.localizer.rejection(9_000_000_000, _result(far), "world") == ""
    few = _result(T0, n=22)   # 17 inliers < min_inliers 20
    assert "inliers < min_inliers" in node.localizer.rejection(1_100_000_000, few, "world")
    node._outcome(_frame(2), 1, f"rejected: {reason}", few, 0.1)
    assert spin_until(lambda: any("implausible" in d.status[0].message for d in got["diag"]))
    assert not got["pose"]


@pytest.mark.parametrize("extra_params", [[Parameter("sync_camera_info", value=False)]])
def test_latest_camera_info_mode_hands_a_converted_set_to_inference(node_and_client):
    """Subscription path without DDS: bgr8 with padding + a float64 cloud become one Frame
    (RGB view, K from the latest CameraInfo, finite points), no inference triggered here."""
    node, got, spin_until = node_and_client
    stamp = node.get_clock().now().to_msg()
    rgb = np.random.default_rng(0).integers(0, 255, (120, 160, 3), np.uint8)
    img = numpy_to_image(rgb, "bgr8", stamp, "cam", step_padding=5)
    pts = np.random.default_rng(1).normal(0, 1, (300, 3))
    pts[:7] = np.nan
    info = CameraInfo(width=160, height=120, distortion_model="plumb_bob")
    info.k = [float(v) for v in K.reshape(-1)]
    info.header.frame_id = "cam"
    node._on_info(info)       # stamp 0: with sync_camera_info false it is simply kept
    node._on_image(img)
    assert node.slot.take() is None, "a set without the cloud must not reach inference"
    node._on_cloud(numpy_to_cloud(pts, "world", stamp, dtype="f8", point_step=40))
    frame = node.slot.take()
    assert frame is not None and np.array_equal(frame.image, rgb) and np.allclose(frame.K, K)
    assert frame.cloud.shape == (293, 3) and frame.cloud_frame == "world"


@pytest.mark.parametrize("extra_params", [[Parameter("publish_caught_up", value=True)]])
def test_caught_up_images_get_late_poses_in_stamp_order(node_and_client, monkeypatch):
    """With publish_caught_up, each dropped image the flow follows after a slow registration
    is published (its own stamp, its own pose) before the newest image; without, nothing."""
    from a2si_core.localizer import REGISTERED, Outcome
    from a2si_ros.sync import LATE_POSE
    node, got, spin_until = node_and_client
    poses = {ns: make_transform(np.eye(3), [0.01 * k, 0.0, 0.0])
             for k, ns in enumerate((10**9, 10**9 + 10**8, 10**9 + 2 * 10**8))}
    followed, lost = [], {max(poses)}   # the flow cannot follow the last: catching up ends

    def catch_up(image, K_, stamp_ns):
        followed.append(stamp_ns)
        if stamp_ns in lost:
            return None
        return Outcome(REGISTERED, "registered with 75 inliers (optical flow)",
                       _result(poses[stamp_ns]), "world", 0.01, poses[stamp_ns])
    monkeypatch.setattr(node.localizer, "catch_up", catch_up)
    node._catch_up([_frame(ns) for ns in sorted(poses)] + [_frame(2 * 10**9)])
    assert followed == sorted(poses)    # oldest first, stopped where the flow failed
    assert spin_until(lambda: len(got["pose"]) >= 2)
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in got["pose"]]
    assert stamps == sorted(poses)[:2]
    for m, ns in zip(got["pose"], stamps):
        assert np.allclose(pose_to_matrix(m.pose), invert_transform(poses[ns]), atol=1e-6)
    assert spin_until(lambda: sum(s.message.startswith(LATE_POSE)
                                  for a in got["diag"] for s in a.status) == 2)
    assert node.counts["caught_up"] == 2

    node.set_parameters([Parameter("publish_caught_up", value=False)])
    poses[3 * 10**9] = np.eye(4)
    node._catch_up([_frame(3 * 10**9)])
    spin_until(lambda: False, timeout=0.5)
    assert followed[-1] == 3 * 10**9 and node.counts["caught_up"] == 3
    assert len(got["pose"]) == 2        # followed, not published
