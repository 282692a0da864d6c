"""Registrar end to end on a rendered synthetic scene, bad inputs, and checkpoints."""
import dataclasses
import logging
import os

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

import a2si_core.registrar as registrar_mod
from a2si_core.checkpoint import load_checkpoint, load_model, save_checkpoint
from a2si_core.config import VARIANTS, make_config
from a2si_core.geometry import (invert_transform, is_rigid, make_transform, project,
                                rotation_error_deg, transform_points, translation_error)
from a2si_core.model.a2si import A2SI, Correspondences, prepare_inputs
from a2si_core.model.matching import CoarseMatches
from a2si_core.registrar import Registrar, RegistrationResult

H0, W0 = 300, 400      # deliberately not the live network size (240x320)
K0 = np.array([[330.0, 0.0, 199.5], [0.0, 330.0, 149.5], [0.0, 0.0, 1.0]])
T_CAM_FROM_CLOUD = make_transform(cv2.Rodrigues(np.array([0.05, 0.3, -0.1]))[0], [0.2, -0.1, 0.4])


def _render_scene():
    """Textured back wall (z=3) and floor (y=0.8) ray-cast from the camera; cloud = hits."""
    vs, us = np.mgrid[0:H0, 0:W0]
    rays = np.stack([(us - K0[0, 2]) / K0[0, 0], (vs - K0[1, 2]) / K0[1, 1], np.ones_like(us, float)], -1)
    t_wall = 3.0 / rays[..., 2]
    with np.errstate(divide="ignore"):
        t_floor = np.where(rays[..., 1] > 0, 0.8 / rays[..., 1], np.inf)
    t = np.minimum(t_wall, t_floor)
    hits = rays * t[..., None]                                           # (H0, W0, 3) camera
    x, y, z = hits[..., 0], hits[..., 1], hits[..., 2]
    checker = ((np.floor(x / 0.3) + np.floor(y / 0.3) + np.floor(z / 0.3)) % 2)
    gray = 60 + 120 * checker + 40 * np.sin(7 * x) * np.cos(5 * z)
    image = np.repeat(np.clip(gray, 0, 255).astype(np.uint8)[..., None], 3, axis=2)
    cam_points = hits[::4, ::4].reshape(-1, 3)
    cloud = transform_points(invert_transform(T_CAM_FROM_CLOUD), cam_points).astype(np.float32)
    return image, cloud


IMAGE, CLOUD = _render_scene()


pytestmark = pytest.mark.usefixtures("one_torch_thread")   # tests/conftest.py


def _check_result(res: RegistrationResult):
    m = len(res.pixels)
    assert res.pixels.shape == (m, 2) and res.points.shape == (m, 3)
    assert res.scores.shape == (m,) and res.inliers.shape == (m,) and res.inliers.dtype == bool
    assert res.num_inliers == int(res.inliers.sum())
    assert 0.0 <= res.inlier_ratio <= 1.0
    if res.registered:
        assert is_rigid(res.T_cam_from_cloud) and res.reason == ""
    else:
        assert res.reason and np.array_equal(res.T_cam_from_cloud, np.eye(4))
    if m:
        assert np.all(res.pixels >= -0.5) and np.all(res.pixels[:, 0] <= W0 - 0.5)
        assert np.all(res.pixels[:, 1] <= H0 - 0.5)
        # returned points are voxel centroids of the input cloud, in its frame
        dist, _ = cKDTree(CLOUD).query(res.points)
        assert dist.max() < 0.1
    for stage in ("preprocess", "point_pyramid", "image_backbone", "point_backbone", "interaction",
                  "coarse_matching", "fine_matching", "pnp", "total"):
        assert stage in res.timings_ms and res.timings_ms[stage] >= 0
    assert res.timings_ms["total"] >= res.timings_ms["preprocess"]


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_registrar_end_to_end_every_variant(variant):
    reg = Registrar.from_config(make_config("live", variant))
    res = reg.register(IMAGE, K0, CLOUD)
    _check_result(res)
    assert ("phase" in res.timings_ms) == reg.cfg.phase.enabled
    assert ("agents" in res.timings_ms) == (reg.cfg.interaction.kind == "rai")


