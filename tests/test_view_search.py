"""The global view search (a2si_core/view_search.py, view_index.py): candidate viewpoints over
a map's free space, upright about its up axis; the index of their renderings, retrieval of the
views that look like an image, its disk cache and its lifecycle in the node."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import torch

from a2si_core.config import ViewMatchConfig
from a2si_core.data.novel_views import ColoredCloud, RenderConfig, render_view
from a2si_core.geometry import invert_transform, make_transform
from a2si_core.localization import pose_jump
from a2si_core.map_view_search import MapViewSearch
from a2si_core.view_index import ViewIndex
from a2si_core.view_index_cache import cached_or_built
from a2si_core.view_search import ViewSearchConfig, candidate_viewpoints, upright_rotations

K = np.array([[250.0, 0.0, 159.5], [0.0, 250.0, 119.5], [0.0, 0.0, 1.0]])
SIZE = (240, 320)


def box_room(spacing: float = 0.03, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A 4 x 4 x 2.5 m room (z up, floor at z = 0) of points every ``spacing`` on its six
    faces, coloured by a random colour per 20 cm cell (corners for ALIKED everywhere)."""
    g = np.arange(-2.0, 2.0 + 1e-9, spacing)
    h = np.arange(0.0, 2.5 + 1e-9, spacing)
    a, b = np.meshgrid(g, g, indexing="ij")
    c, d = np.meshgrid(g, h, indexing="ij")
    faces = [np.c_[a.ravel(), b.ravel(), np.zeros(a.size)],
             np.c_[a.ravel(), b.ravel(), np.full(a.size, 2.5)]]
    for fixed in (-2.0, 2.0):
        faces.append(np.c_[np.full(c.size, fixed), c.ravel(), d.ravel()])
        faces.append(np.c_[c.ravel(), np.full(c.size, fixed), d.ravel()])
    points = np.concatenate(faces).astype(np.float32)
    cells = np.floor(points / 0.2).astype(np.int64)
    palette = np.random.default_rng(seed).integers(0, 256, (4096, 3), dtype=np.uint8)
    key = (cells[:, 0] * 73856093 ^ cells[:, 1] * 19349663 ^ cells[:, 2] * 83492791) % 4096
    return points, palette[key]


def upright_pose(position, yaw_deg: float, pitch_deg: float) -> np.ndarray:
    """T_map_from_cam of an upright camera (z up) at ``position``."""
    R = upright_rotations(np.array([0.0, 0.0, 1.0]), 360, (pitch_deg,))[int(yaw_deg) % 360]
    return make_transform(R, np.asarray(position, np.float64))


