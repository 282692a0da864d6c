"""Global matches and dense agreement (a2si_core.verification), and the registrar's choice
between the patch matches' pose and the global matches' pose, on hand-made features: every
fine point carries a random unit feature, and the image map holds, in each cell, the feature
of the front-most point the true pose projects there (the rest are noise)."""
import dataclasses
import types

import cv2
import pytest
import numpy as np
import torch

from a2si_core.config import make_config
from a2si_core.geometry import make_transform, project, transform_points
from a2si_core.pose_solver import PoseSolver
from a2si_core.registrar import Registrar
from a2si_core.tracking import TrackingConfig
from a2si_core.verification import dense_agreement, global_matches

H_F, W_F, STRIDE, C = 60, 80, 4, 32          # fine map of a 240x320 network input
K_NET = np.array([[260.0, 0.0, 159.5], [0.0, 260.0, 119.5], [0.0, 0.0, 1.0]])
T_TRUE = make_transform(cv2.Rodrigues(np.array([0.1, -0.2, 0.05]))[0], [0.1, 0.0, 2.5])


def _scene(seed=0):
    """Fine points on a plane in front of the camera, their features, and an image map that
    holds them where T_TRUE projects them."""
    rng = np.random.default_rng(seed)
    cam = np.stack([rng.uniform(-1.1, 1.1, 1500), rng.uniform(-0.8, 0.8, 1500),
                    np.full(1500, 2.5) + rng.uniform(-0.05, 0.05, 1500)], 1)
    points = transform_points(np.linalg.inv(T_TRUE), cam)
    feats = torch.nn.functional.normalize(torch.randn(len(points), C, generator=torch.Generator().manual_seed(seed)), dim=1)
    img = torch.nn.functional.normalize(torch.randn(C, H_F, W_F, generator=torch.Generator().manual_seed(seed + 1)), dim=0)
    uv, z = project(K_NET, transform_points(T_TRUE, points))
    col, row = np.floor((uv + 0.5) / STRIDE).astype(int).T
    inside = (col >= 0) & (col < W_F) & (row >= 0) & (row < H_F) & (z > 0)
    img[:, row[inside], col[inside]] = feats[inside].T
    vs, us = np.mgrid[0:H_F, 0:W_F]
    coords = np.stack([us.ravel() * STRIDE + (STRIDE - 1) / 2, vs.ravel() * STRIDE + (STRIDE - 1) / 2], 1)
    return types.SimpleNamespace(img_feats_f=img, img_coords_f=torch.from_numpy(coords).float(),
                                 pcd_feats_f=feats, pcd_points_f=torch.from_numpy(points).float())


def _pnp_cfg(**kw):
    cfg = make_config("live", "M8").pnp
    return dataclasses.replace(cfg, refine="cauchy", iterations=1000, **kw)


def test_dense_agreement_is_highest_at_the_true_pose():
    o = _scene()
    cfg = _pnp_cfg()
    at_truth = dense_agreement(T_TRUE, o.img_feats_f, o.pcd_feats_f, o.pcd_points_f, K_NET, STRIDE, cfg)
    shifted = T_TRUE.copy()
    shifted[:3, 3] += [0.3, 0.0, 0.0]
    turned = make_transform(cv2.Rodrigues(np.array([0.0, 0.15, 0.0]))[0], [0, 0, 0]) @ T_TRUE
    assert at_truth > 0.7       # < 1: cells that two points share hold one of them
    for T in (shifted, turned):
        assert dense_agreement(T, o.img_feats_f, o.pcd_feats_f, o.pcd_points_f, K_NET, STRIDE,
                               cfg) < at_truth - 0.3


def test_dense_agreement_of_a_pose_that_shows_nothing_is_minus_one():
    o = _scene()
    behind = T_TRUE.copy()
    behind[2, 3] = -10.0
    assert dense_agreement(behind, o.img_feats_f, o.pcd_feats_f, o.pcd_points_f, K_NET, STRIDE,
                           _pnp_cfg()) == -1.0