def test_registrar_pipeline_recovers_pose_from_oracle_matches(monkeypatch):
    """Model replaced by perfect matches: checks K scaling, PnP and pixel mapping together."""
    reg = Registrar.from_config(make_config("live", "M8"))
    h, w = reg.cfg.image_size
    sx, sy = w / W0, h / H0
    K_net = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]]) @ K0
    monkeypatch.setattr(reg.model, "match", _oracle_match(K_net, T_CAM_FROM_CLOUD, (h, w)))
    res = reg.register(IMAGE, K0, CLOUD)
    assert res.registered, res.reason
    assert rotation_error_deg(res.T_cam_from_cloud[:3, :3], T_CAM_FROM_CLOUD[:3, :3]) < 0.2
    assert translation_error(res.T_cam_from_cloud[:3, 3], T_CAM_FROM_CLOUD[:3, 3]) < 0.01
    uv0, _ = project(K0, transform_points(T_CAM_FROM_CLOUD, res.points))
    assert np.abs(res.pixels - uv0).max() < 0.05          # original image coordinates
    assert res.inlier_ratio > 0.95


def _oracle_match(K_net, T, size):
    """A stand-in for ``A2SI.match`` returning the true projections of the fine points."""
    h, w = size

    def oracle(outputs, cfg=None):
        pts = outputs.pcd_points_f.double().numpy()
        uv, z = project(K_net, transform_points(T, pts))
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        idx = torch.from_numpy(np.nonzero(ok)[0])
        empty = torch.zeros(0, dtype=torch.long)
        return Correspondences(torch.from_numpy(uv[ok]).float(), outputs.pcd_points_f[idx], idx,
                               idx, torch.ones(len(idx)), torch.zeros(len(idx), dtype=torch.long),
                               CoarseMatches(empty, empty, torch.zeros(0)))
    return oracle


@pytest.mark.parametrize("size", [(120, 160), (200, 500), (480, 640)])
def test_any_image_size_is_resized_with_K_scaled(monkeypatch, size):
    """Up- and down-scaling, other aspect ratios: the pose and the original-pixel mapping hold."""
    h0, w0 = size
    sx0, sy0 = w0 / W0, h0 / H0
    K_in = np.array([[sx0, 0, 0.5 * sx0 - 0.5], [0, sy0, 0.5 * sy0 - 0.5], [0, 0, 1]]) @ K0
    image = cv2.resize(IMAGE, (w0, h0), interpolation=cv2.INTER_LINEAR)
    reg = Registrar.from_config(make_config("live", "M8"))
    h, w = reg.cfg.image_size
    sx, sy = w / w0, h / h0
    K_net = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]]) @ K_in
    monkeypatch.setattr(reg.model, "match", _oracle_match(K_net, T_CAM_FROM_CLOUD, (h, w)))
    res = reg.register(image, K_in, CLOUD)
    assert res.registered, res.reason
    assert rotation_error_deg(res.T_cam_from_cloud[:3, :3], T_CAM_FROM_CLOUD[:3, :3]) < 0.2
    uv0, _ = project(K_in, transform_points(T_CAM_FROM_CLOUD, res.points))
    assert np.abs(res.pixels - uv0).max() < 0.05
    assert res.pixels[:, 0].max() <= w0 - 0.5 and res.pixels[:, 1].max() <= h0 - 0.5


def test_too_few_correspondences_is_a_normal_unregistered_result(monkeypatch):
    reg = Registrar.from_config(make_config("live", "M8"))
    h, w = reg.cfg.image_size
    sx, sy = w / W0, h / H0
    K_net = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]]) @ K0
    full = _oracle_match(K_net, T_CAM_FROM_CLOUD, (h, w))

    def three(outputs, cfg=None):
        c = full(outputs, cfg)
        return Correspondences(c.pixels[:3], c.points[:3], c.point_indices[:3],
                               c.pixel_indices[:3], c.scores[:3], c.pair_indices[:3], c.coarse)

    monkeypatch.setattr(reg.model, "match", three)
    cloud = CLOUD.copy()
    cloud[:4] = np.nan
    res = reg.register(IMAGE, K0, cloud)
    assert not res.registered and np.array_equal(res.T_cam_from_cloud, np.eye(4))
    assert "too few correspondences for PnP: 3 < 6" in res.reason
    assert "4 NaN/Inf points removed" in res.reason and res.num_invalid_points == 4
    assert len(res.pixels) == 3 and not res.inliers.any() and res.inlier_ratio == 0.0


def test_prepare_inputs_scales_K_and_removes_invalid_points(caplog):
    cfg = make_config("live", "M8")
    cloud = CLOUD.copy()
    cloud[:7, 1] = np.nan
    cloud[7:9, 2] = np.inf
    with caplog.at_level(logging.WARNING):
        inputs = prepare_inputs(IMAGE, K0, cloud, cfg)
    assert inputs.num_invalid_points == 9 and "removed 9" in caplog.text
    assert inputs.image.shape == (1, 1, *cfg.image_size)
    assert abs(float(inputs.image.mean())) < 1e-4              # mean-subtracted
    p = np.array([[0.3, -0.2, 2.5]])
    uv0, _ = project(K0, p)
    uv, _ = project(inputs.K, p)
    sx, sy = inputs.scale
    assert np.allclose((uv[0] + 0.5) / [sx, sy] - 0.5, uv0[0])
    reg = Registrar.from_config(cfg)
    assert reg.register(IMAGE, K0, cloud).num_invalid_points == 9


