"""Map-mode math for the live node: frustum crops of a map (through a per-map cell index), the
coarse global search, pose jumps and the PnP pose covariance. No ROS imports; everything is
numpy / OpenCV.

Frames follow docs/ARCHITECTURE.md: ``T_cam_from_map`` takes map points into the OpenCV
camera frame (x right, y down, z forward).

Per-frame crop: ``MapIndex`` is built once per map (its points bucketed into cubic cells of
``MAP_CELL_M``, keyed by the map's content hash so that a map published again is not indexed
again); per frame ``MapIndex.crop`` looks up only the cells within reach of the prior's frustum
and runs ``frustum_mask`` on their points, so its cost depends on the points near the camera,
not on the map's size. It returns exactly ``np.flatnonzero(frustum_mask(...))`` over the whole
map (``frustum_mask`` is elementwise, so a point's verdict does not depend on which other points
are tested with it).

Cost of the coarse global search (no trusted prior): the map is cut into overlapping cubic
crops of side ``crop_size`` whose centres lie on a grid of pitch ``stride``, over the map's
occupied cells only (``search_grid.occupied_grid_crops``: one stray point far away adds one
candidate, not a grid across the gap); every crop with at least ``min_points`` is one
``Registrar.register`` call, at most ``max_crops`` of them (the most populated), so the search
costs at most ``max_crops x (one inference)`` whatever the map's extent: 50 crops at the shipped
model's ~0.5 s per call on 2 CPU cores is ~25 s. A grid the bounded counter cannot afford (a
very fine stride over a large occupied volume) is refused with the numbers (ValueError).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from a2si_core.geometry import invert_transform, rotation_error_deg
from a2si_core.search_grid import occupied_grid_crops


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
    return _frustum_test(points, T_cam_from_map, K, (h, w), depth_min, depth_max, margin)


def _frustum_test(points: np.ndarray, T_cam_from_map: np.ndarray, K: np.ndarray,
                  image_size: tuple[int, int], depth_min: float, depth_max: float,
                  margin: float) -> np.ndarray:
    """``frustum_mask`` without the argument checks. Elementwise column arithmetic in float64
    rather than one matrix product: a point's verdict is then bit-for-bit the same whichever
    points are tested with it (BLAS kernels round the tail rows of a product differently), which
    is what lets ``MapIndex.crop`` test a subset and equal the whole-map crop; it also keeps
    numpy's BLAS threads out of the per-frame path."""
    T = np.asarray(T_cam_from_map, np.float64)
    K = np.asarray(K, np.float64)
    x, y, z = (points[:, d].astype(np.float64) for d in range(3))
    cam = [x * T[r, 0] + y * T[r, 1] + z * T[r, 2] + T[r, 3] for r in range(3)]
    zc = cam[2]
    ok = (zc >= max(depth_min, 1e-6)) & (zc <= depth_max)
    h, w = image_size
    with np.errstate(divide="ignore", invalid="ignore"):
        # K's last row is (0, 0, 1) (pinhole): u = (K00 x + K01 y + K02 z) / z
        u = (cam[0] * K[0, 0] + cam[1] * K[0, 1] + zc * K[0, 2]) / zc
        v = (cam[0] * K[1, 0] + cam[1] * K[1, 1] + zc * K[1, 2]) / zc
    mu, mv = margin * w, margin * h
    ok &= (u >= -mu) & (u < w + mu) & (v >= -mv) & (v < h + mv)
    return ok


# Side of the cubic cells of ``MapIndex`` (m). With the node's crop_depth_max of 6 m the
# frustum's bounding sphere (radius ~8.6 m at 640x480 with margin 0.25) spans ~18^3 cells to look
# up, a few milliseconds; smaller cells would mean more lookups, larger ones more points tested
# past the frustum's faces.
MAP_CELL_M = 1.0
# Conservative slack (m) of the cell-versus-frustum tests: cell keys and the tests are computed
# differently from frustum_mask, so a point on a face must never be culled by rounding.
_CELL_SLACK_M = 1e-3


