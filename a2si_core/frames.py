"""a2si_core.frames: robot frames for priors (no ROS): a planar base_link pose, as RViz's
"2D Pose Estimate" sends it, turned into the camera prior the map crop needs.

RViz publishes ``geometry_msgs/PoseWithCovarianceStamped`` of base_link in the map frame:
z = 0, a yaw-only quaternion, covariance diag (0.25, 0.25, 0, 0, 0, 0.0685) by default. The
camera prior is ``T_map_from_base @ T_base_from_camera`` through the camera->base extrinsic,
and the covariance's x, y, yaw variances widen the crop so the true view stays inside it.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from a2si_core.geometry import invert_transform

# URDF roll, pitch, yaw of the OpenCV optical frame (z forward, x right, y down) in a REP-103
# body frame (x forward, y left, z up): the camera looking along base +x, upright.
OPTICAL_RPY = (-math.pi / 2, 0.0, -math.pi / 2)
# Sigmas of the pose error the crop margin covers (2 sigma: ~95 % of a Gaussian prior).
MARGIN_SIGMAS = 2.0
# The crop_margin parameter's upper bound: past it the frustum is already wider than any
# view it could be meant to contain, and an "unknown" covariance (1e6) must not overflow.
MAX_MARGIN = 5.0


def xyz_rpy_to_matrix(xyz_rpy) -> np.ndarray:
    """[x, y, z, roll, pitch, yaw] (m, rad; URDF / static_transform_publisher order:
    R = Rz(yaw) Ry(pitch) Rx(roll)) -> 4x4 transform."""
    v = np.asarray(xyz_rpy, dtype=np.float64).reshape(-1)
    if v.shape != (6,) or not np.isfinite(v).all():
        raise ValueError(f"need 6 finite numbers x, y, z, roll, pitch, yaw; got {list(v)}")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", v[3:]).as_matrix()   # extrinsic xyz = Rz Ry Rx
    T[:3, 3] = v[:3]
    return T


def base_from_camera(xyz_rpy, camera_height: float) -> np.ndarray:
    """T_base_from_camera (the camera optical frame in base_link): ``xyz_rpy`` lifted by
    ``camera_height`` along base z. Kept apart because the height is what a user without a
    URDF knows; with a measured extrinsic, put its z in ``xyz_rpy`` and the height at 0."""
    if not math.isfinite(camera_height):
        raise ValueError(f"camera_height must be finite, got {camera_height}")
    T = xyz_rpy_to_matrix(xyz_rpy)
    T[2, 3] += camera_height
    return T


@dataclass(frozen=True)
class PlanarUncertainty:
    """Standard deviations of a planar pose: position in the plane (m, the larger axis of
    the x-y covariance ellipse) and yaw (rad)."""
    sigma_xy: float
    sigma_yaw: float


def planar_uncertainty(covariance) -> PlanarUncertainty:
    """From a geometry_msgs/PoseWithCovariance covariance (36 row-major values over x, y, z,
    rotation about X, Y, Z): the x-y block's largest eigenvalue and the yaw variance (index 35).
    """
    c = np.asarray(covariance, dtype=np.float64).reshape(-1)
    if c.shape != (36,) or not np.isfinite(c).all():
        raise ValueError("covariance must be 36 finite numbers (6x6 row-major)")
    c = c.reshape(6, 6)
    xy = 0.5 * (c[:2, :2] + c[:2, :2].T)
    var_xy = float(np.linalg.eigvalsh(xy).max())
    var_yaw = float(c[5, 5])
    if var_xy < 0 or var_yaw < 0:
        raise ValueError(f"covariance has a negative x-y or yaw variance ({var_xy}, {var_yaw})")
    return PlanarUncertainty(math.sqrt(var_xy), math.sqrt(var_yaw))


def camera_prior_from_base_pose(T_map_from_base: np.ndarray,
                                T_base_from_camera: np.ndarray) -> np.ndarray:
    """T_cam_from_map (what the crop and the tracker take) of a camera mounted at
    ``T_base_from_camera`` on a base at ``T_map_from_base``."""
    return invert_transform(np.asarray(T_map_from_base, np.float64)
                            @ np.asarray(T_base_from_camera, np.float64))


def prior_crop_margin(uncertainty: PlanarUncertainty, T_base_from_camera: np.ndarray,
                      fx: float, width: int, depth: float, base_margin: float) -> float:
    """Frustum margin (fraction of the image width per side, as ``crop_margin``) that keeps
    a view within ``MARGIN_SIGMAS`` of the prior inside the crop, never below ``base_margin``.

    A yaw error d shifts the image sideways by fx * tan(d) pixels; a sideways position error
    s by fx * s / depth at ``depth`` (the crop's mid-depth is a fair single figure). A yaw
    error also swings a camera mounted off the base's z axis by d * offset, added to s.
    """
    if not (fx > 0 and width > 0 and depth > 0):
        raise ValueError(f"need fx, width, depth > 0, got {fx}, {width}, {depth}")
    offset = float(np.hypot(*np.asarray(T_base_from_camera, np.float64)[:2, 3]))
    yaw = min(MARGIN_SIGMAS * uncertainty.sigma_yaw, math.pi / 2 - 1e-3)   # tan's pole
    sideways = MARGIN_SIGMAS * (uncertainty.sigma_xy + uncertainty.sigma_yaw * offset)
    pixels = fx * math.tan(yaw) + fx * sideways / depth
    return float(min(MAX_MARGIN, max(base_margin, pixels / width)))


def prior_jump_slack(uncertainty: PlanarUncertainty, T_base_from_camera: np.ndarray
                     ) -> tuple[float, float]:
    """(m, deg) an /initialpose's covariance widens the jump limits by around it
    (``prior_gate``): the camera's reach at ``MARGIN_SIGMAS``, as ``prior_crop_margin``
    takes it (a yaw error also swings a camera mounted off the base's z axis)."""
    offset = float(np.hypot(*np.asarray(T_base_from_camera, np.float64)[:2, 3]))
    return (MARGIN_SIGMAS * (uncertainty.sigma_xy + uncertainty.sigma_yaw * offset),
            math.degrees(MARGIN_SIGMAS * uncertainty.sigma_yaw))