def test_global_matches_find_the_projections_and_repeat():
    o = _scene()
    cfg = _pnp_cfg(global_points=500, global_cell_stride=1)
    pixels, points, scores = global_matches(o.img_feats_f, o.img_coords_f, o.pcd_feats_f,
                                            o.pcd_points_f, cfg)
    assert 100 < len(pixels) <= 500 and len(points) == len(scores) == len(pixels)
    uv, _ = project(K_NET, transform_points(T_TRUE, points))
    assert np.median(np.linalg.norm(uv - pixels, axis=1)) < STRIDE
    again = global_matches(o.img_feats_f, o.img_coords_f, o.pcd_feats_f, o.pcd_points_f, cfg)
    assert np.array_equal(again[0], pixels) and np.array_equal(again[1], points)


def _solver(cfg_pnp, prior_use="seed"):
    """The post-matching steps only: no network needed."""
    cfg = make_config("live", "M8")
    cfg = dataclasses.replace(cfg, pnp=cfg_pnp, image=dataclasses.replace(cfg.image, fine_stride=STRIDE))
    return PoseSolver(cfg, TrackingConfig(prior_use=prior_use))


def test_the_global_hypothesis_wins_over_a_look_alike_cluster():
    """The patch matches agree on a wrong pose (a dense look-alike cluster); the global matches
    on the true one: the kept pose is the true one, with its inliers among both sets."""
    from a2si_core.pnp import solve_pnp
    o = _scene()
    cfg = _pnp_cfg(global_hypothesis=True, global_points=800, guided=False)
    reg = _solver(cfg)
    wrong = make_transform(cv2.Rodrigues(np.array([0.0, 0.4, 0.0]))[0], [0.5, 0.0, 0.0]) @ T_TRUE
    pts = o.pcd_points_f.double().numpy()[:300]
    pix, _ = project(K_NET, transform_points(wrong, pts))
    patch = solve_pnp(pix, pts, K_NET, cfg)
    assert patch.registered
    pnp, pixels_all, points_all, _ = reg.with_global_hypothesis(
        patch, o, K_NET, pix, pts, np.ones(len(pts)), {})
    assert pnp.registered, pnp.reason
    assert np.linalg.norm(pnp.T_cam_from_cloud[:3, 3] - T_TRUE[:3, 3]) < 0.05
    assert len(pixels_all) > len(pix) and len(pnp.inliers) == len(pixels_all)
    assert not pnp.inliers[:len(pix)].any()          # the look-alike cluster is not inlying


def test_without_a_wrong_cluster_the_patch_pose_is_kept():
    """Both hypotheses right: the result is a right pose (the choice cannot make it worse)."""
    from a2si_core.pnp import solve_pnp
    o = _scene()
    cfg = _pnp_cfg(global_hypothesis=True, global_points=800, guided=False)
    reg = _solver(cfg)
    pts = o.pcd_points_f.double().numpy()[:300]
    pix, _ = project(K_NET, transform_points(T_TRUE, pts))
    patch = solve_pnp(pix, pts, K_NET, cfg)
    pnp, *_ = reg.with_global_hypothesis(patch, o, K_NET, pix, pts, np.ones(len(pts)), {})
    assert pnp.registered
    assert np.linalg.norm(pnp.T_cam_from_cloud[:3, 3] - T_TRUE[:3, 3]) < 0.02


def test_register_switches_the_second_hypothesis_per_call():
    """``register(global_hypothesis=...)`` overrides the config for one call (the map search's
    use); None follows ``pnp.global_hypothesis``. Random weights: only the path is checked."""
    cfg = make_config("live", "M8")
    cfg = dataclasses.replace(cfg, pnp=dataclasses.replace(cfg.pnp, global_hypothesis=True))
    reg = Registrar.from_config(cfg)
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (240, 320, 3), dtype=np.uint8)
    cloud = np.column_stack([rng.uniform(-1, 1, (4000, 2)), rng.uniform(2.0, 2.2, 4000)])
    K = np.array([[260.0, 0, 159.5], [0, 260.0, 119.5], [0, 0, 1]])
    assert "global" in reg.register(image, K, cloud).timings_ms
    assert "global" not in reg.register(image, K, cloud, global_hypothesis=False).timings_ms


