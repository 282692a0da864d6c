"""TF and base_link output (issue 20, items 1-3).

ROS-free: the latest-only transform tree (chains, static vs dynamic, what is missing, age)
and the base pose / covariance composition (checked against finite differences). In process
with real rclpy and DDS (a client publishes /tf_static and /tf, collects /tf and the poses):
map -> odom given odom -> base_link, map -> base_link, the base_link pose = the camera pose
composed with the extrinsic from /tf_static or from the parameters, a missing transform is a
diagnostic and nothing is broadcast, and /initialpose goes through the TF extrinsic.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from _ros import ros, wait_for  # noqa: F401
from a2si_core.base_pose import base_pose, map_from_odom
from a2si_core.geometry import invert_transform, make_transform
from a2si_core.tf_tree import TransformMissing, TransformTree


def _T(rotvec, t) -> np.ndarray:
    return make_transform(Rotation.from_rotvec(rotvec).as_matrix(), t)


# ----------------------------------------------------------------------------- ROS-free

def test_tree_chains_through_the_common_ancestor():
    tree = TransformTree()
    A = _T([0, 0, 0.3], [1.0, 2.0, 0.0])                   # map <- odom
    B = _T([0, 0, -0.1], [0.5, 0.0, 0.0])                  # odom <- base_link
    C = _T([-1.2, 0.1, -1.5], [0.2, 0.0, 1.1])             # base_link <- camera
    tree.set("map", "odom", A, 10, static=False)
    tree.set("odom", "base_link", B, 20, static=False)
    tree.set("base_link", "cam", C, 0, static=True)
    T, oldest = tree.lookup("map", "cam")
    assert np.allclose(T, A @ B @ C) and oldest == 10
    assert np.allclose(tree.lookup("cam", "odom")[0], invert_transform(B @ C))
    assert np.allclose(tree.lookup("base_link", "cam")[0], C)
    assert tree.lookup("base_link", "cam")[1] == -1       # static only
    with pytest.raises(TransformMissing, match="'elsewhere'"):
        tree.lookup("map", "elsewhere")
    # fragment mode's prior: the linked transform, or None (unlinked, unnamed or one frame)
    assert np.allclose(tree.camera_from_cloud("cam", "odom"), invert_transform(B @ C))
    assert tree.camera_from_cloud("cam", "elsewhere") is None
    assert tree.camera_from_cloud("", "odom") is None and tree.camera_from_cloud("cam", "cam") is None
    assert tree.camera_from_cloud("cam", "odom", stamp_ns=10**9, max_age_ns=10) is None  # stale


def test_static_transforms_stay_and_old_dynamic_ones_are_refused():
    tree = TransformTree()
    tree.set("base_link", "cam", np.eye(4), 0, static=True)
    tree.set("base_link", "cam", _T([0, 0, 1], [9, 9, 9]), 50, static=False)
    assert np.allclose(tree.lookup("base_link", "cam")[0], np.eye(4))
    tree.set("odom", "base_link", _T([0, 0, 0], [1, 0, 0]), 2_000_000_000, static=False)
    tree.set("odom", "base_link", _T([0, 0, 0], [5, 0, 0]), 1_000_000_000, static=False)  # older
    assert tree.lookup("odom", "base_link")[0][0, 3] == 1.0
    with pytest.raises(TransformMissing, match="s old"):
        tree.lookup("odom", "base_link", stamp_ns=4_000_000_000, max_age_ns=1_000_000_000)
    with pytest.raises(ValueError):
        tree.set("a", "b", np.full((4, 4), np.nan), 0, static=True)


def test_base_pose_and_covariance_follow_the_lever_arm():
    T_map_from_cam = _T([0.2, -0.4, 1.0], [1.0, -2.0, 1.5])
    T_base_from_cam = _T([-math.pi / 2, 0, -math.pi / 2], [0.3, 0.1, 1.2])
    rng = np.random.default_rng(0)
    A = rng.normal(size=(6, 6))
    C = A @ A.T * 1e-3
    T_base, C_base = base_pose(T_map_from_cam, C, T_base_from_cam)
    assert np.allclose(T_base, T_map_from_cam @ invert_transform(T_base_from_cam))
    # finite differences: perturb the camera as R = Exp(w) R0, t = t0 + dt (frame axes) and
    # read the base's (dt, w) the same way; C_base must be J C J^T with that J
    J = np.zeros((6, 6))
    eps = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        P = T_map_from_cam.copy()
        P[:3, 3] += d[:3]
        P[:3, :3] = Rotation.from_rotvec(d[3:]).as_matrix() @ P[:3, :3]
        B = P @ invert_transform(T_base_from_cam)
        J[:3, k] = (B[:3, 3] - T_base[:3, 3]) / eps
        J[3:, k] = Rotation.from_matrix(B[:3, :3] @ T_base[:3, :3].T).as_rotvec() / eps
    assert np.allclose(C_base, J @ C @ J.T, atol=1e-9)
    assert not np.allclose(C_base, C)                        # the lever arm matters
    T_odom_from_base = _T([0, 0, 0.5], [2.0, 1.0, 0.0])
    assert np.allclose(map_from_odom(T_base, T_odom_from_base) @ T_odom_from_base, T_base)


# ----------------------------------------------------------------------------- in process

rclpy = pytest.importorskip("rclpy")
tf2_msgs = pytest.importorskip("tf2_msgs.msg", reason="tf2_msgs is built by ./run setup")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from a2si_core import frames, localization  # noqa: E402
from a2si_ros.conversions import ns_to_stamp, pose_to_matrix, stamp_to_ns  # noqa: E402
from a2si_ros.register_node import RegisterNode  # noqa: E402
from a2si_ros.tf import TF_QOS, TF_STATIC_QOS, matrix_to_transform, transform_to_matrix  # noqa: E402
from test_ros_publish import K, _frame, _result  # noqa: E402

TFMessage = tf2_msgs.TFMessage
T_CAM_FROM_WORLD = _T([0.1, 0.3, -0.2], [0.3, -0.2, 1.5])          # the registration result
T_BASE_FROM_CAM = _T([-math.pi / 2, 0, -math.pi / 2], [0.25, -0.05, 1.3])
T_ODOM_FROM_BASE = _T([0, 0, 0.4], [3.0, -1.0, 0.0])
STAMP_NS = 1_700_000_000_123_456_789


@pytest.fixture
def tf_node(ros):
    """make(**params) -> (node, got, spin_until, client); a client that publishes TF and
    collects /tf, the poses and /diagnostics; node and client spun by one executor."""
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    made = []

    def make(**params):
        ctx = Context()
        rclpy.init(context=ctx, domain_id=ros.domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        node = RegisterNode(context=ctx, parameter_overrides=[
            Parameter("preset", value="live"), Parameter("min_inliers", value=20),
            Parameter("max_image_age", value=0.0)]
            + [Parameter(k, value=v) for k, v in params.items()])
        client = rclpy.create_node("tf_client", context=ctx)
        got = {"tf": [], "pose": [], "cov": [], "diag": []}
        client.create_subscription(TFMessage, "/tf", got["tf"].append, TF_QOS)
        client.create_subscription(PoseStamped, "pose", got["pose"].append, 10)
        client.create_subscription(PoseWithCovarianceStamped, "pose_with_covariance",
                                   got["cov"].append, 10)
        client.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, 10)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ex.add_node(client)
        made.append((ctx, ex, node, client))

        def spin_until(pred, timeout=10.0):
            return wait_for(lambda: (ex.spin_once(timeout_sec=0.02), pred())[1], timeout, 0.0)
        return node, got, spin_until, client
    yield make
    for ctx, ex, node, client in made:
        ex.shutdown()
        client.destroy_node()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _publish_tf(client, spin_until, node, static: list, dynamic: list) -> None:
    """Publish (parent, child, T, stamp_ns) transforms and spin until the node has them."""
    if static:
        pub = client.create_publisher(TFMessage, "/tf_static", TF_STATIC_QOS)
        pub.publish(TFMessage(transforms=[matrix_to_transform(T, a, b, ns_to_stamp(s))
                                          for a, b, T, s in static]))
    if dynamic:
        pub = client.create_publisher(TFMessage, "/tf", TF_QOS)
        msg = TFMessage(transforms=[matrix_to_transform(T, a, b, ns_to_stamp(s))
                                    for a, b, T, s in dynamic])
        want = {b for _, b, _, _ in dynamic}
        assert spin_until(lambda: (pub.publish(msg), want <= node.tf_tree.frames())[1])
    want = {b for _, b, _, _ in static + dynamic}
    assert spin_until(lambda: want <= node.tf_tree.frames()), node.tf_tree.frames()


def _accept(node, spin_until, frame_id="cam"):
    """Publish the registration of T_CAM_FROM_WORLD once the client matched the outputs (a
    message sent before discovery completes is lost)."""
    pubs = [node.pub_pose, node.pub_cov] + ([node.pub_tf] if node.pub_tf is not None else [])
    assert spin_until(lambda: all(pub.get_subscription_count() for pub in pubs))
    frame = _frame(STAMP_NS)
    frame.image_frame = frame.info_frame = frame_id
    node._publish_pose(frame, np.zeros((120, 160, 3), np.uint8), _result(T_CAM_FROM_WORLD),
                       T_CAM_FROM_WORLD, "world")


def _broadcast(got, child):
    return [tr for m in got["tf"] for tr in m.transforms if tr.child_frame_id == child]


def test_map_to_odom_given_odom_to_base_link(tf_node):
    node, got, spin_until, client = tf_node(publish_tf=True, map_frame="world",
                                            camera_extrinsic="tf", pose_of="base")
    _publish_tf(client, spin_until, node, [("base_link", "cam", T_BASE_FROM_CAM, 0)],
                [("odom", "base_link", T_ODOM_FROM_BASE, STAMP_NS - 10**8)])
    _accept(node, spin_until)
    assert spin_until(lambda: _broadcast(got, "odom") and got["pose"] and got["cov"])
    (tr,) = _broadcast(got, "odom")
    assert tr.header.frame_id == "world" and stamp_to_ns(tr.header.stamp) == STAMP_NS
    T_map_from_base = invert_transform(T_CAM_FROM_WORLD) @ invert_transform(T_BASE_FROM_CAM)
    assert np.allclose(transform_to_matrix(tr) @ T_ODOM_FROM_BASE, T_map_from_base, atol=1e-9)
    # the base_link pose: the camera pose composed with the extrinsic, covariance carried
    pose = got["pose"][0]
    assert pose.header.frame_id == "world"
    assert np.allclose(pose_to_matrix(pose.pose), T_map_from_base, atol=1e-9)
    res = _result(T_CAM_FROM_WORLD)
    inl = np.asarray(res.inliers, bool)
    C_cam = localization.pnp_pose_covariance(res.T_cam_from_cloud, K, res.pixels[inl],
                                             res.points[inl], 1.0)
    _, C_base = base_pose(invert_transform(T_CAM_FROM_WORLD), C_cam, T_BASE_FROM_CAM)
    C = np.reshape(got["cov"][0].pose.covariance, (6, 6))
    assert np.allclose(C, C_base, rtol=1e-6, atol=1e-12) and not np.allclose(C, C_cam)


def test_map_to_base_link_without_odom_and_through_a_static_map_frame(tf_node):
    # the pose is computed in 'world' (the cloud's frame), which /tf_static puts in 'map'
    T_map_from_world = _T([0, 0, 0.7], [10.0, 5.0, 0.0])
    node, got, spin_until, client = tf_node(publish_tf=True, odom_frame="",
                                            camera_extrinsic="tf")
    _publish_tf(client, spin_until, node, [("base_link", "cam", T_BASE_FROM_CAM, 0),
                                           ("map", "world", T_map_from_world, 0)], [])
    _accept(node, spin_until)
    assert spin_until(lambda: _broadcast(got, "base_link") and got["pose"])
    (tr,) = _broadcast(got, "base_link")
    assert tr.header.frame_id == "map"
    expected = T_map_from_world @ invert_transform(T_CAM_FROM_WORLD) @ invert_transform(
        T_BASE_FROM_CAM)
    assert np.allclose(transform_to_matrix(tr), expected, atol=1e-9)
    # pose_of: camera (default) still publishes the camera's pose, in the cloud's frame
    assert np.allclose(pose_to_matrix(got["pose"][0].pose), invert_transform(T_CAM_FROM_WORLD),
                       atol=1e-9)


def test_missing_odom_is_a_diagnostic_and_nothing_is_broadcast(tf_node):
    node, got, spin_until, client = tf_node(publish_tf=True, map_frame="world",
                                            camera_extrinsic="tf")
    _publish_tf(client, spin_until, node, [("base_link", "cam", T_BASE_FROM_CAM, 0)], [])
    _accept(node, spin_until)
    assert spin_until(lambda: got["pose"])               # the pose is still published
    node._periodic_diagnostics()
    assert spin_until(lambda: any("odom" in kv.value for d in got["diag"]
                                  for kv in d.status[0].values if kv.key == "tf"))
    assert not got["tf"] and node.counts["tf_missing"] == 1
    # the image's frame has no extrinsic on TF: no base pose, a diagnostic, no crash
    got["pose"].clear()
    _accept(node, spin_until, frame_id="other_cam")
    assert node.counts["tf_missing"] == 2 and "other_cam" in node.tf_problem
    assert not got["tf"]


def test_base_pose_from_the_extrinsic_parameters(tf_node):
    xyz_rpy = [0.4, 0.0, 0.2, -math.pi / 2, 0.0, -math.pi / 2]
    node, got, spin_until, _ = tf_node(camera_extrinsic="parameter", pose_of="base",
                                       base_from_camera_xyz_rpy=xyz_rpy, camera_height=0.8)
    _accept(node, spin_until)
    assert spin_until(lambda: got["pose"])
    expected = invert_transform(T_CAM_FROM_WORLD) @ invert_transform(
        frames.base_from_camera(xyz_rpy, 0.8))
    assert np.allclose(pose_to_matrix(got["pose"][0].pose), expected, atol=1e-9)
    assert expected[2, 3] != pytest.approx(invert_transform(T_CAM_FROM_WORLD)[2, 3])


def test_initialpose_goes_through_the_tf_extrinsic(make_node):
    """RViz's base_link pose at the origin facing +x; /tf_static puts the camera 2.5 m ahead of
    base_link at 1 m: with crop_depth_max 1 m only the wall 3 m ahead is in its crop. The
    extrinsic parameters (default: the camera at base_link + 1 m) would see nothing."""
    from test_ros_initialpose import crop_after, rviz_initialpose, wall
    from a2si_ros.conversions import numpy_to_cloud
    n = make_node(mode="map", global_search=False, camera_extrinsic="tf",
                  camera_frame_id="cam", crop_depth_max=1.0)
    T = frames.xyz_rpy_to_matrix([2.5, 0.0, 1.0, -math.pi / 2, 0.0, -math.pi / 2])
    msg = TFMessage(transforms=[matrix_to_transform(T, "base_link", "cam", ns_to_stamp(0))])
    n.node._on_tf(msg, True)
    n.raw("map", numpy_to_cloud(wall(3.0), "world", ns_to_stamp(n.now())))
    crop = crop_after(n, rviz_initialpose(0.0, 0.0, 0.0, ns_to_stamp(n.now())))
    assert crop is not None and np.allclose(crop[:, 0], 3.0)
    # camera_extrinsic tf without the transform: the initialpose is refused, with the reason
    m = make_node(mode="map", global_search=False, camera_extrinsic="tf", camera_frame_id="cam")
    m.raw("map", numpy_to_cloud(wall(3.0), "world", ns_to_stamp(m.now())))
    assert crop_after(m, rviz_initialpose(0.0, 0.0, 0.0, ns_to_stamp(m.now()))) is None
    assert m.node.localizer.prior is None and m.node.bad_inputs.get("prior") == 1


def test_fragment_mode_registers_in_the_camera_frame_when_tf_links_the_cloud(make_node):
    """A cloud in a frame TF links to the camera's (a z-up sensor frame on the robot, through
    /tf_static) reaches the registrar with T_camera_from_cloud as its prior, so the model works
    in the camera's frame; without that link there is no prior (the cloud's own frame)."""
    n = make_node()
    priors = []

    def spy(image, K, points, colors=None, prior=None, **_):
        priors.append(prior)
        return SimpleNamespace(registered=False, reason="spy", num_inliers=0, inlier_ratio=0.0,
                               timings_ms={}, pnp_iterations=0, pnp_seeding="spy")
    n.node.registrar.register = spy
    n.node._process(n.frame(n.now()))
    assert priors == [None]                          # "world" and "cam" are not linked
    T_cam_from_world = frames.xyz_rpy_to_matrix([0.1, 0.0, 0.2, -math.pi / 2, 0.0, -math.pi / 2])
    msg = TFMessage(transforms=[matrix_to_transform(T_cam_from_world, "cam", "world",
                                                    ns_to_stamp(0))])
    n.node._on_tf(msg, True)
    n.node._process(n.frame(n.now()))
    np.testing.assert_allclose(priors[1], T_cam_from_world, atol=1e-9)


from test_ros_inputs import make_node  # noqa: E402, F401  (fixture)


# ----------------------------------------------------------------------------- bag replay

from _bags import ros_env, tiny_bag  # noqa: E402, F401  (fixtures)


def test_replay_publishes_the_bags_tf_static_latched(ros_env, tiny_bag):  # noqa: F811
    """issue 20, item 6: the converted bag's /tf_static (map -> each fragment, camera_link ->
    optical) is replayed, latched: a listener that starts after the replay still gets it, and
    its transforms are the bag's."""
    import threading

    from rclpy.executors import SingleThreadedExecutor

    from bags.replay import Replayer, read_static_transforms
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node("replay_tf_test", context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        spin = threading.Thread(target=ex.spin, daemon=True)
        spin.start()
        rep = Replayer(node, tiny_bag, rate=20.0, clock=False)
        assert "/tf_static" in rep.publishers and not rep.skipped
        rep.run()
        got: list = []
        late = rclpy.create_node("late_listener", context=ctx)   # after the replay ended
        late.create_subscription(TFMessage, "/tf_static", got.append, TF_STATIC_QOS)
        ex.add_node(late)
        assert wait_for(lambda: got, 10.0), "the replayed /tf_static was not latched"
        ex.shutdown(timeout_sec=1.0)
    finally:
        rclpy.try_shutdown(context=ctx)
    received = {(tr.header.frame_id, tr.child_frame_id): transform_to_matrix(tr)
                for m in got for tr in m.transforms}
    expected = read_static_transforms(tiny_bag)
    assert set(received) == set(expected) and len(expected) >= 3    # fragments + camera
    assert any(parent == "camera_link" for parent, _ in expected)
    for key, T in expected.items():
        assert np.allclose(received[key], T, atol=1e-9), key
