"""PnP-RANSAC through OpenCV: pixel-point correspondences -> ``T_cam_from_cloud``.

Defaults are the baseline's: ``cv2.solvePnPRansac`` with ``SOLVEPNP_P3P`` minimal solver,
50,000 iterations, 8 px reprojection threshold, confidence 0.99, all correspondences.
``method="usac_magsac"`` runs OpenCV's USAC framework with MAGSAC++ scoring instead (same
threshold and confidence), which is less sensitive to the threshold and stops earlier on
clean data. ``refine="cauchy"`` then re-fits the pose to all correspondences with a Cauchy
loss (scipy's least squares); the inlier mask is recomputed at the refined pose. Too few
correspondences or inliers is a normal outcome (``registered=False`` with a reason), never an
exception.

Seeding (map-mode tracking, ``a2si_core.tracking.pnp_seeding``): ``seed`` is a predicted pose
that RANSAC's best hypothesis must beat on inlier count; when RANSAC finds no pose, or a pose
with fewer inliers, the seed is kept and the robust refit starts from it. With a seed the caller
runs fewer RANSAC iterations (``cfg.iterations``): RANSAC then only checks that no better pose
is near, the seed already being one the matches agree with.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from a2si_core.config import PnPConfig
from a2si_core.geometry import is_rigid, make_transform, project, transform_points


@dataclass
class PnPResult:
    """Outcome of ``solve_pnp``: whether a pose was found, the pose, which correspondences are
    inliers, and why not when it failed."""
    registered: bool
    T_cam_from_cloud: np.ndarray   # (4, 4) float64; identity when not registered
    inliers: np.ndarray            # (M,) bool
    reason: str                    # "" when registered

    @property
    def num_inliers(self) -> int:
        """Number of inlier correspondences."""
        return int(self.inliers.sum())


_FLAGS = {"p3p": cv2.SOLVEPNP_P3P, "usac_magsac": cv2.USAC_MAGSAC}


def solve_pnp(pixels: np.ndarray, points: np.ndarray, K: np.ndarray, cfg: PnPConfig,
              seed: np.ndarray | None = None) -> PnPResult:
    """Robust camera pose from 2-D/3-D correspondences.

    Args:
        pixels: (M, 2) float (u, v) in the image K belongs to.
        points: (M, 3) float, cloud frame.
        K: (3, 3) intrinsics.
        cfg: PnPConfig.
        seed: optional (4, 4) ``T_cam_from_cloud`` hypothesis RANSAC's pose must beat (module
            docstring); None = RANSAC alone.

    Returns:
        PnPResult; ``inliers`` has one entry per correspondence.
    """
    pixels = np.ascontiguousarray(pixels, dtype=np.float64).reshape(-1, 2)
    points = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    if pixels.shape[0] != points.shape[0]:
        raise ValueError(f"pixels ({pixels.shape[0]}) and points ({points.shape[0]}) differ in count")
    if cfg.method not in _FLAGS:
        raise ValueError(f"unknown PnP method '{cfg.method}', expected one of {sorted(_FLAGS)}")
    if cfg.refine not in ("none", "cauchy"):
        raise ValueError(f"unknown PnP refinement '{cfg.refine}', expected 'none' or 'cauchy'")
    count = pixels.shape[0]
    no_inliers = np.zeros(count, dtype=bool)
    # P3P needs 4 points (3 + 1 to disambiguate); below the configured minimum it is noise.
    needed = max(cfg.min_correspondences, 4)
    if count < needed:
        return PnPResult(False, np.eye(4), no_inliers,
                         f"too few correspondences for PnP: {count} < {needed}")
    try:
        ok, rvec, tvec, inlier_idx = cv2.solvePnPRansac(
            points, pixels, np.asarray(K, dtype=np.float64), None,
            iterationsCount=cfg.iterations, reprojectionError=cfg.reprojection_error,
            confidence=cfg.confidence, flags=_FLAGS[cfg.method])
    except cv2.error as exc:   # degenerate samples (e.g. all points collinear)
        if seed is None:
            return PnPResult(False, np.eye(4), no_inliers, f"PnP failed: {exc.msg.strip()}")
        ok, inlier_idx = False, None
    ok = bool(ok) and inlier_idx is not None
    inliers = no_inliers.copy()
    if ok:
        inliers[inlier_idx.reshape(-1)] = True
    if seed is not None:
        seed = np.asarray(seed, np.float64)
        seed_rvec, seed_tvec = cv2.Rodrigues(seed[:3, :3])[0], seed[:3, 3].reshape(3, 1)
        seed_inliers = reprojection_errors(pixels, points, K, seed_rvec, seed_tvec
                                           ) < cfg.reprojection_error
        if seed_inliers.sum() > inliers.sum():
            ok, rvec, tvec, inliers = True, seed_rvec, seed_tvec, seed_inliers
    if not ok:
        return PnPResult(False, np.eye(4), no_inliers, "PnP-RANSAC found no consistent pose")
    if cfg.refine == "cauchy":
        rvec, tvec = refine_pose_robust(pixels, points, K, rvec, tvec, cfg.refine_scale)
        inliers = reprojection_errors(pixels, points, K, rvec, tvec) < cfg.reprojection_error
    T = make_transform(cv2.Rodrigues(rvec)[0], tvec.reshape(3))
    if not is_rigid(T):
        return PnPResult(False, np.eye(4), inliers, "PnP returned a non-rigid transform")
    if inliers.sum() < cfg.min_inliers:
        return PnPResult(False, np.eye(4), inliers,
                         f"too few PnP inliers: {int(inliers.sum())} < {cfg.min_inliers}")
    return PnPResult(True, T, inliers, "")


def reprojection_errors(pixels: np.ndarray, points: np.ndarray, K: np.ndarray, rvec: np.ndarray,
                        tvec: np.ndarray) -> np.ndarray:
    """(M,) pixel distance between ``pixels`` and ``points`` projected with the pose; inf
    behind the camera."""
    R = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3))[0]
    uv, _ = project(K, transform_points(make_transform(R, np.ravel(tvec)), points))
    return np.linalg.norm(uv - pixels, axis=1)


def refine_pose_robust(pixels: np.ndarray, points: np.ndarray, K: np.ndarray, rvec: np.ndarray,
                      tvec: np.ndarray, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Pose (rvec (3,), tvec (3,)) minimising the Cauchy-robust reprojection error of all
    correspondences, started at (rvec, tvec); ``scale`` in pixels.

    The Jacobian is analytic (``reprojection_jacobian``): scipy's finite differences cost six
    extra residual evaluations per step and were most of the guided step's time."""
    x0 = np.concatenate([np.ravel(rvec), np.ravel(tvec)]).astype(np.float64)
    fit = least_squares(reprojection_residuals, x0, jac=reprojection_jacobian,
                        args=(pixels, points, K), loss="cauchy", f_scale=scale, method="trf",
                        x_scale="jac", max_nfev=50)
    return fit.x[:3].copy(), fit.x[3:].copy()


