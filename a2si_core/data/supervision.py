"""Ground-truth supervision from a pair's GT depth and pose, computed outside any model forward.

Two tests decide whether pixel (u, v) and cloud point p correspond (after 2D3D-MATR):
- 3-D: the pixel back-projected with its GT depth and p moved into the camera by the GT
  ``T_cam_from_cloud`` lie closer than ``max_dist_3d`` (3.75 cm);
- 2-D: p projected into the image lands within ``max_reproj_px`` (8 px) of (u, v).

``gt_correspondences`` keeps mutual nearest neighbours (in 3-D) that pass both tests.
``patch_overlaps`` measures, for every image patch / point patch pair, the bilateral overlap:
the share of the image patch's valid pixels that have a passing point in the point patch, the
share of the point patch's points that have a passing pixel in the image patch, and their mean
(the value used for coarse supervision: positives > 0.3, negatives < 0.2).

All pixel coordinates are in the depth image's resolution; a model working at another
resolution scales them (and K) itself.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from a2si_core.geometry import project, transform_points

MAX_DIST_3D = 0.0375         # metres
MAX_REPROJ_PX = 8.0          # pixels


def _check(depth, K, points, T):
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise ValueError(f"depth must be HxW, got shape {depth.shape}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got shape {K.shape}")
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N,3), got shape {points.shape}")
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_cam_from_cloud must be a finite 4x4 matrix, got shape {T.shape}")
    return depth, K, points, T


def _pixel_points(depth: np.ndarray, K: np.ndarray, pixels: np.ndarray | None, stride: int):
    """Query pixels (P,2) int (u,v) with valid depth, and their camera-frame points (P,3)."""
    h, w = depth.shape
    if pixels is None:
        vs, us = np.mgrid[0:h:stride, 0:w:stride]
        pixels = np.stack([us.ravel(), vs.ravel()], 1)
    else:
        pixels = np.asarray(pixels)
        if pixels.ndim != 2 or pixels.shape[1] != 2:
            raise ValueError(f"pixels must be (P,2) (u,v), got shape {pixels.shape}")
        pixels = np.round(pixels).astype(np.int64)
        inside = ((pixels[:, 0] >= 0) & (pixels[:, 0] < w) & (pixels[:, 1] >= 0)
                  & (pixels[:, 1] < h))
        pixels = pixels[inside]
    z = depth[pixels[:, 1], pixels[:, 0]].astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    pixels, z = pixels[ok], z[ok]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    pts = np.stack([(pixels[:, 0] - cx) * z / fx, (pixels[:, 1] - cy) * z / fy, z], 1)
    return pixels.astype(np.int64), pts


def gt_correspondences(depth: np.ndarray, K: np.ndarray, points: np.ndarray,
                       T_cam_from_cloud: np.ndarray, pixels: np.ndarray | None = None,
                       pixel_stride: int = 1, max_dist_3d: float = MAX_DIST_3D,
                       max_reproj_px: float = MAX_REPROJ_PX
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Mutual-nearest GT pixel-point pairs passing the 3-D and 2-D tests.

    Args:
        depth: (H,W) float metres, 0 invalid — the image's GT depth.
        K: (3,3) intrinsics of ``depth``'s pixel grid.
        points: (N,3) cloud, cloud frame.
        T_cam_from_cloud: (4,4) GT transform.
        pixels: optional (P,2) (u,v) candidate pixels (rounded); None = every
            ``pixel_stride``-th pixel of the image.
    Returns:
        pixels (M,2) int64 (u,v) and point_indices (M,) int64 into ``points``.
    """
    depth, K, points, T = _check(depth, K, points, T_cam_from_cloud)
    pix, pix_3d = _pixel_points(depth, K, pixels, pixel_stride)
    empty = (np.zeros((0, 2), np.int64), np.zeros(0, np.int64))
    if len(pix) == 0 or len(points) == 0:
        return empty
    cam = transform_points(T, points.astype(np.float64))
    d_p2c, nn_p2c = cKDTree(cam).query(pix_3d, k=1, distance_upper_bound=max_dist_3d)
    close = np.isfinite(d_p2c)
    if not close.any():
        return empty
    pix_idx = np.flatnonzero(close)
    pt_idx = nn_p2c[close]
    # mutual: the point's nearest pixel-point must be this pixel
    _, nn_c2p = cKDTree(pix_3d).query(cam[pt_idx], k=1)
    mutual = nn_c2p == pix_idx
    pix_idx, pt_idx = pix_idx[mutual], pt_idx[mutual]
    uv, z = project(K, cam[pt_idx])
    reproj = np.linalg.norm(uv - pix[pix_idx], axis=1)
    keep = (z > 0) & (reproj < max_reproj_px)
    return pix[pix_idx[keep]], pt_idx[keep].astype(np.int64)


@dataclass
class PatchOverlaps:
    """Bilateral patch overlaps, each (num_img_patches, num_pcd_patches) float32."""
    overlap: np.ndarray          # (img_ratio + pcd_ratio) / 2
    img_ratio: np.ndarray        # share of the image patch's valid pixels the point patch covers
    pcd_ratio: np.ndarray        # share of the point patch's points covered by the image patch


