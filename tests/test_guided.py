"""Guided re-matching after PnP (a2si_core/guided.py) on features whose true matches are known."""
import dataclasses

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from a2si_core.config import PnPConfig, make_config
from a2si_core.geometry import is_rigid, make_transform, project, transform_points
from a2si_core.guided import refine_pose_guided
from a2si_core.metrics import registration_rmse
from a2si_core.registrar import Registrar

HF, WF, STRIDE, C = 60, 80, 2, 32            # fine map of a 120x160 network input
K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])
T_GT = make_transform(cv2.Rodrigues(np.array([0.02, -0.05, 0.01]))[0], [0.05, -0.02, 0.1])
# ~10 cm and 2 degrees off: the kind of near miss PnP leaves on unseen rooms
T_NEAR_MISS = (make_transform(cv2.Rodrigues(np.array([0.0, 0.035, 0.0]))[0], [0.08, 0.0, 0.05])
               @ T_GT)


def _scene(seed=0):
    """Random unit features per fine cell; each point's feature is the one of the cell the GT
    pose projects it into (plus noise), so the GT is the only pose that explains them."""
    rng = np.random.default_rng(seed)
    img_f = F.normalize(torch.from_numpy(rng.normal(size=(C, HF, WF))).float(), dim=0)
    rows, cols = np.mgrid[0:HF, 0:WF]
    cells_uv = np.stack([cols, rows], -1).reshape(-1, 2)
    coords = torch.from_numpy((cells_uv + 0.5) * STRIDE - 0.5).float()      # cell centres
    uv = rng.uniform([5, 5], [155, 115], size=(800, 2))
    z = rng.uniform(1.5, 3.0, size=800)
    cam = np.stack([(uv[:, 0] - K[0, 2]) * z / K[0, 0], (uv[:, 1] - K[1, 2]) * z / K[1, 1], z], 1)
    points = transform_points(np.linalg.inv(T_GT), cam)
    uv_gt, _ = project(K, cam)
    cells = (np.floor((uv_gt[:, 1] + 0.5) / STRIDE) * WF
             + np.floor((uv_gt[:, 0] + 0.5) / STRIDE)).astype(int)
    noise = 0.1 * torch.from_numpy(rng.normal(size=(800, C))).float()
    pcd_f = img_f.reshape(C, -1).T[torch.from_numpy(cells)] + noise
    return img_f, coords, F.normalize(pcd_f, dim=1), torch.from_numpy(points).float()


def test_guided_refinement_walks_a_perturbed_pose_in():
    img_f, coords, pcd_f, points = _scene()
    T0 = T_NEAR_MISS
    pts = points.double().numpy()
    before = registration_rmse(pts, T0, T_GT)
    cfg = PnPConfig(guided=True, guided_max_points=0)
    T, used = refine_pose_guided(T0, img_f, coords, pcd_f, points, K, STRIDE, cfg)
    after = registration_rmse(pts, T, T_GT)
    assert is_rigid(T)
    assert before > 0.1 and after < 0.02, (before, after)
    assert used > 600                         # nearly every point re-matched at the end


def test_guided_refinement_keeps_the_pose_when_nothing_matches():
    img_f, coords, pcd_f, points = _scene()
    T0 = make_transform(np.eye(3), [0.05, 0.0, 0.0]) @ T_GT
    cfg = PnPConfig(guided=True, guided_min_similarity=1.01)   # cosine never reaches it
    T, used = refine_pose_guided(T0, img_f, coords, pcd_f, points, K, STRIDE, cfg)
    assert used == 0 and np.array_equal(T, T0)


def test_registrar_runs_the_guided_step_only_when_configured():
    cfg = make_config("live", "M8")
    reg = Registrar.from_config(cfg)
    rng = np.random.default_rng(1)
    image = rng.integers(0, 255, size=(240, 320, 3), dtype=np.uint8)
    cloud = rng.uniform([-1, -1, 1.5], [1, 1, 3], size=(3000, 3)).astype(np.float32)
    K_img = np.array([[260.0, 0, 159.5], [0, 260.0, 119.5], [0, 0, 1]])
    # Random weights: every fine match kept, and PnP with a 1000-pixel threshold "registers"
    # them, so the guided step gets a pose to start from.
    every_match = dataclasses.replace(cfg.matching, fine_min_similarity=-1.0)
    cfg = dataclasses.replace(cfg, matching=every_match)
    loose = dataclasses.replace(cfg.pnp, reprojection_error=1000.0, min_inliers=4)
    reg.cfg = dataclasses.replace(cfg, pnp=loose)
    assert "guided" not in reg.register(image, K_img, cloud).timings_ms
    reg.cfg = dataclasses.replace(cfg, pnp=dataclasses.replace(loose, guided=True))
    res = reg.register(image, K_img, cloud)
    assert res.registered and "guided" in res.timings_ms and is_rigid(res.T_cam_from_cloud)
    assert res.num_inliers == int(res.inliers.sum())


