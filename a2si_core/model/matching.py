"""Coarse patch matching and fine pixel-to-point matching (2D3D-MATR's procedure).

Coarse: feature distance ``sqrt(2 - 2 cos)`` between L2-normalised image patch and superpoint
features; a pair is a candidate when each is among the other's ``coarse_topk`` nearest
(mutual top-k); candidates within ``coarse_max_distance`` are kept, and when fewer than
``coarse_fallback`` survive, the ``coarse_fallback`` closest candidates are kept instead, so a
hard scene still yields enough pairs for PnP.

Fine: inside every matched (image patch, superpoint patch) pair, cosine similarity between the
patch's fine-map pixels (every ``fine_pixel_stride``-th fine-map cell) and the patch's points;
mutual top-k (``fine_topk``) with similarity above ``fine_min_similarity``; a pixel-point pair
found through several overlapping patch pairs (the image levels overlap) is kept once, with its
best score.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from a2si_core.config import MatchingConfig
from a2si_core.model.point_backbone import gather_rows


@dataclass
class CoarseMatches:
    """Matched (image patch, superpoint) pairs with their cosine similarity."""
    img_indices: torch.Tensor   # (K,) long, into the concatenated image patches
    pcd_indices: torch.Tensor   # (K,) long, into the superpoints
    scores: torch.Tensor        # (K,) cosine similarity of the pair


@dataclass
class FineMatches:
    """Matched (fine-map pixel, fine point) pairs, with their cosine similarity and the coarse
    pair each came from."""
    pixel_indices: torch.Tensor  # (F,) long, into the flattened fine map (row * W_f + col)
    point_indices: torch.Tensor  # (F,) long, into the fine points
    scores: torch.Tensor         # (F,) cosine similarity
    pair_indices: torch.Tensor   # (F,) long, into the coarse matches: the patch pair it came from


def mutual_topk_mask(similarity: torch.Tensor, k: int) -> torch.Tensor:
    """(A, B) similarity -> (A, B) bool: (a, b) is in a's top-k row and b's top-k column."""
    a, b = similarity.shape
    row = torch.zeros_like(similarity, dtype=torch.bool)
    col = torch.zeros_like(similarity, dtype=torch.bool)
    row.scatter_(1, similarity.topk(min(k, b), dim=1).indices, True)
    col.scatter_(0, similarity.topk(min(k, a), dim=0).indices, True)
    return row & col


def coarse_matching(img_feats: torch.Tensor, pcd_feats: torch.Tensor, pcd_mask: torch.Tensor,
                    cfg: MatchingConfig, img_mask: torch.Tensor | None = None) -> CoarseMatches:
    """Mutual top-k patch matching with a distance threshold and a fallback count.

    Args:
        img_feats: (M, C) L2-normalised image patch features.
        pcd_feats: (N, C) L2-normalised superpoint features.
        pcd_mask: (N,) bool, superpoints whose patch is usable.
        cfg: MatchingConfig.
        img_mask: (M,) bool or None (all usable).

    Returns:
        CoarseMatches with K pairs, best first.
    """
    device = img_feats.device
    empty = torch.zeros(0, dtype=torch.long, device=device)
    if img_mask is None:
        img_mask = torch.ones(img_feats.shape[0], dtype=torch.bool, device=device)
    img_valid = torch.nonzero(img_mask).squeeze(1)
    pcd_valid = torch.nonzero(pcd_mask).squeeze(1)
    if img_valid.numel() == 0 or pcd_valid.numel() == 0:
        return CoarseMatches(empty, empty, img_feats.new_zeros(0))
    similarity = img_feats[img_valid] @ pcd_feats[pcd_valid].T              # (M', N')
    candidates = mutual_topk_mask(similarity, cfg.coarse_topk)
    ii, jj = torch.nonzero(candidates, as_tuple=True)
    sims = similarity[ii, jj]
    distance = torch.sqrt((2.0 - 2.0 * sims).clamp_min(0.0))
    order = torch.argsort(distance)
    ii, jj, sims, distance = ii[order], jj[order], sims[order], distance[order]
    keep = distance <= cfg.coarse_max_distance
    if int(keep.sum()) < cfg.coarse_fallback:
        keep = torch.arange(ii.numel(), device=device) < cfg.coarse_fallback
    return CoarseMatches(img_valid[ii[keep]], pcd_valid[jj[keep]], sims[keep])


def patch_pixel_indices(boxes: torch.Tensor, fine_shape: tuple[int, int], fine_stride: int,
                        pixel_stride: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Fine-map cells inside every image patch, padded.

    Args:
        boxes: (M, 4) long pixel boxes (u0, v0, u1, v1), half-open, at the network input.
        fine_shape: (H_f, W_f) of the fine map.
        fine_stride: network-input pixels per fine-map cell.
        pixel_stride: keep every n-th fine-map cell along both axes.

    Returns:
        indices: (M, P) long into the flattened fine map, padded with H_f * W_f.
        mask: (M, P) bool, True for real entries.
    """
    h_f, w_f = fine_shape
    cells = []
    for u0, v0, u1, v1 in boxes.tolist():
        rows = torch.arange(v0 // fine_stride, -(-v1 // fine_stride), pixel_stride)
        cols = torch.arange(u0 // fine_stride, -(-u1 // fine_stride), pixel_stride)
        rows, cols = rows[rows < h_f], cols[cols < w_f]
        cells.append((rows[:, None] * w_f + cols[None, :]).reshape(-1))
    width = max(c.numel() for c in cells)
    indices = torch.full((len(cells), width), h_f * w_f, dtype=torch.long)
    mask = torch.zeros((len(cells), width), dtype=torch.bool)
    for i, c in enumerate(cells):
        indices[i, :c.numel()] = c
        mask[i, :c.numel()] = True
    return indices.to(boxes.device), mask.to(boxes.device)


def fine_matching(img_feats_f: torch.Tensor, pcd_feats_f: torch.Tensor,
                  img_patch_pixels: torch.Tensor, img_patch_pixel_mask: torch.Tensor,
                  pcd_patch_indices: torch.Tensor, coarse: CoarseMatches,
                  cfg: MatchingConfig) -> FineMatches:
    """Pixel-to-point matching inside the coarse-matched patch pairs.

    Args:
        img_feats_f: (H_f * W_f, C) L2-normalised fine pixel features.
        pcd_feats_f: (N_f, C) L2-normalised fine point features.
        img_patch_pixels: (M, P_i) long fine-map cells of each image patch, padded with H_f*W_f.
        img_patch_pixel_mask: (M, P_i) bool.
        pcd_patch_indices: (N_c, P_p) long fine points of each superpoint, padded with N_f.
        coarse: the coarse matches.
        cfg: MatchingConfig.

    Returns:
        FineMatches, deduplicated, best first; ``pair_indices`` index ``coarse``'s pairs.
    """
    device = img_feats_f.device
    num_points = pcd_feats_f.shape[0]
    # One padding row each: padded entries gather a zero feature and are masked below.
    img_pad = torch.cat([img_feats_f, img_feats_f.new_zeros(1, img_feats_f.shape[1])])
    pcd_pad = torch.cat([pcd_feats_f, pcd_feats_f.new_zeros(1, pcd_feats_f.shape[1])])
    # Pairs sorted by pixel count, and each chunk cut to its own widest patch: the image
    # levels' patches differ in size by 4x per level, so padding to the global widest wastes.
    pixel_counts = img_patch_pixel_mask.sum(dim=1)                       # (M,)
    order = torch.argsort(pixel_counts[coarse.img_indices], stable=True)
    img_order, pcd_order = coarse.img_indices[order], coarse.pcd_indices[order]
    pix_all, pts_all, score_all, pair_all = [], [], [], []
    for start in range(0, img_order.numel(), cfg.fine_batch):
        img_idx = img_order[start:start + cfg.fine_batch]
        pcd_idx = pcd_order[start:start + cfg.fine_batch]
        width = int(pixel_counts[img_idx].max())
        pix = img_patch_pixels[img_idx, :width]                          # (B, P_i)
        pix_mask = img_patch_pixel_mask[img_idx, :width]                 # (B, P_i)
        pts = pcd_patch_indices[pcd_idx]                                 # (B, P_p)
        pts_mask = pts < num_points
        sim = torch.bmm(gather_rows(img_pad, pix),
                        gather_rows(pcd_pad, pts).transpose(1, 2))       # (B, P_i, P_p)
        if cfg.fine_min_similarity < 0.0:
            # Padded rows and columns (zero features, similarity 0) could pass a negative
            # threshold: give them -inf. With a threshold >= 0 they can neither pass it nor
            # displace a match that passes it, so the masking is skipped.
            sim.masked_fill_(~pix_mask[:, :, None], float("-inf"))
            sim.masked_fill_(~pts_mask[:, None, :], float("-inf"))
        keep = _batched_mutual_topk(sim, cfg.fine_topk) & (sim > cfg.fine_min_similarity)
        b, i, j = torch.nonzero(keep, as_tuple=True)
        pix_all.append(pix[b, i])
        pts_all.append(pts[b, j])
        score_all.append(sim[b, i, j])
        pair_all.append(order[start:start + cfg.fine_batch][b])
    if not pix_all:
        empty = torch.zeros(0, dtype=torch.long, device=device)
        return FineMatches(empty, empty, img_feats_f.new_zeros(0), empty)
    pix, pts, scores = torch.cat(pix_all), torch.cat(pts_all), torch.cat(score_all)
    pairs = torch.cat(pair_all)
    # Dedup: best score first, then the first occurrence of each (pixel, point) key survives
    # (with the patch pair of its best score).
    by_score = torch.argsort(scores, descending=True)
    pix, pts, scores, pairs = pix[by_score], pts[by_score], scores[by_score], pairs[by_score]
    key = pix * (num_points + 1) + pts
    unique, inverse = torch.unique(key, return_inverse=True)
    first = torch.full((unique.numel(),), key.numel(), dtype=torch.long, device=device)
    first.scatter_reduce_(0, inverse, torch.arange(key.numel(), device=device), reduce="amin")
    first = torch.sort(first).values
    return FineMatches(pix[first], pts[first], scores[first], pairs[first])


def _batched_mutual_topk(sim: torch.Tensor, k: int) -> torch.Tensor:
    """(B, A, C) -> (B, A, C) bool mutual top-k within every batch entry."""
    _, a, c = sim.shape
    if k == 1:
        # Equality with the max is ~2x cheaper than topk(1) (a max over the middle dimension
        # vectorises, an arg-reduction does not); it differs only on exact ties of two
        # similarities, where it keeps both.
        return (sim == sim.amax(dim=2, keepdim=True)).logical_and_(sim == sim.amax(dim=1, keepdim=True))
    row = torch.zeros_like(sim, dtype=torch.bool)
    col = torch.zeros_like(sim, dtype=torch.bool)
    row.scatter_(2, sim.topk(min(k, c), dim=2).indices, True)
    col.scatter_(1, sim.topk(min(k, a), dim=1).indices, True)
    return row.logical_and_(col)
