"""Coarse and fine matching on hand-made features, and PnP-RANSAC on synthetic data."""
import dataclasses

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from a2si_core.config import MatchingConfig, PnPConfig
from a2si_core.geometry import invert_transform, make_transform, project, transform_points
from a2si_core.geometry import rotation_error_deg, translation_error
from a2si_core.model.matching import (CoarseMatches, coarse_matching, fine_matching,
                                      mutual_topk_mask, patch_pixel_indices)
from a2si_core.pnp import solve_pnp


def test_mutual_topk_mask():
    sim = torch.tensor([[0.9, 0.1, 0.0],
                        [0.8, 0.2, 0.1],
                        [0.0, 0.3, 0.7]])
    mask = mutual_topk_mask(sim, 1)
    # row 1's best is column 0, but column 0's best is row 0: not mutual
    assert mask.nonzero().tolist() == [[0, 0], [2, 2]]
    assert mutual_topk_mask(sim, 2)[1, 0]


def _onehot(idx, dim=8):
    return F.one_hot(torch.tensor(idx), dim).float()


def test_coarse_matching_finds_the_permutation_and_respects_masks():
    img = _onehot([0, 1, 2, 3, 4])
    perm = [3, 0, 4, 1, 2]                      # superpoint j carries image feature perm[j]
    pcd = _onehot(perm)
    cfg = MatchingConfig(coarse_topk=1, coarse_max_distance=0.5, coarse_fallback=0)
    m = coarse_matching(img, pcd, torch.ones(5, dtype=torch.bool), cfg)
    pairs = sorted(zip(m.img_indices.tolist(), m.pcd_indices.tolist()))
    assert pairs == sorted((perm[j], j) for j in range(5))
    assert torch.allclose(m.scores, torch.ones(len(pairs)))

    mask = torch.tensor([True, False, True, True, True])
    m = coarse_matching(img, pcd, mask, cfg)
    assert 1 not in m.pcd_indices.tolist() and len(m.pcd_indices) == 4


def test_coarse_threshold_and_fallback():
    img = F.normalize(torch.tensor([[1.0, 0.0], [0.0, 1.0]]), dim=1)
    pcd = F.normalize(torch.tensor([[1.0, 0.05], [1.0, 1.0]]), dim=1)
    # pair (0,0) is close (distance ~0.05); (1,1) is at distance ~0.77 > 0.5
    cfg = MatchingConfig(coarse_topk=1, coarse_max_distance=0.5, coarse_fallback=1)
    m = coarse_matching(img, pcd, torch.ones(2, dtype=torch.bool), cfg)
    assert list(zip(m.img_indices.tolist(), m.pcd_indices.tolist())) == [(0, 0)]
    # orthogonal features: nothing passes the threshold, the fallback keeps the best ones
    img = _onehot([0, 1, 2])
    pcd = _onehot([3, 4, 5])
    cfg = MatchingConfig(coarse_topk=3, coarse_max_distance=0.75, coarse_fallback=4)
    m = coarse_matching(img, pcd, torch.ones(3, dtype=torch.bool), cfg)
    assert len(m.img_indices) == 4
    cfg = dataclasses.replace(cfg, coarse_fallback=0)
    assert len(coarse_matching(img, pcd, torch.ones(3, dtype=torch.bool), cfg).img_indices) == 0


def test_patch_pixel_indices():
    boxes = torch.tensor([[0, 0, 8, 4], [4, 4, 8, 8]])
    idx, mask = patch_pixel_indices(boxes, (4, 4), fine_stride=2, pixel_stride=1)
    assert idx.shape == (2, 8) and mask.sum(1).tolist() == [8, 4]
    assert idx[1, :4].tolist() == [2 * 4 + 2, 2 * 4 + 3, 3 * 4 + 2, 3 * 4 + 3]
    assert torch.all(idx[1, 4:] == 16)
    idx2, mask2 = patch_pixel_indices(boxes, (4, 4), fine_stride=2, pixel_stride=2)
    assert mask2.sum(1).tolist() == [2, 1]