def test_visibility_test_ignores_points_hidden_behind_the_front_surface():
    """A second surface 1 m behind the first, seen through it by the projection, whose points
    carry the features of cells 5 to the right (what a hidden surface's features are to the
    image: unrelated to where it projects): with the z-buffer it cannot pull the pose."""
    img_f, coords, pcd_f, points = _scene()
    cam = transform_points(T_GT, points.double().numpy())
    hidden_cam = cam * ((cam[:, 2] + 1.0) / cam[:, 2])[:, None]        # same rays, 1 m deeper
    hidden = torch.from_numpy(transform_points(np.linalg.inv(T_GT), hidden_cam)).float()
    uv, _ = project(K, hidden_cam)
    cells = (np.floor((uv[:, 1] + 0.5) / STRIDE) * WF
             + np.clip(np.floor((uv[:, 0] + 0.5) / STRIDE) + 5, 0, WF - 1)).astype(int)
    hidden_f = img_f.reshape(C, -1).T[torch.from_numpy(cells)]
    all_points, all_f = torch.cat([points, hidden]), torch.cat([pcd_f, hidden_f])
    T0 = make_transform(np.eye(3), [0.03, 0.0, 0.0]) @ T_GT
    pts = points.double().numpy()
    errors = {}
    for margin in (0.0, 0.1):
        cfg = PnPConfig(guided=True, guided_visibility_margin=margin)
        T, _ = refine_pose_guided(T0, img_f, coords, all_f, all_points, K, STRIDE, cfg)
        errors[margin] = registration_rmse(pts, T, T_GT)
    assert errors[0.1] < 0.02 and errors[0.0] > 2 * errors[0.1], errors


def test_sampled_wide_windows_still_walk_the_pose_in_and_bad_sides_are_named():
    img_f, coords, pcd_f, points = _scene()
    T0 = T_NEAR_MISS
    cfg = PnPConfig(guided=True, guided_radii=(16, 12, 8, 6, 4, 3, 2, 1), guided_window_side=9)
    T, _ = refine_pose_guided(T0, img_f, coords, pcd_f, points, K, STRIDE, cfg)
    assert registration_rmse(points.double().numpy(), T, T_GT) < 0.02
    with pytest.raises(ValueError, match="guided_window_side"):
        refine_pose_guided(T0, img_f, coords, pcd_f, points, K, STRIDE,
                           PnPConfig(guided=True, guided_window_side=2))


def test_a_point_budget_re_matches_a_fixed_subset():
    img_f, coords, pcd_f, points = _scene()
    T0 = T_NEAR_MISS
    cfg = PnPConfig(guided=True, guided_max_points=300)
    T, used = refine_pose_guided(T0, img_f, coords, pcd_f, points, K, STRIDE, cfg)
    T2, _ = refine_pose_guided(T0, img_f, coords, pcd_f, points, K, STRIDE, cfg)
    assert 200 < used <= 300 and np.array_equal(T, T2)
    assert registration_rmse(points.double().numpy(), T, T_GT) < 0.02


def test_the_refit_jacobian_is_the_residuals_derivative():
    """The robust refit's analytic Jacobian against scipy's finite differences, including a
    point behind the camera (clamped depth: zero derivative in depth)."""
    from scipy.optimize._numdiff import approx_derivative

    from a2si_core.pnp import reprojection_jacobian, reprojection_residuals
    rng = np.random.default_rng(0)
    points = np.vstack([rng.uniform(-1, 1, (40, 3)) + [0, 0, 3], [[0.0, 0.0, -5.0]]])
    pixels = rng.uniform(0, 300, (41, 2))
    K = np.array([[260.0, 0, 160], [0, 260.0, 120], [0, 0, 1]])
    x = np.array([0.1, -0.2, 0.3, 0.05, 0.1, -0.2])
    numeric = approx_derivative(reprojection_residuals, x, method="3-point",
                                args=(pixels, points, K))
    analytic = reprojection_jacobian(x, pixels, points, K)
    assert np.abs(analytic - numeric).max() < 1e-5 * np.abs(numeric).max()



def test_the_refit_jacobian_is_the_einsum_it_replaced():
    """The matrix-product form of d cam / d rvec equals the einsum it replaced (speed only)."""
    import cv2

    from a2si_core.pnp import reprojection_jacobian
    rng = np.random.default_rng(2)
    points = rng.uniform(-1, 1, (500, 3)) + [0, 0, 3]
    pixels = rng.uniform(0, 300, (500, 2))
    K = np.array([[260.0, 0, 160], [0, 260.0, 120], [0, 0, 1]])
    x = np.array([0.3, -0.2, 0.1, 0.05, 0.1, -0.2])
    R, dR = cv2.Rodrigues(x[:3])
    cam = points @ R.T + x[3:]
    d_rot = np.einsum("kij,nj->nik", dR.reshape(3, 3, 3), points)       # (n, 3, 3)
    du = K[0, 0] * (d_rot[:, 0] / cam[:, 2:] - (cam[:, 0] / cam[:, 2] ** 2)[:, None] * d_rot[:, 2])
    J = reprojection_jacobian(x, pixels, points, K)
    np.testing.assert_allclose(J[:500, :3], du, rtol=1e-12, atol=1e-9)