def grid_patch_map(height: int, width: int, rows: int, cols: int) -> np.ndarray:
    """(height, width) int64 map: pixel -> index (row-major) of its cell in a rows x cols grid."""
    if height % rows or width % cols:
        raise ValueError(f"a {height}x{width} image does not split into a {rows}x{cols} grid")
    r = np.arange(height) // (height // rows)
    c = np.arange(width) // (width // cols)
    return (r[:, None] * cols + c[None, :]).astype(np.int64)


def patch_overlaps(depth: np.ndarray, K: np.ndarray, points: np.ndarray,
                   T_cam_from_cloud: np.ndarray, pixel_patch: np.ndarray,
                   point_patch: np.ndarray, num_img_patches: int | None = None,
                   num_pcd_patches: int | None = None, pixel_stride: int = 1,
                   max_dist_3d: float = MAX_DIST_3D, max_reproj_px: float = MAX_REPROJ_PX
                   ) -> PatchOverlaps:
    """GT overlap of every image patch with every point patch (bilateral, as the baseline).

    Args:
        depth: (H,W) float metres, 0 invalid.  K: (3,3).
        points: (N,3) cloud frame.  T_cam_from_cloud: (4,4) GT.
        pixel_patch: (H,W) int image-patch index of every pixel, -1 = in no patch
            (e.g. ``grid_patch_map(H, W, 24, 32)``; one call per patch level).
        point_patch: (N,) int point-patch (superpoint) index of every point, -1 = none.
        num_img_patches / num_pcd_patches: matrix size (default: max index + 1).
        pixel_stride: use every n-th pixel (rows and columns) to save time.
    Returns:
        PatchOverlaps with (num_img_patches, num_pcd_patches) float32 matrices. A pixel covers
        point patch j when some point of j is within ``max_dist_3d`` of it in 3-D and projects
        within ``max_reproj_px`` of it; likewise for a point and an image patch.
    """
    depth, K, points, T = _check(depth, K, points, T_cam_from_cloud)
    pixel_patch = np.asarray(pixel_patch, dtype=np.int64)
    point_patch = np.asarray(point_patch, dtype=np.int64)
    if pixel_patch.shape != depth.shape:
        raise ValueError(f"pixel_patch {pixel_patch.shape} must match depth {depth.shape}")
    if point_patch.shape != (len(points),):
        raise ValueError(f"point_patch {point_patch.shape} must be ({len(points)},)")
    n_img = int(num_img_patches if num_img_patches is not None else pixel_patch.max() + 1)
    n_pcd = int(num_pcd_patches if num_pcd_patches is not None else point_patch.max() + 1)
    if pixel_patch.max() >= n_img or point_patch.max() >= n_pcd:
        raise ValueError("a patch index exceeds num_img_patches / num_pcd_patches")

    pix, pix_3d = _pixel_points(depth, K, None, pixel_stride)
    pix_label = pixel_patch[pix[:, 1], pix[:, 0]]
    in_patch = pix_label >= 0
    pix, pix_3d, pix_label = pix[in_patch], pix_3d[in_patch], pix_label[in_patch]
    pt_ok = point_patch >= 0
    cam = transform_points(T, points.astype(np.float64))

    img_size = np.bincount(pix_label, minlength=n_img).astype(np.float64)
    pcd_size = np.bincount(point_patch[pt_ok], minlength=n_pcd).astype(np.float64)
    zeros = np.zeros((n_img, n_pcd), np.float32)
    if len(pix) == 0 or not pt_ok.any():
        return PatchOverlaps(zeros, zeros.copy(), zeros.copy())

    pt_index = np.flatnonzero(pt_ok)
    neigh = cKDTree(cam[pt_index]).query_ball_point(pix_3d, r=max_dist_3d)
    counts = np.fromiter((len(n) for n in neigh), dtype=np.int64, count=len(neigh))
    pi = np.repeat(np.arange(len(pix)), counts)
    pj = pt_index[np.concatenate([np.asarray(n, dtype=np.int64) for n in neigh])] \
        if counts.sum() else np.zeros(0, np.int64)
    uv, z = project(K, cam[pj])
    ok = (z > 0) & (np.linalg.norm(uv - pix[pi], axis=1) < max_reproj_px)
    pi, pj = pi[ok], pj[ok]

    a, b = pix_label[pi], point_patch[pj]
    # one count per (pixel, point patch) and per (point, image patch): a pixel covers a point
    # patch once however many of its points pass
    pix_cover = np.unique(pi * n_pcd + b)
    pt_cover = np.unique(pj * n_img + a)
    img_hits = np.zeros(n_img * n_pcd)
    np.add.at(img_hits, pix_label[pix_cover // n_pcd] * n_pcd + pix_cover % n_pcd, 1.0)
    pcd_hits = np.zeros(n_img * n_pcd)
    np.add.at(pcd_hits, (pt_cover % n_img) * n_pcd + point_patch[pt_cover // n_img], 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        img_ratio = np.nan_to_num(img_hits.reshape(n_img, n_pcd) / img_size[:, None])
        pcd_ratio = np.nan_to_num(pcd_hits.reshape(n_img, n_pcd) / pcd_size[None, :])
    img_ratio, pcd_ratio = img_ratio.astype(np.float32), pcd_ratio.astype(np.float32)
    return PatchOverlaps(((img_ratio + pcd_ratio) / 2).astype(np.float32), img_ratio, pcd_ratio)
