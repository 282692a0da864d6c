"""Pose hypotheses beyond the patch matches, and the dense check that picks one (not in the paper).

Why: on rooms and views the model was not trained near, the coarse patch matching is often
wrong for most patches, so every fine match inherits a wrong patch pair and PnP-RANSAC over
them finds a wrong pose (issue 18: 9.7 % of fine matches right but 43 % of patch pairs; on
synthetic rooms never trained on, pairs with no right fine match at all, whose guided
re-matching still converges when started at the true pose). The fine features themselves are
discriminative there; what fails is the patch step that limits where they are compared.

Two pieces:

- ``global_matches``: a fixed subset of fine points, each matched against every
  ``global_cell_stride``-th cell of the whole fine image map (mutual nearest neighbours), i.e.
  fine matching without the patch step. PnP-RANSAC over these gives a second hypothesis.
- ``dense_agreement``: how well a pose explains the image, judged by the learned features
  rather than by the matches that proposed it: the mean, over the fine points the pose makes
  visible (front-most in their block, ``guided.front_most``), of the best cosine similarity
  within ``verify_window`` cells of where each projects. A wrong pose supported by a dense
  cluster of look-alike matches explains that cluster and little else; the right pose explains
  the whole visible cloud. Counting inliers cannot tell them apart (the cluster often has
  more), this can.

``Registrar`` refines each hypothesis with guided re-matching and keeps the one with the higher
agreement (``PnPConfig.global_hypothesis``). No depth and no ground truth at inference.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import torch

from a2si_core.config import PnPConfig
from a2si_core.geometry import project, transform_points
from a2si_core.guided import front_most


def global_matches(img_feats_f: torch.Tensor, img_coords_f: torch.Tensor,
                   pcd_feats_f: torch.Tensor, pcd_points_f: torch.Tensor, cfg: PnPConfig
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest-neighbour matches between fine points and the whole fine image map.

    Args:
        img_feats_f: (Cf, H_f, W_f) L2-normalised fine image map.
        img_coords_f: (H_f * W_f, 2) network-input pixel (u, v) of every fine cell.
        pcd_feats_f: (N_f, Cf) L2-normalised fine point features.
        pcd_points_f: (N_f, 3) fine points, cloud frame.
        cfg: PnPConfig (``global_points``, ``global_cell_stride``).

    Returns:
        pixels (G, 2) float64 network-input pixels, points (G, 3) float64, scores (G,) float64
        cosine similarity; G <= ``global_points``.
    """
    channels, height, width = img_feats_f.shape
    rows, cols = np.meshgrid(np.arange(0, height, cfg.global_cell_stride),
                             np.arange(0, width, cfg.global_cell_stride), indexing="ij")
    cells = torch.from_numpy((rows * width + cols).ravel())
    img_f = img_feats_f.reshape(channels, -1)[:, cells].float().cpu()        # (Cf, n_cells)
    points = pcd_points_f.double().cpu().numpy()
    subset = np.arange(len(points))
    if 0 < cfg.global_points < len(points):
        # a fixed generator: the same cloud gives the same subset, so results repeat
        subset = np.sort(np.random.default_rng(0).permutation(len(points))[:cfg.global_points])
    pcd_f = pcd_feats_f[torch.from_numpy(subset)].float().cpu()             # (n, Cf)
    sim = pcd_f @ img_f                                                      # (n, n_cells)
    best_sim, best_cell = sim.max(dim=1)
    mutual = sim.argmax(dim=0)[best_cell] == torch.arange(len(subset))
    keep = mutual.numpy()
    pixels = img_coords_f[cells[best_cell]].double().cpu().numpy()
    return pixels[keep], points[subset][keep], best_sim.double().numpy()[keep]


def dense_agreement(T_cam_from_cloud: np.ndarray, img_feats_f: torch.Tensor,
                    pcd_feats_f: torch.Tensor, pcd_points_f: torch.Tensor, K: np.ndarray,
                    stride: int, cfg: PnPConfig) -> float:
    """Mean best cosine similarity of the visible fine points near their projections.

    Args:
        T_cam_from_cloud: (4, 4) the pose to judge.
        img_feats_f: (Cf, H_f, W_f) L2-normalised fine image map.
        pcd_feats_f: (N_f, Cf) L2-normalised fine point features.
        pcd_points_f: (N_f, 3) fine points, cloud frame.
        K: (3, 3) intrinsics at the network input.
        stride: network-input pixels per fine cell (``image.fine_stride``).
        cfg: PnPConfig (``verify_window``, ``verify_visibility_margin``, ``min_inliers``).

    Returns:
        The agreement in [-1, 1]; -1 when fewer than ``min_inliers`` points project into the
        image (a pose that shows nothing of the cloud explains nothing).
    """
    channels, height, width = img_feats_f.shape
    # rows of a (cells, Cf) table: embedding() gathers them several times faster than
    # indexing the (Cf, H, W) map (as in guided.py)
    img_f = img_feats_f.reshape(channels, -1).T.float().contiguous().cpu()
    points = pcd_points_f.double().cpu().numpy()
    uv, z = project(K, transform_points(np.asarray(T_cam_from_cloud, np.float64), points))
    col, row = np.floor((uv + 0.5) / stride).T
    visible = np.nonzero((col >= 0) & (col < width) & (row >= 0) & (row < height))[0]
    if len(visible) < cfg.min_inliers:
        return -1.0
    visibility = dataclasses.replace(cfg, guided_visibility_margin=cfg.verify_visibility_margin)
    visible = visible[front_most(z[visible], row[visible], col[visible], width, visibility)]
    pcd_f = pcd_feats_f[torch.from_numpy(visible)].float().cpu()             # (n, Cf)
    best = torch.full((len(visible),), -1.0)
    w = cfg.verify_window
    for d_row in range(-w, w + 1):
        for d_col in range(-w, w + 1):
            r = np.clip(row[visible] + d_row, 0, height - 1).astype(np.int64)
            c = np.clip(col[visible] + d_col, 0, width - 1).astype(np.int64)
            cells = torch.from_numpy(r * width + c)
            window = torch.nn.functional.embedding(cells, img_f)              # (n, Cf)
            best = torch.maximum(best, (window * pcd_f).sum(dim=1))
    return float(best.mean())