def map_content_hash(points: np.ndarray) -> str:
    """Hex digest of a map's dtype, shape and coordinates: the key that tells a map published
    again (same content) from a new one."""
    pts = np.ascontiguousarray(points)
    h = hashlib.blake2b(digest_size=16)
    h.update(f"{pts.dtype.str}{pts.shape}".encode())
    h.update(memoryview(pts).cast("B"))
    return h.hexdigest()


class MapIndex:
    """The map's points bucketed into cubic cells, built once per map, for per-frame frustum
    crops whose cost does not grow with the map (module docstring).

        index = MapIndex(points)                  # O(N log N), once per map
        idx = index.crop(T_cam_from_map, K, (H, W), depth_min, depth_max, margin)
        # idx == np.flatnonzero(frustum_mask(points, T_cam_from_map, K, (H, W), ...))
    """

    def __init__(self, points: np.ndarray, cell_size: float = MAP_CELL_M,
                 key: str | None = None):
        """``points`` (N,3) finite map points, kept by reference (not copied); ``key`` what
        tells their content from another map's (default their ``map_content_hash``; the
        Localizer adds its colours' where the map has them)."""
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise ValueError(f"points must be a non-empty (N,3) array, got shape {points.shape}")
        if not np.isfinite(points).all():
            raise ValueError("map points contain NaN or Inf: remove them before indexing")
        if not cell_size > 0:
            raise ValueError(f"cell_size must be > 0, got {cell_size}")
        self.points = points
        self.cell_size = float(cell_size)
        self.key = key if key is not None else map_content_hash(points)
        self.origin = points.min(axis=0).astype(np.float64)
        extent = points.max(axis=0).astype(np.float64) - self.origin
        self.dims = (np.floor(extent / cell_size) + 1).astype(np.int64)
        if not float(np.prod(self.dims.astype(np.float64))) < 2.0 ** 62:
            raise ValueError(f"map extent {np.round(extent, 1).tolist()} m at {cell_size} m "
                             f"cells is too large to index in int64")
        cell = self._cell_of(points)
        keys = self._key(cell)
        # stable: each cell's point indices come out ascending
        self.order = np.argsort(keys, kind="stable")
        sorted_keys = keys[self.order]
        first = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
        self.cell_keys = sorted_keys[first]                               # (C,) ascending
        self.starts = np.r_[first, len(points)].astype(np.int64)         # (C+1,)
        self.cell_centres = self.origin + (cell[self.order[first]] + 0.5) * cell_size

    @property
    def num_cells(self) -> int:
        """Occupied cells of the grid (cells holding at least one map point)."""
        return len(self.cell_keys)

    def _cell_of(self, points: np.ndarray) -> np.ndarray:
        cell = np.floor((points.astype(np.float64) - self.origin) / self.cell_size)
        return np.clip(cell, 0, self.dims - 1).astype(np.int64)

    def _key(self, cell: np.ndarray) -> np.ndarray:
        return (cell[..., 0] * self.dims[1] + cell[..., 1]) * self.dims[2] + cell[..., 2]

    def _candidate_cells(self, centre: np.ndarray, radius: float) -> np.ndarray:
        """Indices of the occupied cells that may hold a point within ``radius`` of
        ``centre``: a lookup of every cell key of the sphere's bounding box, or all occupied
        cells when there are fewer of them than keys to look up (a small map, a huge depth)."""
        lo = np.floor((centre - radius - self.origin) / self.cell_size)
        hi = np.floor((centre + radius - self.origin) / self.cell_size)
        lo = np.clip(lo, 0, self.dims - 1).astype(np.int64)
        hi = np.clip(hi, -1, self.dims - 1).astype(np.int64)
        if (hi < lo).any():
            return np.zeros(0, np.int64)
        if float(np.prod((hi - lo + 1).astype(np.float64))) >= self.num_cells:
            return np.arange(self.num_cells)
        axes = [np.arange(lo[d], hi[d] + 1) for d in range(3)]
        keys = self._key(np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3))
        pos = np.minimum(np.searchsorted(self.cell_keys, keys), self.num_cells - 1)
        return pos[self.cell_keys[pos] == keys]

    def crop(self, T_cam_from_map: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
             depth_min: float, depth_max: float, margin: float) -> np.ndarray:
        """(M,) ascending int64 indices of the map points ``frustum_mask`` keeps (same args).

        Only cells that can intersect the frustum are tested: those within the frustum's
        bounding sphere around the camera (radius ``depth_max`` times the longest corner ray
        per unit depth), then those not entirely outside one of its six planes (a cell's
        bounding sphere against each plane: conservative, never culls a visible point).
        """
        # the checks of frustum_mask, on an empty array
        frustum_mask(np.zeros((0, 3)), T_cam_from_map, K, image_size, depth_min, depth_max,
                     margin)
        T = np.asarray(T_cam_from_map, np.float64)
        K = np.asarray(K, np.float64)
        h, w = image_size
        mu, mv = margin * w, margin * h
        R, t = T[:3, :3], T[:3, 3]
        camera = -R.T @ t                                    # camera centre in the map
        Kinv = np.linalg.inv(K)
        corners = np.array([[u, v, 1.0] for u in (-mu, w + mu) for v in (-mv, h + mv)])
        rays = corners @ Kinv.T                              # (4,3), unit depth
        radius = depth_max * float(np.sqrt((rays[:, :2] ** 2).sum(axis=1).max() + 1.0))
        half_diag = 0.5 * np.sqrt(3.0) * self.cell_size + _CELL_SLACK_M
        cells = self._candidate_cells(camera, radius + half_diag)
        if len(cells) == 0:
            return np.zeros(0, np.int64)
        # cell centres in the camera frame, then the six half-spaces of the frustum
        c = self.cell_centres[cells] @ R.T + t
        keep = ((c[:, 2] >= depth_min - half_diag) & (c[:, 2] <= depth_max + half_diag)
                & (np.linalg.norm(c, axis=1) <= radius + half_diag))
        # u >= -mu  <=>  (K0 + mu e_z) . p >= 0 for z > 0; u < w + mu <=> ((w + mu) e_z - K0) . p > 0
        e_z = np.array([0.0, 0.0, 1.0])
        for n in (K[0] + mu * e_z, (w + mu) * e_z - K[0], K[1] + mv * e_z, (h + mv) * e_z - K[1]):
            keep &= c @ (n / np.linalg.norm(n)) >= -half_diag
        cells = cells[keep]
        if len(cells) == 0:
            return np.zeros(0, np.int64)
        # the point indices of the kept cells, gathered without a Python loop
        lengths = self.starts[cells + 1] - self.starts[cells]
        offsets = np.repeat(self.starts[cells] - np.cumsum(lengths) + lengths, lengths)
        idx = self.order[offsets + np.arange(int(lengths.sum()))]
        inside = _frustum_test(self.points[idx], T, K, (h, w), depth_min, depth_max, margin)
        return np.sort(idx[inside])


def grid_crops(points: np.ndarray, crop_size: float, stride: float, min_points: int,
               max_crops: int) -> list[np.ndarray]:
    """Overlapping cubic crops of the map for the global search, over its occupied cells only
    (``search_grid.occupied_grid_crops``: bounded whatever the map's extent).

    Args:
        points: (N,3) map points.
        crop_size: cube side in metres (about the extent one camera view covers).
        stride: pitch of the crop-centre grid in metres (< crop_size gives overlap).
        min_points: crops with fewer points are skipped.
        max_crops: at most this many crops, the most populated first.
    Returns:
        list of (M_i,) sorted int64 index arrays into ``points``.
    Raises:
        ValueError: bad inputs, or a grid too large to count within the search grid's bound
            (the message names the numbers and what to raise).
    """
    return occupied_grid_crops(points, crop_size, stride, min_points, max_crops)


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
