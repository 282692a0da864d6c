"""The motion model of map-mode tracking: a constant body-frame twist over the accepted poses,
with the SE(3) exponential and logarithm it needs, ROS-free.

The camera pose in the map ``P(t) = T_map_from_cam(t)`` is assumed to move with a
constant body-frame twist ``xi`` (a screw motion: constant angular velocity and constant
velocity in the camera's own axes, the way a hand-held or robot-mounted camera moves over a
fraction of a second). From the last two accepted poses at ``t0 < t1``:
``xi = log(P(t0)^-1 P(t1)) / (t1 - t0)`` and ``P(t) = P(t1) exp((t - t1) xi)``, with the SE(3)
exponential and logarithm in closed form (rotations through scipy's ``Rotation``). Any
constant-twist trajectory, whatever the time gaps, is predicted exactly. Poses are
``T_cam_from_map`` (docs/ARCHITECTURE.md); stamps are seconds.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from a2si_core.geometry import invert_transform

# Velocity is only estimated from two poses at most this far apart (s) by default
# (``TrackingConfig.max_velocity_gap_s``, which the tracker passes).
DEFAULT_MAX_VELOCITY_GAP_S = 1.0

# Below this rotation angle (rad) the SE(3) coefficients use their Taylor series: the closed
# forms divide 0 by 0 at theta = 0 and lose digits well before (1 - cos(theta) at 1e-4 rad).
_SMALL_ANGLE = 1e-3


# ---------------------------------------------------------------------------- SE(3) maths
def _hat(w: np.ndarray) -> np.ndarray:
    """(3,) -> (3,3) skew-symmetric matrix, ``hat(w) @ v = w x v``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _left_jacobian(w: np.ndarray) -> np.ndarray:
    """(3,) rotation vector -> (3,3) V with ``exp([w, u]) = (Exp(w), V u)``."""
    theta = float(np.linalg.norm(w))
    W = _hat(w)
    if theta < _SMALL_ANGLE:
        a, b = 0.5 - theta ** 2 / 24.0, 1.0 / 6.0 - theta ** 2 / 120.0
    else:
        a = (1.0 - math.cos(theta)) / theta ** 2
        b = (theta - math.sin(theta)) / theta ** 3
    return np.eye(3) + a * W + b * (W @ W)


def se3_log(T: np.ndarray) -> np.ndarray:
    """(4,4) rigid transform -> (6,) twist ``[w, u]`` (rotation vector, then translation part),
    so that ``se3_exp(se3_log(T)) == T``. Rotations of exactly pi have two logarithms; scipy
    picks one."""
    w = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    return np.concatenate([w, np.linalg.solve(_left_jacobian(w), T[:3, 3])])


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(6,) twist ``[w, u]`` -> (4,4) rigid transform."""
    xi = np.asarray(xi, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(xi[:3]).as_matrix()
    T[:3, 3] = _left_jacobian(xi[:3]) @ xi[3:]
    return T


def check_pose(T: np.ndarray) -> np.ndarray:
    """``T`` as a float64 (4,4) array; ValueError unless it is a finite (4,4) transform."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"pose must be a finite (4,4) transform, got shape {T.shape}")
    return T


# ------------------------------------------------------------------------ motion model
class ConstantVelocityModel:
    """Constant body-frame twist over the last two accepted poses (see the module docstring)."""

    def __init__(self, max_velocity_gap_s: float = DEFAULT_MAX_VELOCITY_GAP_S):
        if not max_velocity_gap_s > 0:
            raise ValueError(f"max_velocity_gap_s must be > 0, got {max_velocity_gap_s}")
        self.max_velocity_gap_s = max_velocity_gap_s
        # (stamp s, T_map_from_cam (4,4)) of the last accepted pose, and the twist per second
        # from the last two (None with fewer than two, or two too far apart in time)
        self._last: tuple[float, np.ndarray] | None = None
        self._twist: np.ndarray | None = None

    @property
    def has_pose(self) -> bool:
        """True once a pose was accepted (since the last ``reset``)."""
        return self._last is not None

    @property
    def last_stamp(self) -> float | None:
        """Stamp (s) of the last accepted pose, None without one."""
        return None if self._last is None else self._last[0]

    @property
    def has_velocity(self) -> bool:
        """True when the last two accepted poses were close enough in time (``max_velocity_gap_s``)
        to give a twist; ``predict`` then extrapolates."""
        return self._twist is not None

    def reset(self) -> None:
        """Forget every pose (after LOST or a relocalization request)."""
        self._last, self._twist = None, None

    def update(self, stamp_s: float, T_cam_from_map: np.ndarray) -> None:
        """Add an accepted pose at ``stamp_s``; stamps must increase."""
        P = invert_transform(check_pose(T_cam_from_map))
        stamp_s = float(stamp_s)
        if not math.isfinite(stamp_s):
            raise ValueError(f"stamp must be finite, got {stamp_s}")
        if self._last is not None:
            t0, P0 = self._last
            gap = stamp_s - t0
            if gap <= 0:
                raise ValueError(f"accepted poses must have increasing stamps: {stamp_s} after "
                                 f"{t0}; reset() the model when time jumps back")
            self._twist = (se3_log(invert_transform(P0) @ P) / gap
                           if gap <= self.max_velocity_gap_s else None)
        self._last = (stamp_s, P)

    def predict(self, stamp_s: float) -> np.ndarray | None:
        """(4,4) ``T_cam_from_map`` predicted for ``stamp_s``: None without any pose, the last
        pose without a velocity (one pose, or the last two too far apart), else the last pose
        moved by the twist over ``stamp_s - t_last``, clipped to +-``max_velocity_gap_s``
        (negative gaps extrapolate backwards)."""
        if self._last is None:
            return None
        t1, P1 = self._last
        if self._twist is None:
            return invert_transform(P1)
        gap = float(np.clip(float(stamp_s) - t1, -self.max_velocity_gap_s,
                            self.max_velocity_gap_s))
        return invert_transform(P1 @ se3_exp(self._twist * gap))