def test_fine_matching_on_hand_made_features():
    dim = 16
    # fine map of 4x4 = 16 cells, all distinct directions; points 0..5 copy cells 5, 6, 9,
    # 10, 0, 15. Patch 0 covers cells {0,1,4,5}; patch 1 covers {5,6,9,10}.
    pix_feats = torch.eye(dim)
    owners = [5, 6, 9, 10, 0, 15]
    pts_feats = pix_feats[owners].clone()
    pix_idx = torch.tensor([[0, 1, 4, 5], [5, 6, 9, 10]])
    pix_mask = torch.ones(2, 4, dtype=torch.bool)
    n_f = len(owners)
    # superpoint 0 holds points 0..3 (+ pad), superpoint 1 holds 4, 5 and point 0 again
    pcd_patches = torch.tensor([[0, 1, 2, 3], [4, 5, 0, n_f]])
    cfg = MatchingConfig(fine_topk=1, fine_min_similarity=0.75)
    coarse = CoarseMatches(torch.tensor([1, 0, 0]), torch.tensor([0, 1, 0]), torch.ones(3))
    m = fine_matching(pix_feats, pts_feats, pix_idx, pix_mask, pcd_patches, coarse, cfg)
    got = sorted(zip(m.pixel_indices.tolist(), m.point_indices.tolist()))
    # (1,0): 4 exact pairs; (0,1): cells 0 and 5 meet points 4 and 0; (0,0): cell 5 meets
    # point 0 again -> deduplicated
    assert got == sorted({(5, 0), (6, 1), (9, 2), (10, 3), (0, 4)})
    assert torch.allclose(m.scores, torch.ones(len(got)))
    # threshold: with noisy copies below 0.75 nothing is kept
    cfg_hi = dataclasses.replace(cfg, fine_min_similarity=1.01)
    assert len(fine_matching(pix_feats, pts_feats, pix_idx, pix_mask, pcd_patches, coarse,
                             cfg_hi).scores) == 0


def test_fine_matching_with_no_coarse_matches():
    empty = torch.zeros(0, dtype=torch.long)
    m = fine_matching(torch.eye(4), torch.eye(4), torch.zeros(1, 4, dtype=torch.long),
                      torch.ones(1, 4, dtype=torch.bool), torch.zeros(1, 4, dtype=torch.long),
                      CoarseMatches(empty, empty, torch.zeros(0)), MatchingConfig())
    assert m.pixel_indices.numel() == 0


def _pnp_problem(outlier_fraction, n=300, seed=0):
    rng = np.random.default_rng(seed)
    K = np.array([[320.0, 0, 160], [0, 320, 120], [0, 0, 1]])
    T = make_transform(cv2.Rodrigues(np.array([0.2, -0.3, 0.1]))[0], [0.3, -0.1, 0.5])
    cam = rng.uniform([-1.5, -1, 2], [1.5, 1, 5], (n, 3))
    uv, _ = project(K, cam)
    uv += rng.normal(0, 0.5, uv.shape)
    bad = rng.random(n) < outlier_fraction
    uv[bad] = rng.uniform([0, 0], [320, 240], (bad.sum(), 2))
    return uv, transform_points(invert_transform(T), cam), K, T, bad


@pytest.mark.parametrize("method", ["p3p", "usac_magsac"])
def test_pnp_recovers_pose_with_half_outliers(method):
    uv, pts, K, T, bad = _pnp_problem(0.5)
    res = solve_pnp(uv, pts, K, PnPConfig(method=method))
    assert res.registered and res.reason == ""
    assert rotation_error_deg(res.T_cam_from_cloud[:3, :3], T[:3, :3]) < 0.5
    assert translation_error(res.T_cam_from_cloud[:3, 3], T[:3, 3]) < 0.02
    assert res.inliers[~bad].mean() > 0.95 and res.inliers[bad].mean() < 0.1


def test_pnp_robust_refinement_averages_out_scattered_matches():
    """Learned matches scatter pixels around the truth: RANSAC's pose at a tight threshold
    drifts, the robust fit over all matches lands closer (mean over a few problems)."""
    errs = {"none": [], "cauchy": []}
    for seed in range(4):
        rng = np.random.default_rng(100 + seed)
        uv, pts, K, T, bad = _pnp_problem(0.6, n=600, seed=seed)
        uv[~bad] += rng.normal(0, 5.0, ((~bad).sum(), 2))
        for refine in errs:
            cv2.setRNGSeed(seed)
            res = solve_pnp(uv, pts, K, PnPConfig(iterations=1000, reprojection_error=4.0,
                                                  refine=refine))
            assert res.registered
            errs[refine].append(translation_error(res.T_cam_from_cloud[:3, 3], T[:3, 3]))
            if refine == "cauchy":   # the mask is recomputed at the refined pose
                assert res.inliers[~bad].mean() > 0.2 and res.inliers[bad].mean() < 0.02
    assert np.mean(errs["cauchy"]) < 0.7 * np.mean(errs["none"]), errs
    with pytest.raises(ValueError, match="unknown PnP refinement"):
        solve_pnp(uv, pts, K, PnPConfig(refine="huber"))