def _look_alike(o, cfg, num_right=0):
    """Patch matches of which ``num_right`` agree with the true pose and 300 - num_right, a
    dense look-alike cluster, with a wrong one, and PnP over them."""
    from a2si_core.pnp import solve_pnp
    wrong = make_transform(cv2.Rodrigues(np.array([0.0, 0.4, 0.0]))[0], [0.5, 0.0, 0.0]) @ T_TRUE
    pts = o.pcd_points_f.double().numpy()[:300]
    pix = np.concatenate([project(K_NET, transform_points(T_TRUE, pts[:num_right]))[0],
                          project(K_NET, transform_points(wrong, pts[num_right:]))[0]])
    return pix, pts, solve_pnp(pix, pts, K_NET, cfg)


def _near_truth():
    """A prediction 8 cm and ~2 deg off the true pose (a constant-velocity prediction's error)."""
    turn = make_transform(cv2.Rodrigues(np.array([0.0, 0.03, 0.01]))[0], [0.06, -0.05, 0.02])
    return turn @ T_TRUE


def test_a_prior_hypothesis_wins_over_a_look_alike_cluster():
    """prior_use=hypothesis: a third of the patch matches are right, the rest a look-alike
    cluster PnP follows; the prediction, refined by guided re-matching, beats that pose by
    dense agreement; the whole-image hypothesis is not computed."""
    o = _scene()
    cfg = _pnp_cfg(global_hypothesis=True, guided=True, guided_max_points=0)
    reg = _solver(cfg, "hypothesis")
    pix, pts, patch = _look_alike(o, cfg, num_right=100)
    assert patch.registered and np.linalg.norm(patch.T_cam_from_cloud[:3, 3] - T_TRUE[:3, 3]) > 0.3
    timings = {}
    pnp, seeding, pixels, points, _ = reg.solve(o, K_NET, pix, pts, np.ones(len(pts)),
                                                _near_truth(), True, timings)
    assert not seeding.use_prior                     # the matches disagree with the prior
    assert "global" not in timings and "verify" in timings
    assert len(pixels) == len(pix)                   # no whole-image correspondences added
    assert pnp.registered, pnp.reason
    assert np.linalg.norm(pnp.T_cam_from_cloud[:3, 3] - T_TRUE[:3, 3]) < 0.02
    assert pnp.inliers[:100].all() and not pnp.inliers[100:].any()
    # the same frame with "seed" keeps today's path: the whole-image hypothesis runs
    reg = _solver(cfg)
    timings = {}
    reg.solve(o, K_NET, pix, pts, np.ones(len(pts)), _near_truth(), True, timings)
    assert "global" in timings


def test_direct_prior_use_refines_the_prediction_without_pnp():
    """prior_use=direct: correspondences that agree with the true pose; a prediction off by
    8 cm is refined by guided re-matching and kept, no RANSAC runs; a prediction the refined
    pose of which the matches do not agree with falls back to PnP."""
    o = _scene()
    cfg = _pnp_cfg(global_hypothesis=True, guided=True, guided_max_points=0)
    reg = _solver(cfg, "direct")
    pts = o.pcd_points_f.double().numpy()[:300]
    pix, _ = project(K_NET, transform_points(T_TRUE, pts))
    timings = {}
    pnp, seeding, *_ = reg.solve(o, K_NET, pix, pts, np.ones(len(pts)), _near_truth(), True,
                                 timings)
    assert pnp.registered and seeding.iterations == 0 and seeding.use_prior
    assert seeding.reason.startswith("prior refined directly: ")
    assert "pnp" not in timings and "direct" in timings
    assert np.linalg.norm(pnp.T_cam_from_cloud[:3, 3] - T_TRUE[:3, 3]) < 0.02
    # a look-alike cluster as the matches: the refined prediction (the truth) is not what they
    # agree with, so the frame runs PnP and the configured second hypothesis
    pix, pts, _ = _look_alike(o, cfg)
    timings = {}
    _, seeding, *_ = reg.solve(o, K_NET, pix, pts, np.ones(len(pts)), _near_truth(), True,
                               timings)
    assert "direct" in timings and "pnp" in timings and "global" in timings
    assert not seeding.use_prior