BAD_INPUTS = [
    ("empty", lambda: (IMAGE, K0, np.zeros((0, 3), np.float32)), "empty"),
    ("all-nan", lambda: (IMAGE, K0, np.full((50, 3), np.nan, np.float32)), "no finite points"),
    ("points-2d", lambda: (IMAGE, K0, CLOUD[:, :2]), "Nx3"),
    ("points-int", lambda: (IMAGE, K0, CLOUD.astype(np.int32)), "float32 or float64"),
    ("points-list", lambda: (IMAGE, K0, CLOUD.tolist()), "numpy array"),
    ("image-float", lambda: (IMAGE.astype(np.float32), K0, CLOUD), "uint8"),
    ("image-4ch", lambda: (np.zeros((H0, W0, 4), np.uint8), K0, CLOUD), "HxWx3"),
    ("image-tiny", lambda: (IMAGE[:8, :10], K0, CLOUD), "smaller than the coarse patch grid"),
    ("K-shape", lambda: (IMAGE, K0[:2], CLOUD), "3x3"),
    ("K-singular", lambda: (IMAGE, np.diag([330.0, 0.0, 1.0]), CLOUD), "singular"),
    ("K-nan", lambda: (IMAGE, np.where(np.eye(3) > 0, np.nan, K0), CLOUD), "NaN"),
    ("K-dtype", lambda: (IMAGE, K0.astype(str), CLOUD), "K must be real numbers"),
    ("K-focal", lambda: (IMAGE, np.diag([-330.0, 330.0, 1.0]), CLOUD), "non-positive focal"),
    ("K-last-row", lambda: (IMAGE, K0 + np.array([[0, 0, 0], [0, 0, 0], [0.1, 0, 0]]), CLOUD),
     "last row"),
    ("points-3d", lambda: (IMAGE, K0, CLOUD[None]), "Nx3"),
    ("image-list", lambda: (IMAGE.tolist(), K0, CLOUD), "numpy array"),
    ("image-narrow", lambda: (IMAGE[:, :15], K0, CLOUD), "smaller than the coarse patch grid"),
]


@pytest.fixture(scope="module")
def live_registrar():
    return Registrar.from_config(make_config("live", "M8"))


@pytest.mark.parametrize("name,make,message", BAD_INPUTS, ids=[b[0] for b in BAD_INPUTS])
def test_bad_inputs_raise_named_errors(live_registrar, name, make, message):
    with pytest.raises(ValueError, match=message):
        live_registrar.register(*make())


def test_registrar_rejects_a_config_that_does_not_fit_the_model():
    model = A2SI(make_config("live", "M8"))
    with pytest.raises(ValueError, match=r"interaction\.kind"):
        Registrar(model, make_config("live", "M1"))
    cfg = make_config("live", "M8")
    looser = dataclasses.replace(cfg, pnp=dataclasses.replace(cfg.pnp, method="usac_magsac"))
    assert Registrar(model, looser).cfg.pnp.method == "usac_magsac"


def test_forward_rejects_an_unprepared_image_size():
    cfg = make_config("live", "M8")
    inputs = prepare_inputs(IMAGE, K0, CLOUD, cfg)
    inputs.image = torch.nn.functional.interpolate(inputs.image, size=(120, 160))
    with pytest.raises(ValueError, match="expects image_size 240x320"):
        A2SI(cfg)(inputs)


def test_grayscale_input_is_accepted(live_registrar):
    _check_result(live_registrar.register(IMAGE[..., 0], K0, CLOUD))


def test_default_checkpoint_falls_back_to_random_with_warning(monkeypatch, tmp_path, caplog):
    monkeypatch.setattr(registrar_mod, "DEFAULT_CHECKPOINT", tmp_path / "absent.pt")
    with caplog.at_level(logging.WARNING):
        reg = Registrar.from_checkpoint()
    assert "RANDOM weights" in caplog.text and reg.metadata["weights"] == "random"


def _forward(model, inputs):
    with torch.no_grad():
        return model.eval()(inputs)


