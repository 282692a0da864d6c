"""Map-mode math for the live node: frustum crops of a map, the coarse global search, pose
jumps and the PnP pose covariance. No ROS imports; everything is numpy / OpenCV.

Frames follow docs/ARCHITECTURE.md: ``T_cam_from_map`` takes map points into the OpenCV
camera frame (x right, y down, z forward).

Cost of the coarse global search (no prior pose): the map is cut into overlapping cubic
crops of side ``crop_size`` whose centres lie on a grid of pitch ``stride``; every non-empty
crop (at least ``min_points``) is one ``Registrar.register`` call, so the search costs
``num_crops x (one inference)``. With the ``live`` preset (~0.1-0.3 s per call on 2 CPU
cores) a 10 m x 10 m x 3 m room at crop 4 m / stride 2 m is ~5 x 5 x 2 = 50 candidate
centres, i.e. 5-15 s once; ``max_crops`` bounds it (the most populated crops are kept).
It runs only while no prior exists; afterwards each image costs one crop and one call.
A grid of more than ``MAX_GRID_CANDIDATES`` centres is refused with the numbers; the node drops
a map's far outliers (``far_outliers``) first, so one stray point cannot ask for one.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np
from scipy.spatial import cKDTree

from a2si_core.geometry import invert_transform, rotation_error_deg, transform_points


# Clouds are float32: at 1e5 m their spacing is 7.8 mm, under a third of the 2.5 cm voxel of
# every preset; much farther out the voxel grid no longer sees the geometry (and int64 voxel
# keys overflow near 1e17 m). The Registrar refuses clouds beyond it, the node priors and maps.
MAX_COORDINATE_M = 1e5

# A point is a far outlier when it lies farther from the cloud's (per-axis) median than
# OUTLIER_FACTOR times the 90th-percentile distance, and at least OUTLIER_MIN_RADIUS_M: a sensor
# scan's farthest legitimate returns sit within a few times that percentile, a stray return at
# 1e6 m does not. Up to 10 % of the points can be such outliers before the percentile moves.
OUTLIER_FACTOR = 10.0
OUTLIER_MIN_RADIUS_M = 1.0


def far_outliers(points: np.ndarray, factor: float = OUTLIER_FACTOR,
                 min_radius: float = OUTLIER_MIN_RADIUS_M) -> np.ndarray:
    """(N,) bool: the points far outside the cloud's bulk.

    Why: the model encodes every superpoint around the cloud's centroid, so one point at 1e6 m
    moves that centroid kilometres away from the rest and ruins the whole registration; a map's
    bounding box (the global search grid) is likewise set by its outermost point.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must be (N,3), got shape {pts.shape}")
    if len(pts) == 0:
        return np.zeros(0, dtype=bool)
    dist = np.linalg.norm(pts - np.median(pts, axis=0), axis=1)
    return dist > max(factor * float(np.percentile(dist, 90)), min_radius)


