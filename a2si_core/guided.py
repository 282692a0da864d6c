"""Guided re-matching: refine a PnP pose with the fine features around it (not in the paper).

Why: on rooms the model has never seen, PnP over the coarse-to-fine matches often lands
10-40 cm from the truth, outvoted by matches that came from wrong patch pairs. Once the pose
is roughly known, a fine point need only be compared with the image cells near where the pose
projects it, which rules out the look-alikes elsewhere in the image that the patch matching
let in. Matching every fine point again within a window, refitting the pose (Cauchy loss, from
the current pose), and repeating with a smaller window walks the pose in. Windows are in
fine-map cells; ``PnPConfig.guided_*`` holds the schedule and thresholds.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch

from a2si_core.config import PnPConfig
from a2si_core.geometry import make_transform, project, transform_points
from a2si_core.pnp import refine_pose_robust

# Points compared with their windows per batch: bounds the gathered (points x window x C)
# block to a few tens of MB at the largest radius; the result does not depend on it.
_CHUNK = 512


def refine_pose_guided(T_cam_from_cloud: np.ndarray, img_feats_f: torch.Tensor,
                       img_coords_f: torch.Tensor, pcd_feats_f: torch.Tensor,
                       pcd_points_f: torch.Tensor, K: np.ndarray, stride: int,
                       cfg: PnPConfig) -> tuple[np.ndarray, int]:
    """The pose after guided re-matching over ``cfg.guided_radii``.

    Args:
        T_cam_from_cloud: (4, 4) starting pose (PnP's).
        img_feats_f: (Cf, H_f, W_f) L2-normalised fine image map.
        img_coords_f: (H_f * W_f, 2) network-input pixel (u, v) of every fine cell.
        pcd_feats_f: (N_f, Cf) L2-normalised fine point features.
        pcd_points_f: (N_f, 3) fine points, cloud frame.
        K: (3, 3) intrinsics at the network input.
        stride: network-input pixels per fine cell (``image.fine_stride``).
        cfg: PnPConfig (its ``guided_*`` fields and ``min_inliers``).

    Returns:
        (T (4, 4) float64, matches used by the last refit). A round that keeps fewer than
        ``cfg.min_inliers`` matches stops the schedule and the pose of the round before is
        returned (the starting pose, with 0, when it is the first).
    """
    if 0 < cfg.guided_window_side < 3:
        raise ValueError(f"pnp.guided_window_side must be 0 (all cells) or >= 3, got "
                         f"{cfg.guided_window_side}")
    channels, height, width = img_feats_f.shape
    img_f = img_feats_f.reshape(channels, -1).T.float().contiguous().cpu()  # (H_f*W_f, Cf)
    pcd_f = pcd_feats_f.float().cpu()
    coords = img_coords_f.double().cpu().numpy()
    points = pcd_points_f.double().cpu().numpy()
    if 0 < cfg.guided_max_points < len(points):
        # a fixed generator: the same cloud gives the same subset, so results repeat
        subset = np.sort(np.random.default_rng(0).permutation(len(points))[:cfg.guided_max_points])
        points, pcd_f = points[subset], pcd_f[torch.from_numpy(subset)]
    T = np.asarray(T_cam_from_cloud, dtype=np.float64).copy()
    used = 0
    for radius in cfg.guided_radii:
        uv, z = project(K, transform_points(T, points))      # behind the camera: inf pixels
        col, row = np.floor((uv + 0.5) / stride).T
        visible = np.nonzero((col >= 0) & (col < width) & (row >= 0) & (row < height))[0]
        if cfg.guided_visibility_margin > 0:
            visible = visible[front_most(z[visible], row[visible], col[visible], width, cfg)]
        offsets = _window_offsets(radius, cfg.guided_window_side)
        d_row, d_col = (a.ravel() for a in np.meshgrid(offsets, offsets, indexing="ij"))
        best_sim = np.empty(len(visible), dtype=np.float32)
        best_cell = np.empty(len(visible), dtype=np.int64)
        for start in range(0, len(visible), _CHUNK):
            idx = visible[start:start + _CHUNK]
            # Windows are clipped at the border: a point seen near the edge still gets a match.
            rows = np.clip(row[idx, None] + d_row, 0, height - 1).astype(np.int64)
            cols = np.clip(col[idx, None] + d_col, 0, width - 1).astype(np.int64)
            cells = torch.from_numpy(rows * width + cols)                   # (n, w*w)
            # embedding() gathers rows several times faster than indexing on CPU, and a
            # broadcast product beats bmm's batch of matrix-vector products
            window_f = torch.nn.functional.embedding(cells, img_f)          # (n, w*w, Cf)
            sim = (window_f * pcd_f[torch.from_numpy(idx)].unsqueeze(1)).sum(-1)  # (n, w*w)
            value, arg = sim.max(dim=1)
            best_sim[start:start + len(idx)] = value.numpy()
            best_cell[start:start + len(idx)] = cells.gather(1, arg[:, None])[:, 0].numpy()
        keep = best_sim >= cfg.guided_min_similarity
        if keep.sum() < cfg.min_inliers:
            break
        rvec = cv2.Rodrigues(T[:3, :3])[0].reshape(3)
        scale = max(cfg.guided_min_scale, radius * stride / 2)
        rvec, tvec = refine_pose_robust(coords[best_cell[keep]], points[visible[keep]], K,
                                        rvec, T[:3, 3], scale)
        T = make_transform(cv2.Rodrigues(rvec)[0], tvec)
        used = int(keep.sum())
    return T, used


def _window_offsets(radius: int, side: int) -> np.ndarray:
    """Offsets (cells) along one side of a window of ``radius``: all of -radius..radius, or,
    wider than ``side`` cells (side > 0), every ceil(radius / half-side)-th of them."""
    half = (side - 1) // 2
    step = -(-radius // half) if side and radius > half else 1
    return np.arange(-radius, radius + 1, step)


def front_most(z: np.ndarray, row: np.ndarray, col: np.ndarray, width: int, cfg: PnPConfig
                ) -> np.ndarray:
    """(n,) bool: the points within ``guided_visibility_margin`` of the nearest depth in their
    block of fine cells (a coarse z-buffer: blocks, not cells, so that the sparse points of the
    front surface still cover what they hide)."""
    block = cfg.guided_visibility_cells
    blocks_per_row = -(-width // block)
    ids = (row // block).astype(np.int64) * blocks_per_row + (col // block).astype(np.int64)
    nearest = np.full(int(ids.max()) + 1 if len(ids) else 0, np.inf)
    np.minimum.at(nearest, ids, z)
    return z <= nearest[ids] + cfg.guided_visibility_margin
