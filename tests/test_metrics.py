"""Metrics on hand-made cases: exact counts and closed-form RMSE."""
import math

import numpy as np
import pytest

from a2si_core.geometry import make_transform, project
from a2si_core.metrics import (aggregate, evaluate_pair, format_table1, inlier_ratio,
                               patch_inlier_ratio, registration_rmse)

K = np.array([[500.0, 0, 32], [0, 500.0, 24], [0, 0, 1]])


def _scene(rng, n=200):
    """A fronto-parallel plane at 2 m seen by a 64x48 camera and the GT pose."""
    depth = np.full((48, 64), 2.0, np.float32)
    T_gt = make_transform(np.eye(3), [0.1, -0.2, 0.3])
    vs, us = rng.integers(0, 48, n), rng.integers(0, 64, n)
    cam = np.stack([(us - 32) * 2.0 / 500, (vs - 24) * 2.0 / 500, np.full(n, 2.0)], 1)
    cloud = cam - T_gt[:3, 3]
    return depth, T_gt, np.stack([us, vs], 1).astype(float), cloud


def test_gt_pose_gives_rr_one_and_zero_rmse():
    rng = np.random.default_rng(0)
    depth, T_gt, pix, cloud = _scene(rng)
    rec = evaluate_pair("s", "p", T_gt, cloud, T_est=T_gt, pixels=pix, corr_points=cloud,
                        depth=depth, K=K)
    assert rec["RMSE"] == pytest.approx(0.0, abs=1e-12)
    assert rec["RR"] == 1.0 and rec["IR"] == 1.0 and rec["FMR"] == 1.0
    assert rec["RRE"] == pytest.approx(0.0, abs=1e-6) and rec["RTE"] == pytest.approx(0.0)


def test_known_offset_gives_that_rmse():
    rng = np.random.default_rng(1)
    cloud = rng.normal(size=(500, 3))
    T_gt = make_transform(np.eye(3), [0, 0, 1])
    T_est = T_gt.copy()
    T_est[:3, 3] += [0.03, 0.04, 0.0]                  # a 5 cm shift
    assert registration_rmse(cloud, T_est, T_gt) == pytest.approx(0.05, abs=1e-12)
    T_far = T_gt.copy()
    T_far[:3, 3] += [0.0, 0.0, 0.12]
    rec = evaluate_pair("s", "p", T_gt, cloud, T_est=T_far)
    assert rec["RMSE"] == pytest.approx(0.12) and rec["RR"] == 0.0
    assert rec["RTE"] == pytest.approx(0.12)
    # a rotation about the cloud's origin: RMSE^2 = mean ||(R - I) p||^2
    c, s = math.cos(0.1), math.sin(0.1)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    expected = math.sqrt(np.mean(np.sum((cloud @ R.T - cloud) ** 2, 1)))
    assert registration_rmse(cloud, make_transform(R, [0, 0, 1]), T_gt) == pytest.approx(expected)
    assert evaluate_pair("s", "p", T_gt, cloud, T_est=None)["RR"] == 0.0


def test_inlier_ratio_counts_exactly():
    rng = np.random.default_rng(2)
    depth, T_gt, pix, cloud = _scene(rng, n=100)
    bad = cloud.copy()
    bad[:37, 2] += 0.051                               # 37 matches just beyond 5 cm
    bad[37:40, 2] += 0.049                             # 3 just inside
    ir, judged = inlier_ratio(pix, bad, depth, K, T_gt)
    assert judged == 100 and ir == pytest.approx(0.63)
    depth2 = depth.copy()
    u, v = pix[0].astype(int)
    depth2[v, u] = 0.0                                 # no GT depth: not judged
    ir2, judged2 = inlier_ratio(pix[:1], cloud[:1], depth2, K, T_gt)
    assert judged2 == 0 and ir2 == 0.0
    rec = evaluate_pair("s", "p", T_gt, cloud, pixels=pix[:10], corr_points=bad[:10], depth=depth,
                        K=K)
    assert rec["IR"] == 0.0 and rec["FMR"] == 0.0


