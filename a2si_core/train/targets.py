"""Supervision targets of one training pass (GT depth + pose, never inside ``forward``) and the
matching losses computed from them.

``build_targets`` turns a pair's GT depth and pose into the structures of the model's own
outputs (its image patches, superpoints and fine cells); ``a2si-eval`` uses the same patch
overlaps for PIR.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from a2si_core.config import ModelConfig
from a2si_core.data.supervision import gt_correspondences, grid_patch_map, patch_overlaps
from a2si_core.geometry import project, transform_points
from a2si_core.model.a2si import ModelOutputs
from a2si_core.train.losses import (LossConfig, coarse_matching_loss, fine_matching_loss,
                                    sample_pairs)


@dataclass
class Targets:
    """Supervision of one pair at the network input resolution.

    overlaps: (M, N_c) float32 GT overlap of every image patch with every superpoint.
    pcd_valid: (N_c,) bool, superpoints with a usable patch.
    fine_pixel_index: (F,) long into the flattened fine map; fine_point_index: (F,) long
    into the fine points; fine_pix_uv (F,2), fine_pix_xyz (F,3), fine_pcd_uv (F,2),
    fine_pcd_xyz (F,3) float32 (camera frame, network pixels).
    """
    overlaps: torch.Tensor
    pcd_valid: torch.Tensor
    fine_pixel_index: torch.Tensor
    fine_point_index: torch.Tensor
    fine_pix_uv: torch.Tensor
    fine_pix_xyz: torch.Tensor
    fine_pcd_uv: torch.Tensor
    fine_pcd_xyz: torch.Tensor


def network_depth(depth: np.ndarray, image_size: tuple[int, int]) -> np.ndarray:
    """GT depth resized to the network input (nearest: depth must not be blended across edges)."""
    h, w = image_size
    if depth.shape == (h, w):
        return depth
    return cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)


def point_patch_labels(patch_indices: np.ndarray, num_points: int) -> np.ndarray:
    """(N_c, P) padded patch members -> (N_f,) superpoint of every fine point, -1 = none."""
    labels = np.full(num_points, -1, dtype=np.int64)
    rows = np.repeat(np.arange(patch_indices.shape[0]), patch_indices.shape[1])
    flat = patch_indices.reshape(-1)
    ok = flat < num_points
    labels[flat[ok]] = rows[ok]
    return labels


def patch_overlap_matrix(outputs: ModelOutputs, depth_net: np.ndarray, K_net: np.ndarray,
                         T_cam_from_cloud: np.ndarray, levels, pixel_stride: int) -> np.ndarray:
    """(M, N_c) GT overlap of the model's image patches (all levels) with its superpoints."""
    h, w = outputs.image_size
    points_f = outputs.pcd_points_f.detach().cpu().numpy()
    labels = point_patch_labels(outputs.pcd_patch_indices.cpu().numpy(), len(points_f))
    n_c = outputs.pcd_points_c.shape[0]
    blocks = []
    for gh, gw in levels:
        ov = patch_overlaps(depth_net, K_net, points_f, T_cam_from_cloud,
                            grid_patch_map(h, w, gh, gw), labels, num_img_patches=gh * gw,
                            num_pcd_patches=n_c, pixel_stride=pixel_stride)
        blocks.append(ov.overlap)
    return np.concatenate(blocks, axis=0)


def build_targets(outputs: ModelOutputs, depth: np.ndarray, K_net: np.ndarray,
                  T_cam_from_cloud: np.ndarray, cfg: ModelConfig, loss_cfg: LossConfig,
                  pixel_stride: int) -> Targets:
    """GT patch overlaps and fine pixel-point pairs for one forward pass's structures."""
    h, w = outputs.image_size
    depth_net = network_depth(depth, (h, w))
    device = outputs.img_feats_c.device
    overlaps = patch_overlap_matrix(outputs, depth_net, K_net, T_cam_from_cloud,
                                    cfg.interaction.image_levels, pixel_stride)
    fs = cfg.image.fine_stride
    points_f = outputs.pcd_points_f.detach().cpu().numpy()
    # candidate pixels: the top-left input pixel of every fine-map cell, so pixel -> cell is u // fs
    pixels, point_idx = gt_correspondences(depth_net, K_net, points_f, T_cam_from_cloud,
                                           pixel_stride=fs,
                                           max_dist_3d=loss_cfg.fine_pos_radius_3d,
                                           max_reproj_px=loss_cfg.fine_pos_radius_2d)
    wf = w // fs
    cell = (pixels[:, 1] // fs) * wf + pixels[:, 0] // fs
    z = depth_net[pixels[:, 1], pixels[:, 0]].astype(np.float64)
    fx, fy, cx, cy = K_net[0, 0], K_net[1, 1], K_net[0, 2], K_net[1, 2]
    coords = outputs.img_coords_f.detach().cpu().numpy()[cell] if len(cell) else np.zeros((0, 2))
    pix_xyz = np.stack([(coords[:, 0] - cx) * z / fx, (coords[:, 1] - cy) * z / fy, z], 1)
    pcd_xyz = transform_points(T_cam_from_cloud, points_f[point_idx].astype(np.float64))
    pcd_uv, _ = project(K_net, pcd_xyz) if len(pcd_xyz) else (np.zeros((0, 2)), None)

    def t(a, dtype=torch.float32):
        return torch.as_tensor(np.asarray(a), dtype=dtype, device=device)

    return Targets(overlaps=t(overlaps), pcd_valid=outputs.pcd_patch_mask.to(device),
                   fine_pixel_index=t(cell, torch.long), fine_point_index=t(point_idx, torch.long),
                   fine_pix_uv=t(coords), fine_pix_xyz=t(pix_xyz.reshape(-1, 3)),
                   fine_pcd_uv=t(np.asarray(pcd_uv).reshape(-1, 2)),
                   fine_pcd_xyz=t(pcd_xyz.reshape(-1, 3)))


def matching_losses(outputs: ModelOutputs, targets: Targets, loss_cfg: LossConfig,
                    generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, int]:
    """(coarse loss, fine loss, number of GT fine pairs) of one pass."""
    valid = targets.pcd_valid
    coarse = coarse_matching_loss(outputs.img_feats_c, outputs.pcd_feats_c[valid],
                                  targets.overlaps[:, valid], loss_cfg)
    n = targets.fine_pixel_index.numel()
    sel = sample_pairs(n, loss_cfg.fine_max_pairs, generator, outputs.img_feats_c.device)
    img_f = outputs.img_feats_f.flatten(1).T                            # (Hf*Wf, Cf)
    fine = fine_matching_loss(img_f[targets.fine_pixel_index[sel]],
                              outputs.pcd_feats_f[targets.fine_point_index[sel]],
                              targets.fine_pix_uv[sel], targets.fine_pix_xyz[sel],
                              targets.fine_pcd_uv[sel], targets.fine_pcd_xyz[sel], loss_cfg)
    return coarse, fine, n
