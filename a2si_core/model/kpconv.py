"""KPConv in pure PyTorch: the rigid kernel, its geometric influence and the convolution.

KPConv: rigid kernel points (``kernel_disposition``: one at the centre, the others spread by a
deterministic repulsion optimisation, scaled so their mean distance from the centre is
``kernel_extent`` x the radius), linear influence max(0, 1 - d / sigma), radius and sigma =
``radius_factor`` / ``sigma_factor`` x the voxel of the level, output divided by the number of
real neighbours so sparse and dense regions give comparable magnitudes. The influence depends
only on geometry: KPFCNN computes it once per neighbour set per forward for all its KPConvs.
"""
from __future__ import annotations

import functools

import numpy as np
import torch
import torch.nn as nn


def gather_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x[index]`` for a long ``index`` of any shape: (N, *F) -> (*index.shape, *F).

    ``index_select`` of contiguous rows on the flattened index is 5-15x faster on CPU than
    advanced indexing with a multi-dimensional index tensor, and gives the same values (and
    gradients). Point features leave ``PointGroupNorm`` channel-major (a transposed view), so
    they are made row-contiguous first: one copy of (N, C), far cheaper than gathering
    (M*H, C) strided rows.
    """
    return x.contiguous().index_select(0, index.reshape(-1)).view(*index.shape, *x.shape[1:])


@functools.lru_cache(maxsize=None)
def kernel_disposition(num_points: int) -> np.ndarray:
    """Deterministic, well-spread kernel points: (num_points, 3) float64.

    One point sits at the centre; the others minimise sum 1/d_ij (all pairs, centre included)
    + sum |x_i|^2 by gradient descent from a Fibonacci sphere. The repulsion spreads them, the
    quadratic term holds them in a shell. The result is rescaled so that the non-centre
    points' mean distance from the centre is 1.
    """
    if num_points < 1:
        raise ValueError(f"kernel_points must be >= 1, got {num_points}")
    if num_points == 1:
        return np.zeros((1, 3))
    n = num_points - 1
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    azimuth = np.pi * (1.0 + 5.0 ** 0.5) * i
    x = 0.5 * np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth),
                        np.cos(polar)], axis=1)                        # (n, 3)
    step = 0.01
    for _ in range(2000):
        allp = np.vstack([np.zeros((1, 3)), x])                       # (n+1, 3)
        diff = x[:, None, :] - allp[None, :, :]                       # (n, n+1, 3)
        dist = np.linalg.norm(diff, axis=-1)
        dist[np.arange(n), np.arange(n) + 1] = np.inf                 # no self-repulsion
        grad = -(diff / dist[..., None] ** 3).sum(axis=1) + 2.0 * x   # dE/dx
        x = x - step * grad
    x = x / np.linalg.norm(x, axis=1).mean()
    return np.vstack([np.zeros((1, 3)), x])


def kp_influence(q_points: torch.Tensor, s_points: torch.Tensor, neighbor_indices: torch.Tensor,
                 kernel_points: torch.Tensor, sigma: float) -> torch.Tensor:
    """Linear kernel influence max(0, 1 - |x_h - k| / sigma), divided by the neighbour count.

    It depends only on geometry, so KPFCNN computes it once per (level, neighbour set) and
    every KPConv there reuses it; dividing by the number of real neighbours here (rather than
    after each convolution) is the same normalisation at no extra cost. Computed in float32
    even under autocast: squared distances of a few centimetres lose too much in half precision.

    Args:
        q_points: (M, 3) query points.
        s_points: (N, 3) support points.
        neighbor_indices: (M, H) long into s_points, padded with N.
        kernel_points: (Kp, 3) kernel point offsets.
        sigma: influence distance.

    Returns:
        (M, H, Kp) float32 influence; exactly 0 for padded neighbours.
    """
    num_support = s_points.shape[0]
    valid = neighbor_indices < num_support                                    # (M, H)
    with torch.autocast(device_type=q_points.device.type, enabled=False):
        rel = (gather_rows(s_points.float(), neighbor_indices.clamp_max(num_support - 1))
               - q_points.float().unsqueeze(1))                               # (M, H, 3)
        kp = kernel_points.float()
        # |r - k|^2 = |r|^2 + |k|^2 - 2 r.k as one (M*H, 3) x (3, Kp) product: a single
        # matmul is far cheaper than M batched (H, 3) x (3, Kp) ones.
        flat = rel.view(-1, 3)                                                # (M*H, 3)
        sq = torch.addmm(flat.square().sum(-1, keepdim=True) + kp.square().sum(-1), flat,
                         kp.t(), alpha=-2.0).view(*rel.shape[:2], kp.shape[0])
        dist = sq.clamp_min_(0.0).sqrt_()                                     # (M, H, Kp)
        scale = valid.float() / (sigma * valid.sum(dim=1, keepdim=True).clamp_min(1).float())
        return dist.neg_().add_(sigma).clamp_min_(0.0).mul_(scale.unsqueeze(-1))


class KPConv(nn.Module):
    """Rigid kernel point convolution (weights only; geometry comes as ``kp_influence``)."""

    def __init__(self, in_channels: int, out_channels: int, num_kernel_points: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_kernel_points, in_channels, out_channels))
        nn.init.kaiming_uniform_(self.weight.view(-1, out_channels).t(), a=5 ** 0.5)

    def forward(self, s_feats: torch.Tensor, gather_indices: torch.Tensor,
                influence: torch.Tensor) -> torch.Tensor:
        """Convolve support features at the query points.

        Args:
            s_feats: (N, Cin) support features.
            gather_indices: (M, H) long into s_feats with no padding value: padded slots point
                at any real row (their influence is 0), which saves padding the features.
            influence: (M, H, Kp) from ``kp_influence``.

        Returns:
            (M, Cout)
        """
        nb_feats = gather_rows(s_feats, gather_indices)                        # (M, H, Cin)
        weighted = influence.to(nb_feats.dtype).transpose(1, 2) @ nb_feats     # (M, Kp, Cin)
        return weighted.flatten(1) @ self.weight.flatten(0, 1).to(weighted.dtype)  # (M, Cout)


