"""Unit tests of the hand-written synchroniser, the keep-latest slot, the rate meter and the
map-mode math (a2si_core.localization) the node relies on."""
from __future__ import annotations

import numpy as np
import pytest

from a2si_core.geometry import invert_transform, make_transform, project, transform_points
from a2si_core.localization import (frustum_mask, global_search, grid_crops, pnp_pose_covariance,
                                    pose_jump)
from a2si_ros.sync import ApproximateSync, LatestSlot, RateMeter

MS = 1_000_000


def test_pairs_within_slop_and_prefers_newest():
    s = ApproximateSync(["image", "cloud"], slop_s=0.01)
    assert s.add("image", 0 * MS, "i0") is None
    assert s.add("image", 33 * MS, "i1") is None
    assert s.add("image", 66 * MS, "i2") is None
    m = s.add("cloud", 70 * MS, "c0")
    assert m == {"image": (66 * MS, "i2"), "cloud": (70 * MS, "c0")}
    # the two older images were superseded
    assert s.drop_counts() == {"image.out_of_order": 0, "image.unmatched": 2,
                               "cloud.out_of_order": 0, "cloud.unmatched": 0}


def test_nothing_outside_slop_and_bounded_queues():
    s = ApproximateSync(["image", "cloud"], slop_s=0.005, queue_size=5)
    for i in range(100):
        assert s.add("image", i * 100 * MS, i) is None
    assert s.add("cloud", 50 * MS, "c") is None  # 50 ms from every image
    assert s.pending() <= 5 + 1
    assert s.drop_counts()["image.unmatched"] == 95


def test_out_of_order_and_jitter():
    s = ApproximateSync(["a", "b", "c"], slop_s=0.02)
    s.add("a", 100 * MS, 1)
    s.add("c", 95 * MS, 3)       # arrives before b, slightly earlier stamp
    m = s.add("b", 110 * MS, 2)
    assert m is not None and {k: v[1] for k, v in m.items()} == {"a": 1, "b": 2, "c": 3}
    assert s.add("a", 90 * MS, "late") is None  # older than what was delivered
    assert s.drop_counts()["a.out_of_order"] == 1
    # an out-of-order arrival still newer than the last delivery is sorted in place
    s.add("a", 300 * MS, "x")
    s.add("a", 200 * MS, "y")
    s.add("b", 201 * MS, "y")
    m = s.add("c", 199 * MS, "y")
    assert {k: v[1] for k, v in m.items()} == {"a": "y", "b": "y", "c": "y"}


def test_sync_rejects_bad_arguments():
    with pytest.raises(ValueError, match="slop"):
        ApproximateSync(["a"], -1)
    with pytest.raises(ValueError, match="unknown stream"):
        ApproximateSync(["a"], 0.1).add("b", 0, None)


def test_latest_slot_keeps_newest_and_counts():
    slot = LatestSlot()
    assert slot.put(0) is None
    for i in range(1, 5):
        assert slot.put(i) == i - 1              # handed back, to be answered as dropped
    assert slot.take() == 4 and slot.take() is None
    assert slot.busy_drops == 4


def test_latest_slot_drops_a_waiting_item_only_when_asked_and_expired():
    slot = LatestSlot()
    assert slot.drop_if(lambda item: True) is None          # empty
    slot.put(7)
    assert slot.drop_if(lambda item: item < 7) is None and slot.busy_drops == 0
    assert slot.drop_if(lambda item: item == 7) == 7 and slot.busy_drops == 1
    assert slot.take() is None


def test_dropped_frames_keep_an_even_spread_of_the_busy_time():
    from a2si_ros.sync import DroppedFrames
    kept = DroppedFrames(4)
    for i in range(10):
        kept.add(i)
    got = kept.drain()
    assert got[0] == 0 and got[-1] == 9 and got == sorted(got) and len(got) <= 4
    assert kept.drain() == []
    off = DroppedFrames(0)
    off.add(1)
    assert off.drain() == []