def test_upright_rotations_turn_about_up_and_keep_the_image_upright():
    up = np.array([0.0, -1.0, 0.0])                   # a y-down world, as 7-Scenes'
    R = upright_rotations(up, 12, (0.0, -25.0))
    assert R.shape == (24, 3, 3)
    assert np.allclose(np.einsum("nij,nkj->nik", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    forward, right, down = R[:, :, 2], R[:, :, 0], R[:, :, 1]
    assert np.allclose(right @ up, 0.0, atol=1e-12)                # no roll
    assert np.allclose(forward @ up, np.tile(np.sin(np.deg2rad([0.0, -25.0])), 12))
    assert np.all(down @ up < 0)                                   # the image's down is down
    headings = forward[0::2] - np.outer(forward[0::2] @ up, up)
    cos = np.sum(headings * np.roll(headings, -1, axis=0), axis=1)
    assert np.allclose(cos, np.cos(np.deg2rad(30.0)))


def test_candidates_lie_in_free_space_look_at_the_room_and_are_thinned():
    points, _ = box_room(spacing=0.05)
    cfg = ViewSearchConfig(max_views=400)
    views = candidate_viewpoints(points, K, SIZE, cfg)
    assert 50 < len(views) <= 400
    from scipy.spatial import cKDTree
    tree = cKDTree(points)
    positions = np.array([T[:3, 3] for T in views])
    assert np.all(tree.query(positions)[0] > cfg.clearance)
    for T in views:                                    # upright about +z
        assert abs(T[:3, 0] @ [0, 0, 1]) < 1e-9 and T[:3, 1] @ [0, 0, 1] < 0
    # inside the room only: outside, the walls' backs are at the nose or nothing is in range
    inside = (np.abs(positions[:, :2]) < 2.0).all(axis=1) & (positions[:, 2] > 0) & \
        (positions[:, 2] < 2.5)
    assert inside.mean() > 0.9
    # no two kept views within nms_m and nms_deg of each other
    forward = np.array([T[:3, 2] for T in views])
    close = np.linalg.norm(positions[:, None] - positions[None], axis=2) < cfg.nms_m
    turned = forward @ forward.T > np.cos(np.deg2rad(cfg.nms_deg))
    assert not (close & turned & ~np.eye(len(views), dtype=bool)).any()
    # a camera anywhere in the room has a candidate near it
    truth = invert_transform(upright_pose([0.3, -0.2, 1.2], 20, -10))
    jumps = [pose_jump(truth, invert_transform(T)) for T in views]
    assert min(m for m, deg in jumps if deg < 20) < 0.6


def test_the_coverage_order_takes_the_farthest_pose_next():
    from a2si_core.view_search import coverage_order
    line = np.array([upright_pose([x, 0.0, 1.0], 0, 0) for x in range(11)])
    order = coverage_order(line)
    assert sorted(order) == list(range(11))
    assert list(order[:3]) == [0, 10, 5]                # each next the farthest from those before
    # one place, four headings: a heading half a turn away is 2 m away (1 m per radian of
    # chord), so the opposite heading comes before the two at right angles
    turned = np.array([upright_pose([0.0, 0.0, 1.0], yaw, 0) for yaw in (0, 90, 180, 270)])
    assert list(coverage_order(turned)[:2]) == [0, 2]
    assert len(coverage_order(np.zeros((0, 4, 4)))) == 0


def test_a_map_too_large_for_the_position_budget_is_refused():
    rng = np.random.default_rng(0)
    floor = np.c_[rng.uniform(-300, 300, (20000, 2)), np.zeros(20000)]
    with pytest.raises(ValueError, match="camera positions"):
        candidate_viewpoints(floor, K, SIZE, ViewSearchConfig())


def test_the_config_refuses_bad_values():
    for bad in (dict(up=(0, 0, 0)), dict(depth_min=3.0, depth_max=2.0), dict(max_views=0),
                dict(scale=1.5), dict(min_inliers=3), dict(pitches_deg=()),
                dict(vocabulary_words=0), dict(prefilter_views=0)):
        with pytest.raises(ValueError):
            ViewSearchConfig(**bad)


@pytest.fixture(scope="module")
def room_index(weights_installed):
    """The box room's view index (scale 0.5 of 240 x 320 renderings, 200 views)."""
    from a2si_core.view_matching import ViewMatcher
    points, colors = box_room()
    cfg = ViewSearchConfig(max_views=200)
    matcher = ViewMatcher(ViewMatchConfig(enabled=True))
    progress = []
    index = ViewIndex.build(points, colors, K, SIZE, matcher, cfg, "room",
                            progress=lambda done, total: progress.append((done, total)))
    return points, colors, matcher, index, progress


def test_the_index_holds_each_views_keypoints_on_the_map(room_index):
    points, _, _, index, progress = room_index
    assert 100 < index.num_views <= 200
    assert progress[-1][0] == progress[-1][1] and len(progress) == progress[-1][1]
    assert index.descriptors.dtype == np.float16 and index.descriptors.shape[1:] == (1024, 128)
    from scipy.spatial import cKDTree
    tree = cKDTree(points)
    for v in range(0, index.num_views, 20):
        n = index.counts[v]
        assert n > 100
        on_map = tree.query(index.points[v, :n])[0]
        assert np.median(on_map) < 0.03                # lifted by the rendered depth
        assert not index.descriptors[v, n:].any()      # padding stays zero


def test_retrieval_finds_the_camera_of_an_image_of_the_room(room_index):
    points, colors, matcher, index, _ = room_index
    cloud = ColoredCloud(points, colors, np.ones(len(points), np.int64), 0.03)
    for position, yaw, pitch in (([0.3, -0.2, 1.2], 20, -10), ([-0.9, 0.8, 1.5], 250, -20)):
        T_map_from_cam = upright_pose(position, yaw, pitch)
        image = render_view(cloud, T_map_from_cam, K, SIZE, RenderConfig()).image
        features = matcher.image_features(image)
        hypotheses = index.retrieve(features.keypoints, features.descriptors, K)
        assert hypotheses, "no view of the room matched its own image"
        best = hypotheses[0]
        assert [h.num_inliers for h in hypotheses] == sorted(
            (h.num_inliers for h in hypotheses), reverse=True)
        truth = invert_transform(T_map_from_cam)
        metres, degrees = pose_jump(best.T_cam_from_map, truth)
        assert metres < 0.25 and degrees < 5.0       # a seed for the view step ...
        out = matcher.register(image, K, points, colors, [best.T_cam_from_map])
        metres, degrees = pose_jump(out.T_cam_from_cloud, truth)
        assert out.matched and metres < 0.03 and degrees < 1.0   # ... which it refines


def test_an_image_of_something_else_gets_no_confident_hypothesis(room_index):
    _, _, matcher, index, _ = room_index
    rng = np.random.default_rng(5)
    image = np.repeat(np.repeat(rng.integers(0, 256, (24, 32, 3), dtype=np.uint8), 10, 0), 10, 1)
    features = matcher.image_features(image)
    for h in index.retrieve(features.keypoints, features.descriptors, K):
        assert h.num_inliers < 40       # chance PnP support only; the view step then refuses


def test_the_cache_round_trips_and_never_trusts_another_index(tmp_path):
    cfg = ViewSearchConfig()
    rng = np.random.default_rng(1)
    index = ViewIndex("abc", rng.normal(size=(3, 4, 4)),
                      rng.normal(size=(3, 8, 128)).astype(np.float16),
                      rng.normal(size=(3, 8, 3)).astype(np.float32), np.array([8, 5, 0]), cfg)
    built = []

    def build():
        built.append(1)
        return index
    got, how = cached_or_built(str(tmp_path), "abc", build, cfg)
    assert how == "built" and got is index and built == [1]
    assert [p.name for p in tmp_path.iterdir()] == ["abc.npz"]          # nothing half-written
    again, how = cached_or_built(str(tmp_path), "abc", build, cfg)
    assert how == "cache" and built == [1]
    for name in ("T_map_from_view", "descriptors", "points", "counts"):
        assert np.array_equal(getattr(again, name), getattr(index, name))
    for name in ("words", "idf", "view_vectors"):                     # the vocabulary too
        assert np.array_equal(getattr(again.vocabulary, name), getattr(index.vocabulary, name))
    assert ViewIndex.load(tmp_path / "abc.npz", "other", cfg) is None
    # a kitchen's index (~250 MB) is mapped, not read: the search reads what it scores
    big = ViewIndex("big", np.tile(np.eye(4), (40, 1, 1)),
                    rng.normal(size=(40, 1024, 128)).astype(np.float16),
                    rng.normal(size=(40, 1024, 3)).astype(np.float32), np.full(40, 1024), cfg)
    big.save(tmp_path / "big.npz")
    loaded = ViewIndex.load(tmp_path / "big.npz", "big", cfg)
    assert isinstance(loaded.descriptors, np.memmap)
    assert np.array_equal(loaded.descriptors, big.descriptors)
    q = torch.nn.functional.normalize(torch.from_numpy(big.descriptors[3, :50].astype(np.float32)),
                                      dim=1)
    assert np.array_equal(loaded.scores(q), big.scores(q))
    (tmp_path / "bad.npz").write_bytes(b"not an npz")
    assert ViewIndex.load(tmp_path / "bad.npz", "bad", cfg) is None
    # the key changes with the map, the camera and the settings
    base = ViewIndex.cache_key("map", K, SIZE, cfg)
    assert base == ViewIndex.cache_key("map", K.copy(), SIZE, ViewSearchConfig())
    assert len({base, ViewIndex.cache_key("map2", K, SIZE, cfg),
                ViewIndex.cache_key("map", 2 * K, SIZE, cfg),
                ViewIndex.cache_key("map", K, (480, 640), cfg),
                ViewIndex.cache_key("map", K, SIZE, ViewSearchConfig(max_views=5)),
                ViewIndex.cache_key("map", K, SIZE, ViewSearchConfig(vocabulary_words=9))}) == 6
    # ... but not with what only the retrieval reads: one index serves them all
    assert base == ViewIndex.cache_key("map", K, SIZE, ViewSearchConfig(prefilter_views=7,
                                                                         top_views=2))


def _tiny_index(key: str) -> ViewIndex:
    return ViewIndex(key, np.zeros((0, 4, 4)), np.zeros((0, 8, 128), np.float16),
                     np.zeros((0, 8, 3), np.float32), np.zeros(0, np.int64), ViewSearchConfig())


def test_the_node_builds_the_index_on_a_worker_and_says_so_meanwhile():
    search = MapViewSearch(background=True)
    cfg = ViewSearchConfig()
    release = []

    def slow_build(progress, cancelled, snapshot):
        progress(1, 4)
        while not release:
            time.sleep(0.01)
        return _tiny_index("k1")
    index, note = search.index("k1", slow_build, "", cfg)
    assert index is None and "indexing the map's views" in note
    for _ in range(500):
        note = search.index("k1", slow_build, "", cfg)[1]
        if "(1 of 4)" in note:
            break
        time.sleep(0.01)
    assert "(1 of 4)" in note
    release.append(1)
    for _ in range(200):
        index, note = search.index("k1", slow_build, "", cfg)
        if index is not None:
            break
        time.sleep(0.01)
    assert index is not None and index.key == "k1" and note == ""
    search.forget()                                   # a new map: built again
    rebuilt = []

    def again(progress, cancelled, snapshot):
        rebuilt.append(1)
        return _tiny_index("k1")
    for _ in range(200):
        if search.index("k1", again, "", cfg)[0] is not None:
            break
        time.sleep(0.01)
    assert rebuilt == [1]

    def failing(progress, cancelled, snapshot):
        raise RuntimeError("disk on fire")
    offline = MapViewSearch(background=False)
    assert offline.index("k2", lambda p, c, s: _tiny_index("k2"), "", cfg)[0].key == "k2"
    failed = MapViewSearch(background=True)
    failed.index("k3", failing, "", cfg)
    for _ in range(200):
        index, note = failed.index("k3", failing, "", cfg)
        if "failed" in note:
            break
        time.sleep(0.01)
    assert index is None and "indexing the map failed: disk on fire" in note
    # not tried again for this map: the same answer at once, until a new map comes
    assert failed.index("k3", lambda p, c, s: _tiny_index("k3"), "", cfg) == (None, note)
    assert failed.failed("k3") == note and failed.failed("other") == ""
    failed.forget()
    assert failed.failed("k3") == ""


def test_a_cached_index_says_it_is_loading_while_it_loads(tmp_path, monkeypatch):
    """A cached index is loaded beside the image that asked for it (mapped in milliseconds,
    or slower from a slow disk): the images meanwhile are told so, not that viewpoints are
    being chosen."""
    cfg = ViewSearchConfig()
    _tiny_index("k").save(tmp_path / "k.npz")
    release = []
    real_load = ViewIndex.load

    def slow_load(path, key, cfg):
        while not release:
            time.sleep(0.01)
        return real_load(path, key, cfg)
    monkeypatch.setattr(ViewIndex, "load", staticmethod(slow_load))
    search = MapViewSearch(background=True)
    never = lambda progress, cancelled, snapshot: pytest.fail("built although cached")   # noqa: E731
    index, note = search.index("k", never, str(tmp_path), cfg)
    assert index is None and "loading the map's view index from the cache" in note
    release.append(1)
    for _ in range(300):
        index, note = search.index("k", never, str(tmp_path), cfg)
        if index is not None:
            break
        time.sleep(0.01)
    assert index is not None and index.key == "k" and note == ""


def test_the_cache_folder_defaults_to_the_users_cache(monkeypatch, tmp_path):
    from a2si_core.view_index_cache import DEFAULT_CACHE, cache_folder, cache_path
    from a2si_core.node_params import defaults
    assert defaults()["view_index_cache"] == DEFAULT_CACHE
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cache_folder(DEFAULT_CACHE) == tmp_path / "a2si" / "view_index"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_folder(DEFAULT_CACHE) == tmp_path / "home" / ".cache" / "a2si" / "view_index"
    assert cache_folder("") is None and cache_path("", "k") is None
    assert cache_path("~/idx", "k") == tmp_path / "home" / "idx" / "k.npz"


def test_the_cache_keeps_the_most_recently_used_indices_within_its_size(tmp_path):
    """A saved index prunes the least recently used ones (a load counts as a use) until the
    folder's indices fit; other files there are never touched."""
    import os
    from a2si_core.view_index_cache import prune_cache
    cfg = ViewSearchConfig()
    names = [f"{i:032x}" for i in range(4)]
    _tiny_index(names[0]).save(tmp_path / f"{names[0]}.npz")
    for name in names[1:]:
        (tmp_path / f"{name}.npz").write_bytes(b"x" * 600_000)
    for age, name in enumerate(names):
        os.utime(tmp_path / f"{name}.npz", (1000 + age, 1000 + age))    # names[0] the oldest
    (tmp_path / "notes.txt").write_bytes(b"y" * 2_000_000)
    index, how = cached_or_built(str(tmp_path), names[0],
                                 lambda: pytest.fail("built although cached"), cfg)
    assert how == "cache" and index.key == names[0]          # and so used now
    new = "f" * 32
    cached_or_built(str(tmp_path), new, lambda: _tiny_index(new), cfg, max_mb=1.0)
    left = sorted(p.name for p in tmp_path.iterdir())
    # the two least recently used go; the new index, the one just loaded and the next fit
    assert left == sorted([f"{new}.npz", f"{names[0]}.npz", f"{names[3]}.npz", "notes.txt"])
    assert prune_cache(tmp_path, 0.0, keep=tmp_path / f"{new}.npz") == []


def test_the_node_parameters_give_the_search_its_up_axis():
    from a2si_core.node_params import check_value, defaults, view_search_config
    assert check_value("map_up", [0.0, -1.0, 0.0]) == ""
    for bad in ([0.0, 0.0, 0.0], [1.0, 2.0], "z"):
        assert "map_up must be three numbers" in check_value("map_up", bad)
    cfg = view_search_config({**defaults(), "map_up": [0.0, -1.0, 0.0],
                              "view_search_max_views": 12})
    assert cfg.up == (0.0, -1.0, 0.0) and cfg.max_views == 12
    assert view_search_config(defaults()).up == (0.0, 0.0, 1.0)      # REP 103


def test_two_workers_build_the_same_index(room_index):
    points, colors, matcher, _, _ = room_index
    cfg = ViewSearchConfig(max_views=12)
    one = ViewIndex.build(points, colors, K, SIZE, matcher, cfg, "a")
    two = ViewIndex.build(points, colors, K, SIZE, matcher, cfg, "a", workers=2)
    assert one.num_views == two.num_views > 0
    for name in ("T_map_from_view", "descriptors", "points", "counts"):
        assert np.array_equal(getattr(one, name), getattr(two, name)), name


def test_retrieval_scores_are_the_strong_mutual_matches_of_each_view():
    """The chunked, threaded score equals the plain definition with the padding masked out
    (the form it was evaluated in), on views with any number of valid rows."""
    import torch
    rng = np.random.default_rng(3)
    cfg = ViewSearchConfig(retrieval_keypoints=40, min_similarity=0.5)
    counts = rng.integers(0, 64, 37)
    counts[0], counts[1] = 0, 64
    query = torch.nn.functional.normalize(torch.from_numpy(rng.normal(size=(50, 16))).float(),
                                          dim=1)
    descriptors = np.zeros((37, 64, 16), np.float16)
    for v, n in enumerate(counts):
        rows = rng.normal(size=(n, 16))
        rows[: n // 2] = query[rng.integers(0, 50, n // 2)].numpy() + 0.3 * rows[: n // 2]
        descriptors[v, :n] = rows / np.linalg.norm(rows, axis=1, keepdims=True)
    index = ViewIndex("s", np.zeros((37, 4, 4)), descriptors, np.zeros((37, 64, 3), np.float32),
                      counts, cfg)
    want = []
    for v, n in enumerate(counts):
        d = torch.from_numpy(descriptors[v, :min(n, 40)].astype(np.float32))
        if len(d) == 0:
            want.append(0)
            continue
        sim = d @ query.T
        mutual = sim.argmax(dim=0)[sim.argmax(dim=1)] == torch.arange(len(d))
        want.append(int((mutual & (sim.max(dim=1).values >= 0.5)).sum()))
    assert index.scores(query).tolist() == want and max(want) > 5
    some = np.array([30, 2, 17, 1])                  # the prefilter's views: the same scores
    assert index.scores(query, some).tolist() == [want[v] for v in some]


def test_the_prefilter_keeps_the_views_that_score_best(room_index):
    """Images of the room retrieve the same best views whether the vocabulary's prefilter
    passes a tenth of the views or every view is scored."""
    points, colors, matcher, index, _ = room_index
    import dataclasses
    cloud = ColoredCloud(points, colors, np.ones(len(points), np.int64), 0.03)
    every = ViewIndex(index.key, index.T_map_from_view, index.descriptors, index.points,
                      index.counts, dataclasses.replace(index.cfg, prefilter_views=10 ** 6),
                      index.vocabulary)
    tenth = ViewIndex(index.key, index.T_map_from_view, index.descriptors, index.points,
                      index.counts, dataclasses.replace(index.cfg,
                                                        prefilter_views=index.num_views // 10),
                      index.vocabulary)
    for position, yaw, pitch in (([0.3, -0.2, 1.2], 20, -10), ([-0.9, 0.8, 1.5], 250, -20),
                                 ([1.0, 1.0, 1.0], 135, 0)):
        image = render_view(cloud, upright_pose(position, yaw, pitch), K, SIZE,
                            RenderConfig()).image
        features = matcher.image_features(image)
        full = every.retrieve(features.keypoints, features.descriptors, K)
        fast = tenth.retrieve(features.keypoints, features.descriptors, K)
        assert full and fast and fast[0].view == full[0].view
    # and the prefilter is what is scored: a tenth of the views, not all of them
    scored = []
    real_scores = tenth.scores
    tenth.scores = lambda q, views=None: scored.append(len(views)) or real_scores(q, views)
    tenth.retrieve(features.keypoints, features.descriptors, K)
    assert scored == [index.num_views // 10]



def test_a_new_map_stops_the_build_in_progress(room_index):
    """forget() (a new map) cancels the running build at its next view: its thread ends
    without finishing, and nothing it made becomes the index."""
    points, colors, matcher, _, _ = room_index
    search = MapViewSearch(background=True)
    cfg = ViewSearchConfig(max_views=200)
    views_done = []

    def build(progress, cancelled, snapshot):
        def counted(done, total):
            views_done.append(done)
            progress(done, total)
        return ViewIndex.build(points, colors, K, SIZE, matcher, cfg, "k", progress=counted,
                               workers=2, cancelled=cancelled)
    assert search.index("k", build, "", cfg)[0] is None
    for _ in range(500):
        if views_done:
            break
        time.sleep(0.01)
    pending = search._pending
    search.forget()
    assert pending.done.wait(timeout=30) and isinstance(pending.error, Exception)
    assert "replaced" in str(pending.error) and len(views_done) < 100
    assert search._index is None


def test_a_build_offers_partial_indices_of_its_first_views(room_index):
    """A search can start before the build ends: snapshots are the first views kept, with
    no vocabulary, and their retrieval scores every view they have."""
    from a2si_core import view_index
    points, colors, matcher, _, _ = room_index
    cfg = ViewSearchConfig(max_views=60)
    partials = []
    full = ViewIndex.build(points, colors, K, SIZE, matcher, cfg, "p", snapshot=partials.append)
    sizes = [p.num_views for p in partials]
    assert sizes and sizes[0] == view_index._SNAPSHOT_FIRST and sizes == sorted(set(sizes))
    assert all(n >= np.ceil(m * view_index._SNAPSHOT_GROWTH) for m, n in zip(sizes, sizes[1:]))
    assert sizes[-1] < full.num_views and not full.partial and full.vocabulary is not None
    for p in partials:
        n = p.num_views
        assert p.partial and p.vocabulary is None
        assert np.array_equal(p.T_map_from_view, full.T_map_from_view[:n])
        assert np.array_equal(p.descriptors, full.descriptors[:n])
        assert np.array_equal(p.counts, full.counts[:n])
    last = partials[-1]
    scored = []
    real_scores = last.scores
    last.scores = lambda q, views=None: scored.append(len(views)) or real_scores(q, views)
    image = render_view(ColoredCloud(points, colors, np.ones(len(points), np.int64), 0.03),
                        full.T_map_from_view[3], K, SIZE, RenderConfig()).image
    features = matcher.image_features(image)
    last.retrieve(features.keypoints, features.descriptors, K)
    assert scored == [last.num_views]


def test_each_partial_index_is_handed_out_for_one_search():
    search = MapViewSearch(background=True)
    cfg = ViewSearchConfig()
    step = []
    first, second = _tiny_index("k"), _tiny_index("k")

    def build(progress, cancelled, snapshot):
        progress(1, 10)
        snapshot(first)
        while len(step) < 1:
            time.sleep(0.01)
        snapshot(second)
        while len(step) < 2:
            time.sleep(0.01)
        return _tiny_index("k")

    def until(want):
        for _ in range(500):
            got = search.index("k", build, "", cfg)
            if want(got):
                return got
            time.sleep(0.01)
        raise AssertionError(f"last answer {got}")
    index, note = until(lambda got: got[0] is not None)
    assert index is first and "indexing the map's views" in note
    index, note = search.index("k", build, "", cfg)
    assert index is None and "its first 0 were searched" in note
    step.append(1)
    assert until(lambda got: got[0] is not None)[0] is second
    assert search.index("k", build, "", cfg)[0] is None
    step.append(2)
    index, note = until(lambda got: got[0] is not None and got[0] is not second)
    assert note == "" and index is not first and index is not second


def test_the_in_order_workers_beyond_the_first_wait_while_paused():
    from a2si_core.view_index import _in_order
    threads = []

    def record(x):
        threads.append(threading.get_ident())
        time.sleep(0.002)
        return x
    assert list(_in_order(record, list(range(30)), 2, lambda: False, pause=lambda: True)) == \
        list(range(30))
    assert len(set(threads)) == 1


def test_the_in_order_workers_keep_the_order_and_stop_when_told():
    from a2si_core.view_index import _in_order
    assert list(_in_order(lambda x: x * x, list(range(50)), 2, lambda: False)) == \
        [x * x for x in range(50)]
    stop = []

    def slow(x):
        if x == 3:
            stop.append(1)
        time.sleep(0.01)
        return x
    got = list(_in_order(slow, list(range(200)), 2, lambda: bool(stop)))
    assert got == list(range(len(got))) and len(got) < 20
    with pytest.raises(ZeroDivisionError):
        list(_in_order(lambda x: 1 // (x - 5), list(range(10)), 2, lambda: False))


def test_lifted_pixels_project_back_to_where_they_came_from():
    from a2si_core.geometry import lift_pixels, project, transform_points
    rng = np.random.default_rng(2)
    pixels, depth = rng.uniform(0, 300, (20, 2)), rng.uniform(0.5, 4.0, 20)
    T_map_from_cam = upright_pose([0.3, -1.0, 1.4], 40, -20)
    points = lift_pixels(pixels, depth, K, T_map_from_cam)
    uv, z = project(K, transform_points(invert_transform(T_map_from_cam), points))
    assert np.allclose(uv, pixels) and np.allclose(z, depth)