def reprojection_residuals(x: np.ndarray, pixels: np.ndarray, points: np.ndarray,
                           K: np.ndarray) -> np.ndarray:
    """(2M,) u residuals then v residuals of ``points`` projected at x = (rvec, tvec); points
    behind the camera are projected from a depth of 1e-6 m (a large residual)."""
    cam = points @ cv2.Rodrigues(x[:3])[0].T + x[3:]
    z = np.maximum(cam[:, 2], 1e-6)
    return np.concatenate([K[0, 0] * cam[:, 0] / z + K[0, 2] - pixels[:, 0],
                           K[1, 1] * cam[:, 1] / z + K[1, 2] - pixels[:, 1]])


def reprojection_jacobian(x: np.ndarray, pixels: np.ndarray, points: np.ndarray,
                          K: np.ndarray) -> np.ndarray:
    """(2M, 6) derivative of ``reprojection_residuals`` with respect to x = (rvec, tvec), with
    OpenCV's derivative of the Rodrigues formula (where the depth is clamped, its derivative
    is 0, as the residual is constant in it there)."""
    R, dR = cv2.Rodrigues(x[:3])                  # dR: (3, 9), d vec(R) / d rvec
    cam = points @ R.T + x[3:]
    clamped = cam[:, 2] < 1e-6
    z = np.where(clamped, 1e-6, cam[:, 2])
    # d cam / d rvec_k = (dR / d rvec_k) @ point, d cam / d t = I
    d_cam = np.empty((len(points), 3, 6))
    # (a matrix product: several times faster than the equivalent einsum "kij,nj->nik")
    d_cam[:, :, :3] = (points @ dR.reshape(3, 3, 3).transpose(2, 1, 0).reshape(3, 9)
                       ).reshape(-1, 3, 3)
    d_cam[:, :, 3:] = np.eye(3)
    du = K[0, 0] * (d_cam[:, 0] / z[:, None]
                    - np.where(clamped, 0.0, cam[:, 0] / z ** 2)[:, None] * d_cam[:, 2])
    dv = K[1, 1] * (d_cam[:, 1] / z[:, None]
                    - np.where(clamped, 0.0, cam[:, 1] / z ** 2)[:, None] * d_cam[:, 2])
    return np.concatenate([du, dv])