def test_rate_meter():
    r = RateMeter(window_s=2.0, max_events=50)
    for i in range(40):
        r.tick(now=100 + i * 0.05)   # 20 Hz for 2 s
    assert r.rate(now=102.0) == pytest.approx(20.0, rel=0.1)
    assert r.rate(now=200.0) == 0.0


# ----------------------------------------------------------------------------- localization

K = np.array([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])


def _wall_points(rng, n=5000):
    return np.stack([rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(0, 10, n)], 1)


def test_frustum_mask_keeps_exactly_the_visible_points():
    rng = np.random.default_rng(0)
    pts = _wall_points(rng)
    T = make_transform(np.eye(3), [0.5, 0, 0])
    mask = frustum_mask(pts, T, K, (96, 128), 1.0, 6.0, 0.0)
    uv, z = project(K, transform_points(T, pts))
    inside = (z >= 1) & (z <= 6) & (uv[:, 0] >= 0) & (uv[:, 0] < 128) & (uv[:, 1] >= 0) & (uv[:, 1] < 96)
    assert np.array_equal(mask, inside) and 0 < mask.sum() < len(pts)
    wider = frustum_mask(pts, T, K, (96, 128), 1.0, 6.0, 0.5)
    assert wider.sum() > mask.sum() and np.all(wider[mask])
    with pytest.raises(ValueError, match="depth_min"):
        frustum_mask(pts, T, K, (96, 128), 5.0, 1.0, 0.0)


def test_grid_crops_cover_and_bound():
    rng = np.random.default_rng(1)
    pts = rng.uniform(0, 10, (4000, 3))
    crops = grid_crops(pts, crop_size=4.0, stride=2.0, min_points=10, max_crops=1000)
    covered = np.zeros(len(pts), bool)
    for c in crops:
        assert np.all(np.abs(pts[c] - pts[c].mean(0)) <= 4.0)
        covered[c] = True
    assert covered.all()
    sizes = [len(c) for c in crops]
    assert sizes == sorted(sizes, reverse=True)
    assert len(grid_crops(pts, 4.0, 2.0, 10, max_crops=3)) == 3


class _Res:
    def __init__(self, registered, n):
        self.registered, self.num_inliers = registered, n


def test_global_search_picks_most_inliers():
    pts = np.zeros((10, 3))
    crops = [np.array([0]), np.array([1, 2]), np.array([3, 4, 5]), np.array([6])]
    answers = iter([_Res(True, 10), _Res(True, 40), _Res(False, 99), _Res(True, 5)])
    out = global_search(lambda p: next(answers), crops, pts, clock=iter(range(100)).__next__)
    assert out.crop_index == 1 and out.result.num_inliers == 40 and out.num_tried == 4


def test_pose_jump():
    A = make_transform(np.eye(3), [0, 0, 0])
    R = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]])
    B = invert_transform(make_transform(R, [3, 4, 0]))
    dt, dr = pose_jump(A, B)
    assert dt == pytest.approx(5.0) and dr == pytest.approx(90.0)


def test_pnp_covariance_shrinks_with_more_inliers_and_is_spd():
    rng = np.random.default_rng(2)
    T = make_transform(np.eye(3), [0.1, -0.2, 0.3])

    def cov_for(n, noise):
        pts = np.stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), rng.uniform(3, 6, n)], 1)
        uv, _ = project(K, transform_points(T, pts))
        return pnp_pose_covariance(T, K, uv + rng.normal(0, noise, uv.shape), pts, 0.5)

    few, many = cov_for(10, 2.0), cov_for(1000, 2.0)
    for C in (few, many):
        assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    assert np.trace(many) < np.trace(few) / 10
    noisy = cov_for(1000, 8.0)
    assert np.trace(noisy) > np.trace(many) * 4
    with pytest.raises(ValueError, match=">= 4"):
        pnp_pose_covariance(T, K, np.zeros((3, 2)), np.zeros((3, 3)), 1.0)
