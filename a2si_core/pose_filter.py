"""Pose smoothing for map-mode tracking: an alpha-beta filter on SE(3), ROS-free.

    f = PoseFilter(PoseFilterConfig(position_sigma_m=0.05, acceleration_sigma=2.0))
    T_out = f.update(stamp_s, T_cam_from_map)   # each accepted pose, in stamp order
    f.reset()                                   # a re-initialisation: the next pose is taken as is

Why: a tracked image's pose error is partly independent from one image to the next (a few
centimetres of noise on top of the slower error of the matches), and a camera moves smoothly
at 10-30 Hz, so blending each registration with the pose predicted from the ones before
removes part of that noise. It changes what is published, not what is registered: the
tracker's motion model and crops keep using the raw poses.

The filter: the camera pose ``P = T_map_from_cam`` and a body-frame twist ``v`` (per second,
``[w, u]`` as ``tracking.se3_log``). For a pose at ``t`` after ``t0`` (``dt = t - t0``):
prediction ``P_pred = P exp(v dt)``; innovation ``r = log(P_pred^-1 P_meas)``; update
``P = P_pred exp(alpha r)``, ``v = v + beta r / dt``. ``alpha`` and ``beta`` are the steady-state
Kalman gains of a position-velocity model with white-noise acceleration (sigma
``acceleration_sigma``, per axis, constant over each interval) measured with noise
``position_sigma_m``, for this ``dt`` (a discrete Riccati equation, so a lower frame rate
trusts the measurements more). The same gains serve the six twist components: a
simplification (the rotation is smoothed as much as the position).

The filter restarts from the measurement (no smoothing) on its first pose, on a gap longer
than ``max_gap_s`` or a stamp that is not newer, and on an innovation beyond
``reset_translation_m`` / ``reset_rotation_deg`` (a jump is a relocalization, not noise); the
second pose after a restart gives the velocity (as the motion model's two poses do).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

from a2si_core.geometry import invert_transform
from a2si_core.motion_model import check_pose, se3_exp, se3_log


@dataclass(frozen=True)
class PoseFilterConfig:
    """Pose smoothing settings (one comment per field)."""
    # Noise (m) of one registered camera position; 0 turns the smoothing off (every pose is
    # published as registered). Larger = smoother and slower to follow.
    position_sigma_m: float = 0.0
    # How hard the camera accelerates (m/s^2, one sigma per axis): a hand-held camera ~1-3,
    # a slow robot less. Larger = follows turns and stops sooner, smooths less.
    acceleration_sigma: float = 2.0
    # A longer gap between two poses (s) restarts the filter: the velocity is stale.
    max_gap_s: float = 1.0
    # An innovation beyond these restarts the filter from the measurement: a jump of that
    # size is a relocalization (or a wrong pose), which averaging would only smear.
    reset_translation_m: float = 0.5
    reset_rotation_deg: float = 20.0

    def __post_init__(self) -> None:
        for name in ("position_sigma_m", "acceleration_sigma"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        for name in ("max_gap_s", "reset_translation_m", "reset_rotation_deg"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"{name} must be > 0, got {value}")
        if self.position_sigma_m > 0 and self.acceleration_sigma == 0:
            raise ValueError("acceleration_sigma must be > 0 when smoothing "
                             "(position_sigma_m > 0): a camera that never accelerates "
                             "would never be followed")

    @property
    def enabled(self) -> bool:
        """True when the filter smooths (``position_sigma_m`` > 0)."""
        return self.position_sigma_m > 0


def steady_state_gains(dt: float, position_sigma_m: float,
                       acceleration_sigma: float) -> tuple[float, float]:
    """(alpha, beta) of the steady-state Kalman filter for position and velocity, one axis:
    state ``[x, xdot]``, transition ``[[1, dt], [0, 1]]``, process noise of a white
    acceleration held over each interval (``G = [dt^2/2, dt]``, ``Q = G G^T sigma_a^2``), a
    position measurement with ``sigma_m``. The update is ``x += alpha r``, ``xdot += beta r / dt``.
    """
    if not (dt > 0 and position_sigma_m > 0 and acceleration_sigma > 0):
        raise ValueError(f"need dt, position_sigma_m, acceleration_sigma > 0, got {dt}, "
                         f"{position_sigma_m}, {acceleration_sigma}")
    A = np.array([[1.0, dt], [0.0, 1.0]])
    H = np.array([[1.0, 0.0]])
    G = np.array([[0.5 * dt * dt], [dt]])
    Q = G @ G.T * acceleration_sigma ** 2
    R = np.array([[position_sigma_m ** 2]])
    P = solve_discrete_are(A.T, H.T, Q, R)          # the a priori (predicted) covariance
    gain = P @ H.T / (H @ P @ H.T + R)[0, 0]
    return float(gain[0, 0]), float(gain[1, 0] * dt)


class PoseFilter:
    """The alpha-beta filter of the module docstring over ``T_cam_from_map`` poses."""

    def __init__(self, cfg: PoseFilterConfig | None = None):
        self.cfg = cfg or PoseFilterConfig()
        self._last: tuple[float, np.ndarray] | None = None   # (stamp s, T_map_from_cam)
        self._twist: np.ndarray | None = None                # (6,) per second, body frame

    def reset(self) -> None:
        """Forget the state: the next pose is published as registered."""
        self._last, self._twist = None, None

    def update(self, stamp_s: float, T_cam_from_map: np.ndarray) -> np.ndarray:
        """Filter one accepted pose; returns the (4,4) ``T_cam_from_map`` to publish (the input
        itself when smoothing is off or the filter restarts)."""
        T_cam_from_map = check_pose(T_cam_from_map)
        stamp_s = float(stamp_s)
        if not self.cfg.enabled:
            return T_cam_from_map
        P_meas = invert_transform(T_cam_from_map)
        last = self._last
        dt = None if last is None else stamp_s - last[0]
        if dt is None or not 0 < dt <= self.cfg.max_gap_s:
            self._last, self._twist = (stamp_s, P_meas), None
            return T_cam_from_map
        if self._twist is None:                       # the second pose: the velocity
            self._twist = se3_log(invert_transform(last[1]) @ P_meas) / dt
            self._last = (stamp_s, P_meas)
            return T_cam_from_map
        P_pred = last[1] @ se3_exp(self._twist * dt)
        r = se3_log(invert_transform(P_pred) @ P_meas)
        if (np.linalg.norm(r[3:]) > self.cfg.reset_translation_m
                or math.degrees(np.linalg.norm(r[:3])) > self.cfg.reset_rotation_deg):
            self._last, self._twist = (stamp_s, P_meas), None
            return T_cam_from_map
        alpha, beta = steady_state_gains(dt, self.cfg.position_sigma_m,
                                         self.cfg.acceleration_sigma)
        P = P_pred @ se3_exp(alpha * r)
        self._twist = self._twist + beta * r / dt
        self._last = (stamp_s, P)
        return invert_transform(P)
