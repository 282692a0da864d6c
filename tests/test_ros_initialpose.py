"""/initialpose as RViz's "2D Pose Estimate" sends it (issue 20, item 3): a planar
PoseWithCovarianceStamped of base_link in the map frame (z = 0, a yaw quaternion, covariance
0.25, 0.25, 0.0685). In process, real rclpy, the Registrar replaced by test_ros_inputs' spy,
so each test checks which map points the prior's crop hands to the model."""
from __future__ import annotations

import math

import numpy as np
import pytest

from _ros import ros  # noqa: F401

rclpy = pytest.importorskip("rclpy")

from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402

from a2si_ros.conversions import ns_to_stamp, numpy_to_cloud  # noqa: E402
from test_ros_inputs import WORLD, make_node  # noqa: E402, F401

RVIZ_COVARIANCE = (0.25, 0.25, (math.pi / 12) ** 2)     # x, y, yaw variances


def rviz_initialpose(x: float, y: float, yaw: float, stamp, variances=RVIZ_COVARIANCE
                     ) -> PoseWithCovarianceStamped:
    """The message RViz's InitialPoseTool publishes (frame = RViz's fixed frame)."""
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id, msg.header.stamp = WORLD, stamp
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y        # z stays 0
    msg.pose.pose.orientation.z, msg.pose.pose.orientation.w = math.sin(yaw / 2), math.cos(yaw / 2)
    cov = [0.0] * 36
    cov[0], cov[7], cov[35] = variances
    msg.pose.covariance = cov
    return msg


def wall(x: float) -> np.ndarray:
    """A z-up map: a wall at map x = ``x``, 6 m wide (y) and 4 m high (z from -1 to 3)."""
    rng = np.random.default_rng(0)
    yz = rng.uniform([-3.0, -1.0], [3.0, 3.0], (4000, 2))
    return np.column_stack([np.full(len(yz), x), yz]).astype(np.float32)


def crop_after(n, msg) -> np.ndarray | None:
    """The map points handed to the model for the next image after ``msg`` (None: none)."""
    n.calls.clear()
    n.node._on_initialpose(msg)
    n.node._process(n.frame(n.now()))
    return n.calls[0][0] if n.calls else None


def test_rviz_pose_estimate_is_read_as_base_link_and_widens_the_crop(make_node):
    n = make_node(mode="map", global_search=False)
    n.raw("map", numpy_to_cloud(wall(3.0), WORLD, ns_to_stamp(n.now())))
    stamp = ns_to_stamp(n.now())
    widened = crop_after(n, rviz_initialpose(0.0, 0.0, 0.0, stamp))
    # the camera 1 m above base_link looking along map +x sees the wall, 3 m ahead
    assert widened is not None and np.allclose(widened[:, 0], 3.0)
    exact = crop_after(n, rviz_initialpose(0.0, 0.0, 0.0, stamp, (0.0, 0.0, 0.0)))
    # RViz's covariance (0.5 m, 15 deg) widens crop_margin's frustum; an exact pose does not
    assert exact is not None and 50 <= len(exact) < len(widened)
    # turned 180 deg the camera faces away from the wall: nothing to register against
    assert crop_after(n, rviz_initialpose(0.0, 0.0, math.pi, stamp)) is None


def test_initialpose_frame_camera_keeps_the_optical_reading(make_node):
    n = make_node(mode="map", global_search=False, initialpose_frame="camera")
    n.raw("map", numpy_to_cloud(wall(3.0), WORLD, ns_to_stamp(n.now())))
    # read as the optical frame, RViz's pose is a camera on the floor looking straight up
    assert crop_after(n, rviz_initialpose(0.0, 0.0, 0.0, ns_to_stamp(n.now()))) is None


def test_extrinsic_and_height_parameters_move_the_camera(make_node):
    # camera 2.5 m ahead of base_link, no lift: the wall 3 m ahead is 0.5 m in front of it
    n = make_node(mode="map", global_search=False, camera_height=0.0,
                  base_from_camera_xyz_rpy=[2.5, 0.0, 1.0, -math.pi / 2, 0.0, -math.pi / 2],
                  crop_depth_max=1.0)
    n.raw("map", numpy_to_cloud(wall(3.0), WORLD, ns_to_stamp(n.now())))
    crop = crop_after(n, rviz_initialpose(0.0, 0.0, 0.0, ns_to_stamp(n.now())))
    assert crop is not None and np.allclose(crop[:, 0], 3.0)


@pytest.mark.parametrize("bad", [[0.0] * 5, [0.0, 0.0, 0.0, 0.0, 0.0, math.inf]])
def test_a_malformed_extrinsic_is_refused_at_start_up(ros, bad):  # noqa: F811
    from rclpy.context import Context
    from rclpy.exceptions import InvalidParameterValueException
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    from a2si_ros.register_node import RegisterNode
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros.domain, signal_handler_options=SignalHandlerOptions.NO)
    try:
        with pytest.raises(InvalidParameterValueException, match="6 finite numbers"):
            RegisterNode(context=ctx, parameter_overrides=[
                Parameter("preset", value="live"),
                Parameter("base_from_camera_xyz_rpy", value=bad)])
    finally:
        rclpy.try_shutdown(context=ctx)
