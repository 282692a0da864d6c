"""a2si_core.base_pose: the robot base's pose (and its covariance) from the camera's, and the
map -> odom correction (REP-105), without ROS.

The node estimates ``T_map_from_cam``; with the camera mounted at ``T_base_from_cam`` the base
is at ``T_map_from_base = T_map_from_cam @ inv(T_base_from_cam)``. The covariance convention is
the node's (docs/ros.md): 6x6 over (x, y, z, rotation about the frame's X, Y, Z) with the pose
perturbed in the frame's axes, ``R = Exp(w) R0``, ``t = t0 + dt``. The same ``w`` turns the
base, and turns the base's origin about the camera's by ``w x a`` (``a``: camera origin ->
base origin in the frame's axes), so ``dt_base = dt - [a]x w`` and
``C_base = J C J^T`` with ``J = [[I, -[a]x], [0, I]]``.
"""
from __future__ import annotations

import numpy as np

from a2si_core.geometry import invert_transform


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def base_pose(T_frame_from_cam: np.ndarray, covariance: np.ndarray,
              T_base_from_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T_frame_from_base, its 6x6 covariance) of the base carrying the camera at
    ``T_base_from_cam``, from the camera pose ``T_frame_from_cam`` and its covariance."""
    T_frame_from_cam = np.asarray(T_frame_from_cam, np.float64)
    C = np.asarray(covariance, np.float64).reshape(6, 6)
    T_frame_from_base = T_frame_from_cam @ invert_transform(np.asarray(T_base_from_cam,
                                                                       np.float64))
    lever = T_frame_from_base[:3, 3] - T_frame_from_cam[:3, 3]
    J = np.eye(6)
    J[:3, 3:] = -_skew(lever)
    C_base = J @ C @ J.T
    return T_frame_from_base, 0.5 * (C_base + C_base.T)


def map_from_odom(T_map_from_base: np.ndarray, T_odom_from_base: np.ndarray) -> np.ndarray:
    """The map -> odom transform a localization node broadcasts (REP-105): the base's map pose
    with the odometry's own estimate of it taken out, so map -> odom -> base_link chains to it."""
    return np.asarray(T_map_from_base, np.float64) @ invert_transform(
        np.asarray(T_odom_from_base, np.float64))