def test_prior_use_is_checked():
    with pytest.raises(ValueError, match="prior_use must be one of"):
        TrackingConfig(prior_use="always")


def test_seeded_rounds_run_only_the_last_radii(monkeypatch):
    """pnp.guided_seeded_rounds: after PnP seeded by an agreeing prior, guided re-matching runs
    the last n radii of its schedule; a PnP from scratch runs all of them."""
    import a2si_core.pose_solver as pose_solver
    o = _scene()
    radii = []
    real = pose_solver.refine_pose_guided
    monkeypatch.setattr(pose_solver, "refine_pose_guided",
                        lambda T, *a: radii.append(a[-1].guided_radii) or real(T, *a))
    cfg = _pnp_cfg(guided=True, guided_seeded_rounds=4)
    reg = _solver(cfg)
    pts = o.pcd_points_f.double().numpy()[:300]
    pix, _ = project(K_NET, transform_points(T_TRUE, pts))
    near = make_transform(cv2.Rodrigues(np.array([0.0, 0.002, 0.0]))[0], [0.005, 0, 0]) @ T_TRUE
    pnp, seeding, *_ = reg.solve(o, K_NET, pix, pts, np.ones(len(pts)), near, False, {})
    assert seeding.use_prior and pnp.registered and radii == [(4, 3, 2, 1)]
    radii.clear()
    reg.solve(o, K_NET, pix, pts, np.ones(len(pts)), None, False, {})
    assert radii == [cfg.guided_radii]
    with pytest.raises(ValueError, match="guided_seeded_rounds must be >= 0"):
        reg.guided(T_TRUE, o, K_NET, rounds=-1)


def test_refining_the_two_hypotheses_side_by_side_gives_the_same_pose():
    """With guided re-matching on, PnP's hypothesis is refined on a worker thread while the
    global one is computed and refined: the result is the one-after-the-other result, bit for
    bit, and a worker's exception reaches the caller."""
    from concurrent.futures import ThreadPoolExecutor
    from a2si_core.pnp import solve_pnp
    from a2si_core.pose_solver import PoseSolver
    o = _scene()
    cfg = _pnp_cfg(global_hypothesis=True, global_points=800, guided=True)
    wrong = make_transform(cv2.Rodrigues(np.array([0.0, 0.4, 0.0]))[0], [0.5, 0.0, 0.0]) @ T_TRUE
    pts = o.pcd_points_f.double().numpy()[:300]
    pix, _ = project(K_NET, transform_points(wrong, pts))
    patch = solve_pnp(pix, pts, K_NET, cfg)
    inline = _solver(cfg)
    with ThreadPoolExecutor(max_workers=1) as pool:
        threaded = PoseSolver(inline.cfg, inline.tracking, pool)
        a = inline.with_global_hypothesis(patch, o, K_NET, pix, pts, np.ones(len(pts)), {})[0]
        b = threaded.with_global_hypothesis(patch, o, K_NET, pix, pts, np.ones(len(pts)), {})[0]
        assert a.registered and np.array_equal(a.T_cam_from_cloud, b.T_cam_from_cloud)
        assert np.array_equal(a.inliers, b.inliers)

        def broken(*_args, **_kw):
            raise RuntimeError("worker failed")
        threaded.guided = broken
        with pytest.raises(RuntimeError, match="worker failed"):
            threaded.with_global_hypothesis(patch, o, K_NET, pix, pts, np.ones(len(pts)), {})