def frustum_mask(points: np.ndarray, T_cam_from_map: np.ndarray, K: np.ndarray,
                 image_size: tuple[int, int], depth_min: float, depth_max: float,
                 margin: float) -> np.ndarray:
    """Which map points a camera at the prior pose could see.

    Args:
        points: (N,3) map points.
        T_cam_from_map: (4,4) prior camera pose.
        K: (3,3) intrinsics of the image.
        image_size: (H, W) of the image.
        depth_min, depth_max: kept camera-frame depth range in metres.
        margin: fraction of the image size added on every side, so prior error does not
            push the true view out of the crop (0.2 on 640 px = 128 px each side).
    Returns:
        (N,) bool mask.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N,3), got shape {points.shape}")
    if not 0 <= depth_min < depth_max:
        raise ValueError(f"need 0 <= depth_min < depth_max, got {depth_min}, {depth_max}")
    if margin < 0:
        raise ValueError(f"margin must be >= 0, got {margin}")
    h, w = image_size
    pts_cam = transform_points(T_cam_from_map, points.astype(np.float64, copy=False))
    z = pts_cam[:, 2]
    ok = (z >= max(depth_min, 1e-6)) & (z <= depth_max)
    uv = np.full((len(points), 2), np.inf)
    uv[ok] = (pts_cam[ok] @ np.asarray(K, np.float64).T)[:, :2] / z[ok, None]
    mu, mv = margin * w, margin * h
    ok &= (uv[:, 0] >= -mu) & (uv[:, 0] < w + mu) & (uv[:, 1] >= -mv) & (uv[:, 1] < h + mv)
    return ok


# Crop centres grid_crops may lay out: 2e7 centres are ~0.5 GB of coordinates and counts.
MAX_GRID_CANDIDATES = 2e7


def grid_crops(points: np.ndarray, crop_size: float, stride: float, min_points: int,
               max_crops: int) -> list[np.ndarray]:
    """Overlapping cubic crops of the map for the global search.

    Args:
        points: (N,3) map points.
        crop_size: cube side in metres (about the extent one camera view covers).
        stride: pitch of the crop-centre grid in metres (< crop_size gives overlap).
        min_points: crops with fewer points are skipped.
        max_crops: at most this many crops, the most populated first.
    Returns:
        list of (M_i,) int index arrays into ``points``.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise ValueError(f"points must be a non-empty (N,3) array, got shape {points.shape}")
    if crop_size <= 0 or stride <= 0:
        raise ValueError(f"crop_size and stride must be > 0, got {crop_size}, {stride}")
    lo, hi = points.min(axis=0), points.max(axis=0)
    steps = np.floor((hi.astype(np.float64) - lo) / stride) + 1
    total = float(np.prod(steps))
    if not total <= MAX_GRID_CANDIDATES:
        # refused before the grid is built: a far-flung map would otherwise ask for billions
        raise ValueError(f"global search grid too large: the map spans "
                         f"{np.round(hi.astype(np.float64) - lo, 1).tolist()} m, which at "
                         f"stride {stride} m gives {total:.3g} crop centres (limit "
                         f"{MAX_GRID_CANDIDATES:.0e}); raise global_stride or drop the far points")
    counts = steps.astype(np.int64)
    axes = [lo[d] + stride * np.arange(counts[d]) for d in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    # Chebyshev ball = axis-aligned cube around each centre.
    tree = cKDTree(points)
    sizes = tree.query_ball_point(centres, r=crop_size / 2, p=np.inf, return_length=True)
    order = [i for i in np.argsort(-sizes, kind="stable") if sizes[i] >= min_points][:max_crops]
    crops = tree.query_ball_point(centres[order], r=crop_size / 2, p=np.inf)
    return [np.asarray(sorted(c), dtype=np.int64) for c in crops]


@dataclass
class SearchOutcome:
    """Result of ``global_search``: the best registration, which crop gave it, how many
    crops were tried and the time spent."""
    result: object | None
    crop_index: int
    num_tried: int
    seconds: float


def global_search(register: Callable[[np.ndarray], object], crops: list[np.ndarray],
                  points: np.ndarray, clock: Callable[[], float]) -> SearchOutcome:
    """Register the image against every crop; the registered result with the most PnP
    inliers wins.

    Args:
        register: ``points (M,3) -> RegistrationResult`` (the image and K are bound by the
            caller), typically ``lambda p: registrar.register(image, K, p)``.
        crops: index arrays from ``grid_crops``.
        points: (N,3) map points the indices refer to.
        clock: monotonic clock in seconds (``time.monotonic``).
    Returns:
        SearchOutcome (``result`` None when no crop registered).
    """
    start = clock()
    best, best_i, best_n = None, -1, -1
    for i, idx in enumerate(crops):
        res = register(points[idx])
        if res.registered and res.num_inliers > best_n:
            best, best_i, best_n = res, i, res.num_inliers
    return SearchOutcome(best, best_i, len(crops), clock() - start)


def pose_jump(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation distance in metres, rotation angle in degrees) between two camera poses
    given as T_cam_from_map (compared as camera positions / orientations in the map)."""
    A, B = invert_transform(T_a), invert_transform(T_b)
    return float(np.linalg.norm(A[:3, 3] - B[:3, 3])), rotation_error_deg(A[:3, :3], B[:3, :3])


def pnp_pose_covariance(T_cam_from_map: np.ndarray, K: np.ndarray, pixels: np.ndarray,
                        points: np.ndarray, min_sigma_px: float) -> np.ndarray:
    """First-order covariance of the camera pose in the map from its PnP inliers.

    The published pose is ``T_map_from_cam``; it is perturbed as
    ``R = Exp(w) R0`` and ``t = t0 + dt`` (``dt``, ``w`` in map axes, the
    geometry_msgs/PoseWithCovariance order x, y, z, rot X, rot Y, rot Z). With J the
    (2M,6) Jacobian of the inlier reprojections w.r.t. (dt, w) and sigma^2 the
    reprojection variance sum(r^2) / (2M - 6) (floored at ``min_sigma_px``^2, so a lucky
    near-perfect fit is not reported as certainty), the covariance is sigma^2 (J^T J)^-1.

    Args:
        T_cam_from_map: (4,4) registered pose.
        K: (3,3) intrinsics.
        pixels: (M,2) inlier pixels (u, v), M >= 4.
        points: (M,3) inlier map points.
        min_sigma_px: floor of the per-coordinate pixel noise.
    Returns:
        (6,6) float64 covariance (m^2 / rad^2); an ill-conditioned system gives a large
        isotropic covariance rather than a wrong small one.
    """
    pixels = np.asarray(pixels, np.float64).reshape(-1, 2)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    m = len(pixels)
    if m < 4 or len(points) != m:
        raise ValueError(f"need >= 4 matching pixels/points for a covariance, got {m}/{len(points)}")
    T_map_from_cam = invert_transform(T_cam_from_map)
    K = np.asarray(K, np.float64)

    def reproject(delta: np.ndarray) -> np.ndarray:
        R = cv2.Rodrigues(delta[3:])[0] @ T_map_from_cam[:3, :3]
        t = T_map_from_cam[:3, 3] + delta[:3]
        cam = (points - t) @ R  # R^T (p - t), row-wise
        z = np.maximum(cam[:, 2:3], 1e-9)
        return ((cam @ K.T)[:, :2] / z).reshape(-1)

    base = reproject(np.zeros(6))
    residual = base - pixels.reshape(-1)
    eps = 1e-6
    J = np.empty((2 * m, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        J[:, k] = (reproject(d) - reproject(-d)) / (2 * eps)
    dof = max(2 * m - 6, 1)
    sigma2 = max(float(residual @ residual) / dof, min_sigma_px ** 2)
    info = J.T @ J
    if np.linalg.cond(info) > 1e12:
        return np.eye(6) * 1e6
    return sigma2 * np.linalg.inv(info)
