"""Training losses of A2SI: weighted circle losses for coarse and fine matching, plus L_full.

The paper (section "Model Training") trains with ``L = lambda1 * L_t + lambda2 * L_full``:
``L_t`` is the matching loss of the 2D3D-MATR baseline (coarse + fine circle loss on the
feature distance ``sqrt(2 - 2 cos)``), ``L_full`` the REINFORCE loss of the agents
(``a2si_core.model.agents.reinforce_loss``), active only in Stage II epochs.

Every threshold lives in :class:`LossConfig`; the functions here take tensors only and never
look at the model, so they can be unit-tested on hand-made inputs.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

# Large constant that removes a pair from a log-sum-exp without producing inf/nan.
_EXCLUDE = 1e5


@dataclass
class LossConfig:
    """Margins, optima and scales of the coarse (patch) and fine (pixel-point) circle losses,
    with the overlaps and radii that make a pair positive or negative."""
    # coarse (patch) circle loss
    coarse_pos_margin: float = 0.1            # Delta_p: positives pulled below this distance
    coarse_neg_margin: float = 1.4            # Delta_n: negatives pushed beyond this distance
    coarse_pos_optimum: float = 0.1           # O_p of the self-paced weight (d - O_p)_+
    coarse_neg_optimum: float = 1.4           # O_n of the self-paced weight (O_n - d)_+
    coarse_log_scale: float = 40.0            # gamma
    coarse_pos_overlap: float = 0.3           # patch pairs above this overlap are positives
    coarse_neg_overlap: float = 0.2           # patch pairs below this overlap are negatives
    # fine (pixel-point) circle loss
    fine_pos_margin: float = 0.1
    fine_neg_margin: float = 1.4
    fine_pos_optimum: float = 0.1
    fine_neg_optimum: float = 1.4
    fine_log_scale: float = 24.0
    fine_max_pairs: int = 256                 # GT pairs sampled per image for the fine loss
    fine_pos_radius_3d: float = 0.0375        # metres
    fine_neg_radius_3d: float = 0.10          # metres
    fine_pos_radius_2d: float = 8.0           # pixels (at the network input resolution)
    fine_neg_radius_2d: float = 12.0          # pixels
    # total
    weight_coarse: float = 1.0
    weight_fine: float = 1.0
    lambda_task: float = 1.0                  # lambda1 (on L_t = coarse + fine)
    lambda_full: float = 1.0                  # lambda2 (on L_full, Stage II only)


def feature_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Pairwise ``sqrt(2 - 2 cos)`` between rows of L2-normalised ``a`` (M,C) and ``b`` (N,C).

    Returns (M, N). Inputs are normalised here, so the range is [0, 2] whatever the caller
    passes.
    """
    a = F.normalize(a, dim=-1)
    b = F.normalize(b, dim=-1)
    cos = a @ b.transpose(-1, -2)
    # clamp keeps the sqrt differentiable at identical features (cos = 1)
    return torch.sqrt((2.0 - 2.0 * cos).clamp(min=1e-8))


def circle_loss(dists: torch.Tensor, pos_mask: torch.Tensor, neg_mask: torch.Tensor,
                pos_margin: float, neg_margin: float, pos_optimum: float, neg_optimum: float,
                log_scale: float, pos_scales: torch.Tensor | None = None) -> torch.Tensor:
    """Bilateral weighted circle loss over a distance matrix.

    For each anchor row (and, symmetrically, each column) with at least one positive and one
    negative:
    ``1/gamma * log(1 + sum_p exp(gamma * w_p * (d_p - Delta_p)) * sum_n exp(gamma * w_n * (Delta_n - d_n)))``
    with self-paced weights ``w_p = s_p * (d_p - O_p)_+`` and ``w_n = (O_n - d_n)_+`` (treated as
    constants, as in the circle-loss paper). ``s_p`` are the optional positive scales (e.g.
    ``sqrt(overlap)``).

    Args:
        dists: (M, N) feature distances.
        pos_mask, neg_mask: (M, N) bool.
        pos_scales: (M, N) non-negative weights of the positives, or None for 1.
    Returns:
        scalar: mean of the row loss and the column loss (0 with a gradient path when no row
        or column is valid).
    """
    if dists.dim() != 2 or pos_mask.shape != dists.shape or neg_mask.shape != dists.shape:
        raise ValueError(f"circle_loss: dists {tuple(dists.shape)}, pos_mask "
                         f"{tuple(pos_mask.shape)} and neg_mask {tuple(neg_mask.shape)} must "
                         "be equal 2-D shapes")
    pos_mask = pos_mask.bool()
    neg_mask = neg_mask.bool()
    if pos_scales is None:
        pos_scales = torch.ones_like(dists)
    d = dists.detach()
    w_pos = ((d - pos_optimum).clamp(min=0.0) * pos_scales).masked_fill(~pos_mask, 0.0)
    w_neg = (neg_optimum - d).clamp(min=0.0).masked_fill(~neg_mask, 0.0)
    logit_pos = log_scale * w_pos * (dists - pos_margin) - _EXCLUDE * (~pos_mask).float()
    logit_neg = log_scale * w_neg * (neg_margin - dists) - _EXCLUDE * (~neg_mask).float()

    losses = []
    for dim in (1, 0):
        valid = pos_mask.any(dim=dim) & neg_mask.any(dim=dim)
        if valid.any():
            lse = torch.logsumexp(logit_pos, dim=dim) + torch.logsumexp(logit_neg, dim=dim)
            losses.append(F.softplus(lse[valid]).mean() / log_scale)
    if not losses:
        return dists.sum() * 0.0
    return torch.stack(losses).mean()


