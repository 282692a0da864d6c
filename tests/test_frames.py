"""a2si_core.frames (no ROS): RViz's planar base_link pose -> the camera prior and its crop
margin. The message-level and node-level checks are in test_ros_initialpose.py."""
import math

import numpy as np
import pytest

from a2si_core import frames
from a2si_core.geometry import invert_transform, make_transform

# RViz's "2D Pose Estimate" default covariance: x, y std 0.5 m, yaw std pi/12 rad.
RVIZ_COVARIANCE = np.zeros(36)
RVIZ_COVARIANCE[[0, 7, 35]] = 0.25, 0.25, (math.pi / 12) ** 2
K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])
DEFAULT_EXTRINSIC = [0.0, 0.0, 0.0, *frames.OPTICAL_RPY]


def planar_base(x: float, y: float, yaw: float) -> np.ndarray:
    """T_map_from_base as RViz sends it: z = 0, rotation about z only."""
    c, s = math.cos(yaw), math.sin(yaw)
    return make_transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), [x, y, 0.0])


def test_default_extrinsic_is_the_optical_frame_looking_along_base_x():
    T = frames.base_from_camera(DEFAULT_EXTRINSIC, 1.0)
    # optical z (forward) = base +x, optical x (right) = base -y, optical y (down) = base -z
    np.testing.assert_allclose(T[:3, :3], [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 1.0])


def test_xyz_rpy_follows_the_urdf_order():
    # yaw pi/2 turns x into y; with roll first (fixed axes), roll pi/2 then yaw pi/2 sends z to x
    T = frames.xyz_rpy_to_matrix([1.0, 2.0, 3.0, 0.0, 0.0, math.pi / 2])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])
    T = frames.xyz_rpy_to_matrix([0, 0, 0, math.pi / 2, 0.0, math.pi / 2])
    np.testing.assert_allclose(T[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-12)


def test_rviz_base_pose_gives_a_camera_at_height_looking_along_the_yaw():
    yaw = math.radians(30)
    T_cam_from_map = frames.camera_prior_from_base_pose(
        planar_base(2.0, -1.0, yaw), frames.base_from_camera(DEFAULT_EXTRINSIC, 1.2))
    T_map_from_cam = invert_transform(T_cam_from_map)
    np.testing.assert_allclose(T_map_from_cam[:3, 3], [2.0, -1.0, 1.2], atol=1e-12)
    forward, down = T_map_from_cam[:3, 2], T_map_from_cam[:3, 1]
    np.testing.assert_allclose(forward, [math.cos(yaw), math.sin(yaw), 0.0], atol=1e-12)
    np.testing.assert_allclose(down, [0.0, 0.0, -1.0], atol=1e-12)
    # a point 3 m ahead of the base at the camera's height lands on the principal point
    ahead = np.array([2.0 + 3 * math.cos(yaw), -1.0 + 3 * math.sin(yaw), 1.2, 1.0])
    p = K @ (T_cam_from_map @ ahead)[:3]
    np.testing.assert_allclose(p[:2] / p[2], K[:2, 2], atol=1e-9)


def test_extrinsic_offset_is_applied_in_the_base_frame():
    # a camera 0.3 m ahead of and 0.1 m left of base_link, 0.5 m up, base turned 90 deg
    T_bc = frames.base_from_camera([0.3, 0.1, 0.5, *frames.OPTICAL_RPY], 0.0)
    T_map_from_cam = invert_transform(
        frames.camera_prior_from_base_pose(planar_base(1.0, 1.0, math.pi / 2), T_bc))
    np.testing.assert_allclose(T_map_from_cam[:3, 3], [0.9, 1.3, 0.5], atol=1e-12)


def test_rviz_covariance_reads_as_planar_sigmas():
    u = frames.planar_uncertainty(RVIZ_COVARIANCE)
    assert u.sigma_xy == pytest.approx(0.5) and u.sigma_yaw == pytest.approx(math.pi / 12)
    skew = RVIZ_COVARIANCE.copy()
    skew[[1, 6]] = 0.2                       # correlated x-y: the ellipse's long axis counts
    assert frames.planar_uncertainty(skew).sigma_xy == pytest.approx(math.sqrt(0.45))


def test_crop_margin_covers_two_sigma_of_the_rviz_prior():
    T_bc = frames.base_from_camera(DEFAULT_EXTRINSIC, 1.0)
    u = frames.planar_uncertainty(RVIZ_COVARIANCE)
    margin = frames.prior_crop_margin(u, T_bc, K[0, 0], 640, 3.0, 0.25)
    expected = (525 * math.tan(2 * math.pi / 12) + 525 * 2 * 0.5 / 3.0) / 640
    assert margin == pytest.approx(expected) and margin > 0.25
    # an exact prior keeps crop_margin; an "unknown" one stops at the parameter's bound
    assert frames.prior_crop_margin(frames.PlanarUncertainty(0.0, 0.0), T_bc, 525, 640, 3.0,
                                    0.25) == 0.25
    huge = frames.planar_uncertainty(np.eye(6).reshape(-1) * 1e6)
    assert frames.prior_crop_margin(huge, T_bc, 525, 640, 3.0, 0.25) == frames.MAX_MARGIN


def test_a_yaw_error_moves_a_camera_mounted_off_axis_sideways():
    near = frames.base_from_camera(DEFAULT_EXTRINSIC, 1.0)
    far = frames.base_from_camera([2.0, 0.0, 0.0, *frames.OPTICAL_RPY], 1.0)
    u = frames.PlanarUncertainty(0.0, 0.05)
    assert (frames.prior_crop_margin(u, far, 525, 640, 3.0, 0.0)
            > frames.prior_crop_margin(u, near, 525, 640, 3.0, 0.0))


@pytest.mark.parametrize("bad", [[0.0] * 5, [0.0, 0.0, 0.0, 0.0, 0.0, math.nan]])
def test_bad_extrinsics_are_refused(bad):
    with pytest.raises(ValueError, match="6 finite numbers"):
        frames.xyz_rpy_to_matrix(bad)


def test_bad_covariances_are_refused():
    with pytest.raises(ValueError, match="36 finite"):
        frames.planar_uncertainty(np.zeros(35))
    negative = RVIZ_COVARIANCE.copy()
    negative[35] = -1.0
    with pytest.raises(ValueError, match="negative"):
        frames.planar_uncertainty(negative)