def test_checkpoint_round_trip_and_mismatch(tmp_path, monkeypatch):
    cfg = make_config("live", "M8")
    model = Registrar.from_config(cfg).model
    path = save_checkpoint(tmp_path / "ckpt" / "m8.pt", model, cfg,
                           {"data": "synthetic", "metrics": {"RR": 0.5}})
    assert path.is_file() and not list(path.parent.glob("*.tmp"))
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask   # not mkstemp's private 0600
    inputs = prepare_inputs(IMAGE, K0, CLOUD, cfg)
    ref = _forward(model, inputs)

    loaded, ckpt = load_model(path)
    assert ckpt.metadata["data"] == "synthetic" and ckpt.metadata["metrics"] == {"RR": 0.5}
    assert ckpt.metadata["version"] and ckpt.config == cfg
    out = _forward(loaded, inputs)
    assert torch.equal(out.img_feats_c, ref.img_feats_c)
    assert torch.equal(out.pcd_feats_f, ref.pcd_feats_f)

    reg = Registrar.from_checkpoint(path)
    assert reg.cfg == cfg and reg.metadata["checkpoint"] == str(path)
    monkeypatch.setattr(registrar_mod, "DEFAULT_CHECKPOINT", path)
    assert Registrar.from_checkpoint().metadata["checkpoint"] == str(path)

    half = save_checkpoint(tmp_path / "half.pt", model, cfg, half=True)
    assert half.stat().st_size < 0.6 * path.stat().st_size
    out_half = _forward(load_model(half)[0], inputs)
    assert torch.allclose(out_half.img_feats_c, ref.img_feats_c, atol=0.05)

    other = make_config("live", "M1")
    with pytest.raises(ValueError, match=r"interaction\.kind: 'rai' != 'transformer'"):
        load_checkpoint(path, other)
    wider = dataclasses.replace(cfg, interaction=dataclasses.replace(cfg.interaction, d_model=64))
    with pytest.raises(ValueError, match=r"interaction\.d_model: 128 != 64"):
        Registrar.from_checkpoint(path, cfg=wider)
    # inference-time settings may differ: the requested ones are used
    looser = dataclasses.replace(cfg, matching=dataclasses.replace(cfg.matching, coarse_topk=5))
    assert load_checkpoint(path, looser).config.matching.coarse_topk == 5

    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable A2SI checkpoint"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"state_dict": {}}, tmp_path / "foreign.pt")
    with pytest.raises(ValueError, match="not an A2SI checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")


def test_bench_smoke(tmp_path):
    import json

    from a2si_core.bench import main
    out = tmp_path / "bench.json"
    assert main(["--preset", "live", "--variant", "M8", "--points", "2000", "--repeats", "1",
                 "--warmup", "0", "--threads", "1", "--tokens", "200", "400",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    (row,) = data["results"]
    for key in ("preset", "variant", "device", "points", "image", "total_ms", "stages_ms",
                "peak_rss_mb", "params", "coarse_interaction_ms", "patches_total"):
        assert key in row
    assert row["image"] == [240, 320] and row["points"] == 2000 and row["total_ms"] > 0
    assert {r["variant"] for r in data["interaction_scaling"]} == {"M1", "M8"}
    assert set(data["slopes"]) == {"M1", "M8"}


def test_prior_seeds_pnp_only_when_the_matches_agree_with_it(monkeypatch):
    """Oracle matches: a prior near the truth cuts RANSAC to the seeded iterations and keeps
    the pose; a wrong prior gets the configuration's full RANSAC, and the pose is found as
    without a prior."""
    reg = Registrar.from_config(make_config("live", "M8"))
    h, w = reg.cfg.image_size
    sx, sy = w / W0, h / H0
    K_net = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]]) @ K0

    def register(prior=None):
        # with a prior the network sees the cloud in the prior's camera frame (next test)
        T = T_CAM_FROM_CLOUD if prior is None else T_CAM_FROM_CLOUD @ invert_transform(prior)
        monkeypatch.setattr(reg.model, "match", _oracle_match(K_net, T, (h, w)))
        return reg.register(IMAGE, K0, CLOUD, prior=prior)

    plain = register()
    assert plain.registered and plain.pnp_iterations == reg.cfg.pnp.iterations
    assert plain.pnp_seeding == "no prior"

    near = make_transform(cv2.Rodrigues(np.array([0.003, 0, 0]))[0], [0.01, 0, 0]) @ T_CAM_FROM_CLOUD
    wrong = make_transform(cv2.Rodrigues(np.array([0.0, 0.6, 0]))[0], [1.0, 0, 0]) @ T_CAM_FROM_CLOUD
    seeded, full = register(near), register(wrong)
    assert seeded.pnp_iterations == reg.tracking.seeded_iterations < reg.cfg.pnp.iterations
    assert seeded.pnp_seeding.startswith("prior agrees")
    assert full.pnp_iterations == reg.cfg.pnp.iterations
    assert full.pnp_seeding.startswith("prior disagrees")
    for res in (seeded, full):
        assert res.registered, res.reason
        assert rotation_error_deg(res.T_cam_from_cloud[:3, :3], T_CAM_FROM_CLOUD[:3, :3]) < 0.2
        assert translation_error(res.T_cam_from_cloud[:3, 3], T_CAM_FROM_CLOUD[:3, 3]) < 0.01
    with pytest.raises(ValueError, match="prior must be a finite rigid"):
        reg.register(IMAGE, K0, CLOUD, prior=np.full((4, 4), np.nan))