def coarse_matching_loss(img_feats_c: torch.Tensor, pcd_feats_c: torch.Tensor,
                         overlaps: torch.Tensor, cfg: LossConfig) -> torch.Tensor:
    """Circle loss between image patches and point superpoints.

    Args:
        img_feats_c: (Ni, C) coarse image patch features.
        pcd_feats_c: (Np, C) superpoint features.
        overlaps: (Ni, Np) GT patch overlap ratios in [0, 1].
    Returns:
        scalar loss.
    """
    if overlaps.shape != (img_feats_c.shape[0], pcd_feats_c.shape[0]):
        raise ValueError(f"coarse loss: overlaps {tuple(overlaps.shape)} does not match "
                         f"{img_feats_c.shape[0]} image patches x {pcd_feats_c.shape[0]} superpoints")
    dists = feature_distance(img_feats_c, pcd_feats_c)
    pos = overlaps > cfg.coarse_pos_overlap
    neg = overlaps < cfg.coarse_neg_overlap
    scales = torch.sqrt(overlaps.clamp(min=0.0)).masked_fill(~pos, 0.0)
    return circle_loss(dists, pos, neg, cfg.coarse_pos_margin, cfg.coarse_neg_margin,
                       cfg.coarse_pos_optimum, cfg.coarse_neg_optimum, cfg.coarse_log_scale,
                       pos_scales=scales)


def fine_matching_loss(img_feats_f: torch.Tensor, pcd_feats_f: torch.Tensor,
                       pix_uv: torch.Tensor, pix_xyz: torch.Tensor,
                       pcd_uv: torch.Tensor, pcd_xyz: torch.Tensor,
                       cfg: LossConfig) -> torch.Tensor:
    """Circle loss between the pixels and points of (sampled) GT correspondences.

    Row i is the i-th GT pixel, column j the j-th GT point; pair (i, j) is positive when the
    pixel's back-projection and the point are within ``fine_pos_radius_3d`` AND the point
    projects within ``fine_pos_radius_2d`` of the pixel, negative when either distance
    exceeds its negative radius. The diagonal therefore is positive by construction.

    Args:
        img_feats_f: (M, C) fine features at the GT pixels.
        pcd_feats_f: (M, C) fine features of the GT points.
        pix_uv: (M, 2) pixel coordinates (network input resolution).
        pix_xyz: (M, 3) back-projected pixels, camera frame, metres.
        pcd_uv: (M, 2) GT projections of the points (network input resolution).
        pcd_xyz: (M, 3) points in the camera frame (GT pose), metres.
    Returns:
        scalar loss.
    """
    m = img_feats_f.shape[0]
    for name, t, w in (("pcd_feats_f", pcd_feats_f, None), ("pix_uv", pix_uv, 2),
                       ("pix_xyz", pix_xyz, 3), ("pcd_uv", pcd_uv, 2), ("pcd_xyz", pcd_xyz, 3)):
        if t.shape[0] != m or (w is not None and t.shape[-1] != w):
            raise ValueError(f"fine loss: {name} has shape {tuple(t.shape)}, expected ({m}, "
                             f"{w if w is not None else 'C'})")
    dists = feature_distance(img_feats_f, pcd_feats_f)
    d3 = torch.cdist(pix_xyz.float(), pcd_xyz.float())
    d2 = torch.cdist(pix_uv.float(), pcd_uv.float())
    pos = (d3 < cfg.fine_pos_radius_3d) & (d2 < cfg.fine_pos_radius_2d)
    neg = (d3 > cfg.fine_neg_radius_3d) | (d2 > cfg.fine_neg_radius_2d)
    return circle_loss(dists, pos, neg, cfg.fine_pos_margin, cfg.fine_neg_margin,
                       cfg.fine_pos_optimum, cfg.fine_neg_optimum, cfg.fine_log_scale)


def sample_pairs(num_pairs: int, max_pairs: int, generator: torch.Generator | None = None,
                 device: torch.device | str = "cpu") -> torch.Tensor:
    """Indices of at most ``max_pairs`` of ``num_pairs`` GT pairs, uniformly without replacement."""
    if num_pairs <= max_pairs:
        return torch.arange(num_pairs, device=device)
    perm = torch.randperm(num_pairs, generator=generator)
    return perm[:max_pairs].to(device)


def total_loss(coarse: torch.Tensor, fine: torch.Tensor, full: torch.Tensor | None,
               cfg: LossConfig) -> dict[str, torch.Tensor]:
    """``L = lambda1 * (w_c * coarse + w_f * fine) + lambda2 * L_full`` and its terms.

    ``full`` is None outside Stage II (the term is then absent from the returned dict).
    """
    task = cfg.weight_coarse * coarse + cfg.weight_fine * fine
    out = {"coarse": coarse, "fine": fine, "task": task}
    loss = cfg.lambda_task * task
    if full is not None:
        out["full"] = full
        loss = loss + cfg.lambda_full * full
    out["loss"] = loss
    return out
