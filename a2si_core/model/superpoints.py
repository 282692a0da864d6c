"""Superpoint patches: the fine points partitioned by their nearest superpoint (the coarse
level of the point pyramid), each patch bounded to its nearest members."""
from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

_CDIST_BLOCK = 1 << 22  # distance-matrix entries per chunk (bounds memory, not results)


def _nearest_superpoint(points_f: torch.Tensor, points_c: torch.Tensor,
                        use_tree: bool | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance (N_f,) float and index (N_f,) long of every fine point's nearest superpoint.

    On CPU a KD-tree over the superpoints (O(N_f log N_c)) is ~4x cheaper than the dense
    (N_f, N_c) distance matrix; on an accelerator the chunked dense matrix is the fast path
    (``use_tree=None`` picks by device). Both give the same nearest superpoint (up to exact
    distance ties) and distances equal up to float32 rounding.
    """
    if use_tree is None:
        use_tree = points_f.device.type == "cpu"
    if use_tree:
        dist, owner = cKDTree(points_c.detach().double().numpy()).query(
            points_f.detach().double().numpy(), k=1, workers=torch.get_num_threads())
        return (torch.from_numpy(np.asarray(dist, dtype=np.float32)).to(points_f.dtype),
                torch.from_numpy(np.asarray(owner, dtype=np.int64)))
    chunk = max(1, _CDIST_BLOCK // points_c.shape[0])
    nearest_dist, nearest = [], []
    for start in range(0, points_f.shape[0], chunk):
        d, i = torch.cdist(points_f[start:start + chunk], points_c).min(dim=1)
        nearest_dist.append(d)
        nearest.append(i)
    if not nearest:
        return points_f.new_zeros(0), torch.zeros(0, dtype=torch.long, device=points_f.device)
    return torch.cat(nearest_dist), torch.cat(nearest)


def superpoint_patches(points_f: torch.Tensor, points_c: torch.Tensor, max_points: int,
                       min_points: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest-superpoint partition of the fine points into bounded patches.

    Every fine point goes to its nearest superpoint; each patch keeps its ``max_points``
    nearest members, nearest first.

    Args:
        points_f: (N_f, 3) fine points.
        points_c: (N_c, 3) superpoints.
        max_points: points kept per patch.
        min_points: patches with fewer assigned points are masked out.

    Returns:
        patch_indices: (N_c, max_points) long into points_f, padded with N_f.
        patch_mask: (N_c,) bool, False where the patch has < min_points points.
    """
    if points_f.dim() != 2 or points_f.shape[1] != 3 or points_c.dim() != 2 or points_c.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got fine {tuple(points_f.shape)} and "
                         f"coarse {tuple(points_c.shape)}")
    if points_c.shape[0] == 0:
        raise ValueError("no superpoints")
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    num_f, num_c = points_f.shape[0], points_c.shape[0]
    device = points_f.device
    dist, owner = _nearest_superpoint(points_f, points_c)                     # (N_f,), (N_f,)

    # Sort by (owner, distance): stable sort on distance, then stable sort on owner.
    order = torch.sort(dist, stable=True).indices
    order = order[torch.sort(owner[order], stable=True).indices]
    counts = torch.bincount(owner, minlength=num_c)                            # (N_c,)
    starts = torch.cumsum(counts, 0) - counts
    sorted_owner = owner[order]
    rank = torch.arange(num_f, device=device) - starts[sorted_owner]           # within patch
    keep = rank < max_points
    patch_indices = torch.full((num_c, max_points), num_f, dtype=torch.long, device=device)
    patch_indices[sorted_owner[keep], rank[keep]] = order[keep]
    patch_mask = counts >= min_points
    return patch_indices, patch_mask