def test_projection_convention_matches_backprojection():
    rng = np.random.default_rng(3)
    depth, T_gt, pix, cloud = _scene(rng, n=20)
    uv, z = project(K, cloud + T_gt[:3, 3])
    np.testing.assert_allclose(uv, pix, atol=1e-9)


def test_pir_and_aggregation_per_scene_then_mean():
    overlap = np.array([[0.5, 0.0], [0.0, 0.2], [0.0, 0.0]])
    assert patch_inlier_ratio([[0, 0], [1, 1], [2, 0], [2, 1]], overlap) == 0.5
    with pytest.raises(ValueError):
        patch_inlier_ratio([[3, 0]], overlap)
    recs = [dict(scene="a", name=str(i), IR=ir, FMR=float(ir >= 0.1), RR=rr, PIR=0.5,
                 RMSE=0.01 if rr else 1.0, RRE=1.0 + i, RTE=0.01, median_depth=2.0)
            for i, (ir, rr) in enumerate([(0.2, 1), (0.05, 0), (0.3, 1)])]
    recs.append(dict(scene="b", name="x", IR=0.9, FMR=1.0, RR=1.0, PIR=1.0, RMSE=0.0, RRE=4.0,
                     RTE=0.02, median_depth=1.0))
    res = aggregate(recs)
    a = res["scenes"]["a"]
    assert a["IR"] == pytest.approx(0.55 / 3) and a["FMR"] == pytest.approx(2 / 3)
    assert a["RR"] == pytest.approx(2 / 3) and a["RRE"] == pytest.approx(2.0)  # successes only
    assert res["mean"]["RR"] == pytest.approx((2 / 3 + 1) / 2)                 # mean of scenes
    assert res["mean"]["RRE"] == pytest.approx(3.0) and len(res["pairs"]) == 4
    table = format_table1(res)
    assert "Registration Recall" in table and "83.3" in table


def _relief_scene(rng, n=300):
    """Points at random depths (1.5-3 m) behind distinct pixels of a 64x48 camera, the depth
    image holding those depths, and a GT pose with a rotation."""
    flat = rng.choice(64 * 48, n, replace=False)
    vs, us = flat // 64, flat % 64
    z = rng.uniform(1.5, 3.0, n)
    depth = np.zeros((48, 64), np.float32)
    depth[vs, us] = z
    cam = np.stack([(us - 32) * z / 500, (vs - 24) * z / 500, z], 1)
    c, s = math.cos(0.2), math.sin(0.2)
    T_gt = make_transform(np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]]), [0.1, -0.2, 0.3])
    cloud = (cam - T_gt[:3, 3]) @ T_gt[:3, :3]             # inverse of T_gt
    return depth.astype(np.float64), T_gt, np.stack([us, vs], 1).astype(float), cloud


def test_oracle_rr_fits_the_correct_matches_only():
    rng = np.random.default_rng(4)
    depth, T_gt, pix, cloud = _relief_scene(rng)
    wrong = cloud[rng.permutation(len(cloud))]              # 60 % matched to other pixels' points
    corr = np.where((np.arange(len(cloud)) < 120)[:, None], cloud, wrong)
    rec = evaluate_pair("s", "p", T_gt, cloud, T_est=None, pixels=pix, corr_points=corr,
                        depth=depth, K=K)
    assert rec["RR"] == 0.0 and rec["ORR"] == 1.0            # the solver, not the matches, failed
    assert rec["oracle_RMSE"] < 0.01      # the lucky ones are a few cm off, the rest exact
    assert 0.4 <= rec["IR"] < 0.45                           # 120 right + a few lucky permutations
    few = np.where((np.arange(len(cloud)) < 5)[:, None], cloud, cloud[::-1] + 1.0)
    rec_few = evaluate_pair("s", "p", T_gt, cloud, T_est=T_gt, pixels=pix, corr_points=few,
                            depth=depth, K=K)
    assert rec_few["RR"] == 1.0 and rec_few["ORR"] == 0.0   # 5 correct matches: no oracle pose
    assert math.isinf(rec_few["oracle_RMSE"])
    res = aggregate([rec, rec_few])
    assert res["mean"]["ORR"] == pytest.approx(0.5)
    assert "ORR(%)" in format_table1(res) and "50.0" in format_table1(res)