def test_with_a_prior_the_network_sees_the_cloud_in_the_priors_camera_frame(monkeypatch):
    """A map crop arrives in the map's frame (here 90 deg and metres away from the camera's,
    as a z-up ROS map is); the model gets it in the prior's camera frame, the frame its
    training fragments had, and the pose and points come back in the caller's frame."""
    reg = Registrar.from_config(make_config("live", "M8"))
    h, w = reg.cfg.image_size
    sx, sy = w / W0, h / H0
    K_net = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]]) @ K0
    cam_from_map = make_transform(cv2.Rodrigues(np.array([np.pi / 2, 0, 0]))[0], [0.5, 1.2, 3.0])
    map_cloud = transform_points(invert_transform(cam_from_map), transform_points(
        T_CAM_FROM_CLOUD, CLOUD)).astype(np.float32)
    truth = cam_from_map                              # T_cam_from_map of the image
    prior = make_transform(cv2.Rodrigues(np.array([0.0, 0.02, 0.0]))[0], [0.03, 0, 0]) @ truth
    seen = []
    pyramid = registrar_mod._timed_pyramid
    monkeypatch.setattr(registrar_mod, "_timed_pyramid",
                        lambda points, *a: seen.append(points) or pyramid(points, *a))
    monkeypatch.setattr(reg.model, "match", _oracle_match(K_net, truth @ invert_transform(prior),
                                                          (h, w)))
    res = reg.register(IMAGE, K0, map_cloud, prior=prior)
    np.testing.assert_allclose(seen[0], transform_points(prior, map_cloud), atol=1e-5)
    assert np.abs(seen[0] - map_cloud).max() > 1.0          # not the map's frame
    assert res.registered, res.reason
    assert rotation_error_deg(res.T_cam_from_cloud[:3, :3], truth[:3, :3]) < 0.2
    assert translation_error(res.T_cam_from_cloud[:3, 3], truth[:3, 3]) < 0.01
    uv0, _ = project(K0, transform_points(truth, res.points))      # points in the map's frame
    assert np.abs(res.pixels - uv0).max() < 0.05


def test_image_cache_reuses_the_image_features_across_clouds(live_registrar, monkeypatch):
    """A global search's calls for one image: the image branch runs once, and every result is
    the one a call without the cache gives; another image replaces the cache."""
    halves = [CLOUD[: len(CLOUD) // 2], CLOUD[len(CLOUD) // 3:]]
    plain = [live_registrar.register(IMAGE, K0, c) for c in halves]
    calls = []
    encode = live_registrar.model.encode_image
    monkeypatch.setattr(live_registrar.model, "encode_image",
                        lambda *a, **k: calls.append(1) or encode(*a, **k))
    cache = registrar_mod.ImageCache()
    cached = [live_registrar.register(IMAGE, K0, c, image_cache=cache) for c in halves]
    assert len(calls) == 1
    for a, b in zip(plain, cached):
        assert a.registered == b.registered and a.num_inliers == b.num_inliers
        np.testing.assert_array_equal(a.T_cam_from_cloud, b.T_cam_from_cloud)
        np.testing.assert_array_equal(a.pixels, b.pixels)
        np.testing.assert_array_equal(a.points, b.points)
    assert cached[1].timings_ms["image_backbone"] == 0.0
    # another image, or the same image with another K, is encoded again
    live_registrar.register(IMAGE[::-1].copy(), K0, halves[0], image_cache=cache)
    K1 = K0.copy()
    K1[0, 0] += 1.0
    live_registrar.register(IMAGE, K1, halves[0], image_cache=cache)
    assert len(calls) == 3
    # and an in-place change of the cached image is seen (the key is its content)
    image = IMAGE.copy()
    live_registrar.register(image, K0, halves[0], image_cache=cache)
    image[0, 0] ^= 1
    live_registrar.register(image, K0, halves[0], image_cache=cache)
    assert len(calls) == 5