def test_pnp_too_few_is_not_registered():
    uv, pts, K, _, _ = _pnp_problem(0.0, n=5)
    res = solve_pnp(uv, pts, K, PnPConfig())
    assert not res.registered and "too few correspondences" in res.reason
    assert np.array_equal(res.T_cam_from_cloud, np.eye(4)) and res.inliers.shape == (5,)
    res = solve_pnp(np.zeros((0, 2)), np.zeros((0, 3)), K, PnPConfig())
    assert not res.registered


def test_pnp_pure_noise_is_not_registered_with_enough_inliers_required():
    uv, pts, K, _, _ = _pnp_problem(1.0, n=200)
    res = solve_pnp(uv, pts, K, PnPConfig(min_inliers=60, iterations=2000))
    assert not res.registered and res.reason


def _reference_fine_matching(img_f, pcd_f, pix_idx, pix_mask, pcd_patches, coarse, cfg):
    """Per pair, plain loops: mutual top-k over the real entries only, threshold, dedup."""
    best = {}
    for i, p in zip(coarse.img_indices.tolist(), coarse.pcd_indices.tolist()):
        pix = pix_idx[i][pix_mask[i]]
        pts = pcd_patches[p][pcd_patches[p] < pcd_f.shape[0]]
        sim = img_f[pix] @ pcd_f[pts].T
        keep = mutual_topk_mask(sim, cfg.fine_topk) & (sim > cfg.fine_min_similarity)
        for a, b in torch.nonzero(keep).tolist():
            key = (int(pix[a]), int(pts[b]))
            best[key] = max(best.get(key, -9.0), float(sim[a, b]))
    return best


@pytest.mark.parametrize("threshold", [-1.0, 0.0, 0.3])
def test_fine_matching_equals_a_per_pair_reference(threshold):
    """Batched fine matching (padding, -inf masking only below 0, top-1 by max) = plain loops."""
    torch.manual_seed(7)
    dim, n_pix, n_pts = 8, 60, 40
    img_f = F.normalize(torch.randn(n_pix, dim), dim=1)
    pcd_f = F.normalize(torch.randn(n_pts, dim), dim=1)
    counts = [5, 12, 20, 3]                                  # patches of unequal pixel counts
    pix_idx = torch.full((4, 20), n_pix, dtype=torch.long)
    pix_mask = torch.zeros(4, 20, dtype=torch.bool)
    for r, c in enumerate(counts):
        pix_idx[r, :c] = torch.randperm(n_pix)[:c]
        pix_mask[r, :c] = True
    pcd_patches = torch.full((3, 10), n_pts, dtype=torch.long)
    for r, c in enumerate([10, 4, 7]):
        pcd_patches[r, :c] = torch.randperm(n_pts)[:c]
    coarse = CoarseMatches(torch.tensor([0, 1, 2, 3, 2, 1]), torch.tensor([0, 1, 2, 0, 1, 2]),
                           torch.ones(6))
    for topk in (1, 2):
        cfg = MatchingConfig(fine_topk=topk, fine_min_similarity=threshold, fine_batch=4)
        m = fine_matching(img_f, pcd_f, pix_idx, pix_mask, pcd_patches, coarse, cfg)
        ref = _reference_fine_matching(img_f, pcd_f, pix_idx, pix_mask, pcd_patches, coarse, cfg)
        got = {(a, b): s for a, b, s in zip(m.pixel_indices.tolist(), m.point_indices.tolist(),
                                           m.scores.tolist())}
        assert len(got) == m.scores.numel() and got.keys() == ref.keys() and ref
        assert all(abs(got[k] - ref[k]) < 1e-6 for k in ref)
        assert (m.pixel_indices < n_pix).all() and (m.point_indices < n_pts).all()
