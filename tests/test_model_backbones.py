"""Feature extractors: image ResNet-FPN, phase map, positional encodings, KPFCNN and its pyramid."""
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from a2si_core.config import make_config
from a2si_core.model.image_backbone import ImageBackbone
from a2si_core.model.phase import PhaseMapExtractor, phase_map, phase_spectrum_inverse
from a2si_core.model.kpconv import KPConv, kernel_disposition, kp_influence
from a2si_core.model.point_backbone import KPFCNN
from a2si_core.model.point_pyramid import (PointPyramid, build_point_pyramid, grid_subsample,
                                           radius_neighbors)
from a2si_core.model.superpoints import superpoint_patches
from a2si_core.model.positional import (FourierPositionalEncoding, center_points,
                                        normalize_pixel_coords)

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
MODEL_DIR = Path(__file__).resolve().parents[1] / "a2si_core" / "model"


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    """One intra-op thread: on a shared 2-core machine, busy-waiting OpenMP workers make these
    small ops several times slower with two threads (measured 20-37 s vs 7 s for this file)."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


def _room(n: int, seed: int = 0, size: float = 1.2) -> np.ndarray:
    """Three orthogonal square planes (floor + two walls), jittered: a tiny indoor-like cloud."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.0, size, (n, 2))
    k = n // 3
    pts = np.concatenate([
        np.c_[a[:k, 0], a[:k, 1], np.zeros(k)],
        np.c_[a[k:2 * k, 0], np.zeros(k), a[k:2 * k, 1]],
        np.c_[np.zeros(n - 2 * k), a[2 * k:, 0], a[2 * k:, 1]],
    ]) + rng.normal(0.0, 0.003, (n, 3))
    return pts.astype(np.float32)


def _small_point_cfg(preset: str, max_points: int = 3000):
    cfg = make_config(preset).point
    cfg.max_points = max_points
    return cfg


# ---------------------------------------------------------------------------- phase

def test_phase_map_is_real_and_scale_invariant():
    torch.manual_seed(0)
    image = torch.rand(2, 3, 48, 64) + torch.linspace(0, 1, 64)  # texture + a gradient
    complex_map = phase_spectrum_inverse(image)
    assert complex_map.imag.abs().max() < 1e-5 * complex_map.real.abs().max()
    base = phase_map(image)
    assert base.shape == image.shape and base.dtype == torch.float32
    for scale in (0.01, 3.7, 250.0):
        assert torch.allclose(phase_map(scale * image), base, atol=1e-4)
    # The map is a real transform of the image, not the identity or a constant.
    assert not torch.allclose(base, image / image.square().mean().sqrt(), atol=1e-2)
    assert base.std() > 0.1
    # Unit RMS per channel (the documented normalisation).
    rms = base.square().mean(dim=(-2, -1)).sqrt()
    assert torch.allclose(rms, torch.ones_like(rms), atol=1e-4)


def test_phase_map_rejects_bad_input():
    with pytest.raises(ValueError, match="B, C, H, W"):
        phase_map(torch.zeros(8, 8))


def test_phase_extractor_fuses_and_learns():
    torch.manual_seed(0)
    cfg = make_config("live")
    extractor = PhaseMapExtractor(cfg.phase, in_channels=1, coarse_channels=cfg.image.coarse_channels)
    image = torch.rand(1, 1, 64, 96)
    feats = torch.randn(1, cfg.image.coarse_channels, 8, 12, requires_grad=True)
    fused = extractor(image, feats)
    assert fused.shape == feats.shape
    # Zero-initialised fusion: the backbone's features pass through unchanged at the start.
    assert torch.allclose(fused, feats)
    fused.square().sum().backward()
    assert extractor.fuse.weight.grad.abs().sum() > 0
    with torch.no_grad():
        extractor.fuse.weight.normal_(0, 0.1)
    fused = extractor(image, feats)
    assert not torch.allclose(fused, feats)
    fused.square().sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in extractor.adaptor.parameters())
    with pytest.raises(ValueError, match="do not match"):
        extractor(torch.rand(1, 1, 64, 96), torch.randn(1, cfg.image.coarse_channels, 4, 4))


# ---------------------------------------------------------------------------- image backbone

@pytest.mark.parametrize("preset", ["live", "paper"])
def test_image_backbone_shapes(preset):
    torch.manual_seed(0)
    cfg = make_config(preset).image
    model = ImageBackbone(cfg)
    h, w = 32, 48
    image = torch.randn(2, cfg.in_channels, h, w)
    img_feats_c, img_feats_f = model(image)
    assert img_feats_c.shape == (2, cfg.coarse_channels, h // 8, w // 8)
    assert img_feats_f.shape == (2, cfg.fine_channels, h // cfg.fine_stride, w // cfg.fine_stride)
    assert torch.isfinite(img_feats_c).all() and torch.isfinite(img_feats_f).all()
    (img_feats_c.mean() + img_feats_f.mean()).backward()
    assert model.stem[0].weight.grad.abs().sum() > 0


@pytest.mark.parametrize("fine_stride", [1, 4, 8])
def test_image_backbone_fine_strides(fine_stride):
    cfg = dataclasses.replace(make_config("live").image, fine_stride=fine_stride)
    _, img_feats_f = ImageBackbone(cfg)(torch.randn(1, 1, 32, 48))
    assert img_feats_f.shape == (1, cfg.fine_channels, 32 // fine_stride, 48 // fine_stride)


def test_image_backbone_rejects_bad_input():
    model = ImageBackbone(make_config("live").image)
    with pytest.raises(ValueError, match="multiples of 8"):
        model(torch.zeros(1, 1, 30, 40))
    with pytest.raises(ValueError, match="image must be"):
        model(torch.zeros(1, 3, 32, 40))


# ---------------------------------------------------------------------------- positional

def test_positional_encoding():
    enc = FourierPositionalEncoding(in_dim=2, num_freqs=10, out_dim=32)
    coords = torch.rand(3, 7, 2) * 2 - 1
    out = enc(coords)
    assert out.shape == (3, 7, 32)
    assert not torch.allclose(enc(coords[:, :1]), enc(coords[:, 1:2]))  # position matters
    uv = torch.tensor([[-0.5, -0.5], [319.5, 239.5], [159.5, 119.5]])
    assert torch.allclose(normalize_pixel_coords(uv, 240, 320),
                          torch.tensor([[-1.0, -1.0], [1.0, 1.0], [0.0, 0.0]]))
    pts = torch.randn(50, 3) * 2 + 5
    centred = center_points(pts)
    assert torch.allclose(centred.mean(0), torch.zeros(3), atol=1e-5)
    assert torch.allclose(centred[1] - centred[0], pts[1] - pts[0])  # no rescaling
    with pytest.raises(ValueError, match="coords"):
        enc(torch.zeros(4, 3))


# ---------------------------------------------------------------------------- point pre-processing

def test_radius_neighbors_matches_brute_force():
    rng = np.random.default_rng(1)
    support = rng.uniform(0, 1, (400, 3)).astype(np.float32)
    queries = rng.uniform(0, 1, (120, 3)).astype(np.float32)
    radius, limit = 0.15, 12
    idx = radius_neighbors(queries, support, radius, limit)
    assert idx.shape == (120, limit) and idx.dtype == np.int64
    dist = np.linalg.norm(queries[:, None] - support[None], axis=-1)
    for q in range(len(queries)):
        within = np.flatnonzero(dist[q] <= radius)
        expected = within[np.argsort(dist[q, within], kind="stable")][:limit]
        got = idx[q][idx[q] < len(support)]
        assert len(got) == len(expected)
        np.testing.assert_allclose(dist[q, got], dist[q, expected], rtol=1e-6)  # nearest first
        assert np.all(idx[q][len(got):] == len(support))                       # padding


def test_grid_subsample_one_centroid_per_voxel():
    rng = np.random.default_rng(2)
    pts = rng.uniform(-1, 1, (2000, 3)).astype(np.float32)
    voxel = 0.3
    sub = grid_subsample(pts, voxel)
    cells = np.floor(pts / voxel).astype(np.int64)
    uniq, inverse = np.unique(cells, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    assert sub.shape == (len(uniq), 3) and sub.dtype == np.float32
    sub_cells = np.floor(sub / voxel).astype(np.int64)
    assert len(np.unique(sub_cells, axis=0)) == len(sub)          # one point per voxel
    expected = np.stack([pts[inverse == i].mean(0) for i in range(len(uniq))])
    order = np.lexsort(sub_cells.T[::-1])
    np.testing.assert_allclose(sub[order], expected, atol=1e-5)  # centroids (uniq is lexsorted)
    with pytest.raises(ValueError, match="NaN"):
        grid_subsample(np.full((3, 3), np.nan), 0.1)
    with pytest.raises(ValueError, match="empty"):
        grid_subsample(np.zeros((0, 3)), 0.1)


@pytest.mark.parametrize("preset", ["live", "paper"])
def test_point_pyramid_structure(preset):
    cfg = _small_point_cfg(preset)
    pyramid = build_point_pyramid(_room(20000), cfg)
    assert pyramid.num_levels == cfg.num_stages
    assert len(pyramid.points[0]) <= cfg.max_points
    for level, pts in enumerate(pyramid.points):
        n = len(pts)
        assert pts.dtype == torch.float32 and pts.shape == (n, 3)
        nb = pyramid.neighbors[level]
        assert nb.dtype == torch.long and nb.shape == (n, cfg.neighbor_limits[level])
        assert nb.min() >= 0 and nb.max() <= n
        assert torch.equal(nb[:, 0], torch.arange(n))  # every point is its own nearest neighbour
        if level + 1 < cfg.num_stages:
            n_next = len(pyramid.points[level + 1])
            assert n_next < n
            sub = pyramid.subsampling[level]
            assert sub.shape == (n_next, cfg.neighbor_limits[level]) and sub.max() <= n
            assert (sub[:, 0] < n).all()  # a voxel centroid always has support points nearby
            up = pyramid.upsampling[level]
            assert up.shape == (n, 1) and up.min() >= 0 and up.max() < n_next
    # Thinning is seeded: the same cloud gives the same pyramid.
    again = build_point_pyramid(_room(20000), cfg)
    assert all(torch.equal(a, b) for a, b in zip(pyramid.points, again.points))


def test_kernel_disposition_is_spread_and_deterministic():
    kp = kernel_disposition(15)
    assert kp.shape == (15, 3)
    np.testing.assert_array_equal(kp[0], 0.0)
    norms = np.linalg.norm(kp[1:], axis=1)
    assert abs(norms.mean() - 1.0) < 1e-9
    dist = np.linalg.norm(kp[:, None] - kp[None], axis=-1) + np.eye(15) * 10
    assert dist.min() > 0.8  # 14 points on a unit shell are at best ~1.0 apart
    np.testing.assert_array_equal(kp, kernel_disposition.__wrapped__(15))


def test_kpconv_matches_naive_formula():
    torch.manual_seed(3)
    q = torch.rand(5, 3)
    s = torch.rand(20, 3)
    feats = torch.randn(20, 4)
    idx = torch.from_numpy(radius_neighbors(q.numpy(), s.numpy(), 0.35, 6))
    assert (idx == 20).any() and (idx < 20).any()  # both real and padded neighbours occur
    kernel = torch.from_numpy(kernel_disposition(7)).float() * 0.3
    sigma = 0.25
    conv = KPConv(4, 3, 7)
    out = conv(feats, idx.clamp_max(19), kp_influence(q, s, idx, kernel, sigma))
    expected = torch.zeros(5, 3)
    for m in range(5):
        valid = [int(j) for j in idx[m] if j < 20]
        for j in valid:
            for k in range(7):
                w = max(0.0, 1.0 - float((s[j] - q[m] - kernel[k]).norm()) / sigma)
                expected[m] += w * feats[j] @ conv.weight[k]
        expected[m] /= max(len(valid), 1)
    assert torch.allclose(out, expected, atol=1e-5)


# ---------------------------------------------------------------------------- KPFCNN

@pytest.mark.parametrize("preset", ["live", "paper"])
def test_kpfcnn_forward_backward(preset):
    torch.manual_seed(0)
    cfg = _small_point_cfg(preset, max_points=1200)
    # A small room keeps the wide upper stages of the paper preset cheap (few superpoints).
    pyramid = build_point_pyramid(_room(6000, size=0.7), cfg)
    assert all(len(p) >= 8 for p in pyramid.points)
    model = KPFCNN(cfg)
    pcd_feats_c, pcd_feats_f = model(pyramid)
    assert pcd_feats_c.shape == (len(pyramid.points[-1]), cfg.coarse_channels)
    assert pcd_feats_f.shape == (len(pyramid.points[cfg.fine_stage]), cfg.fine_channels)
    assert torch.isfinite(pcd_feats_c).all() and torch.isfinite(pcd_feats_f).all()
    assert pcd_feats_f.std(0).mean() > 0  # points differ from each other
    (pcd_feats_c.square().mean() + pcd_feats_f.square().mean()).backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert model.encoders[0][0].conv.weight.grad.abs().sum() > 0
    assert model.encoders[-1][-1].conv.weight.grad.abs().sum() > 0


def test_kpfcnn_finite_under_autocast():
    """Half-precision autocast must not turn padded neighbours into NaN (geometry stays fp32)."""
    torch.manual_seed(0)
    cfg = _small_point_cfg("live", max_points=800)
    pyramid = build_point_pyramid(_room(3000), cfg)
    assert any((nb == len(p)).any() for nb, p in zip(pyramid.neighbors, pyramid.points))
    model = KPFCNN(cfg)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        pcd_feats_c, pcd_feats_f = model(pyramid)
    reference_c, _ = model(pyramid)
    assert torch.isfinite(pcd_feats_c.float()).all() and torch.isfinite(pcd_feats_f.float()).all()
    cos = torch.nn.functional.cosine_similarity(pcd_feats_c.float(), reference_c, dim=1)
    assert cos.mean() > 0.95


def test_kpfcnn_rejects_wrong_pyramid():
    cfg = _small_point_cfg("live")
    pyramid = build_point_pyramid(_room(3000), cfg)
    short = PointPyramid(pyramid.points[:2], pyramid.neighbors[:2], pyramid.subsampling[:1],
                         pyramid.upsampling[:1])
    with pytest.raises(ValueError, match="levels"):
        KPFCNN(cfg)(short)


# ---------------------------------------------------------------------------- superpoint patches

def test_superpoint_patches_partition():
    torch.manual_seed(4)
    points_f = torch.rand(600, 3)
    points_c = torch.rand(30, 3)
    points_c[-1] = 10.0  # far away: owns no fine point -> masked
    max_points, min_points = 16, 5
    patch_indices, patch_mask = superpoint_patches(points_f, points_c, max_points, min_points)
    assert patch_indices.shape == (30, max_points) and patch_mask.shape == (30,)
    assert patch_indices.dtype == torch.long and patch_mask.dtype == torch.bool
    dist = torch.cdist(points_f, points_c)
    owner = dist.argmin(1)
    counts = torch.bincount(owner, minlength=30)
    for c in range(30):
        kept = patch_indices[c][patch_indices[c] < 600]
        assert (owner[kept] == c).all()                       # kept points are nearest to c
        assert len(kept) == min(int(counts[c]), max_points)
        d = dist[kept, c]
        assert (d[1:] >= d[:-1]).all()                         # nearest first
        if counts[c] > max_points:                            # the nearest members were kept
            members = torch.nonzero(owner == c).squeeze(1)
            assert d.max() <= dist[members, c].sort().values[max_points - 1] + 1e-6
        assert bool(patch_mask[c]) == (int(counts[c]) >= min_points)
    assert not patch_mask[-1]
    assert (patch_indices[-1] == 600).all()


# ---------------------------------------------------------------------------- devices

def test_no_hard_coded_devices():
    files = sorted(MODEL_DIR.glob("*.py")) + [MODEL_DIR.parent / n for n in
                                              ("registrar.py", "pnp.py", "checkpoint.py")]
    assert len(files) >= 12
    for path in files:
        text = path.read_text()
        assert ".cuda(" not in text and "device=\"cuda\"" not in text, path.name


@pytest.mark.parametrize("device", DEVICES)
def test_outputs_follow_input_device(device):
    torch.manual_seed(0)
    cfg = make_config("live")
    image = torch.randn(1, 1, 32, 48, device=device)
    image_model = ImageBackbone(cfg.image).to(device)
    img_feats_c, img_feats_f = image_model(image)
    phase = PhaseMapExtractor(cfg.phase, 1, cfg.image.coarse_channels).to(device)
    fused = phase(image, img_feats_c)
    point_cfg = _small_point_cfg("live")
    pyramid = build_point_pyramid(_room(3000), point_cfg).to(device)
    assert all(t.device.type == device for t in pyramid.points + pyramid.neighbors)
    pcd_feats_c, pcd_feats_f = KPFCNN(point_cfg).to(device)(pyramid)
    patch_indices, patch_mask = superpoint_patches(pyramid.points[0], pyramid.points[-1], 8, 2)
    enc = FourierPositionalEncoding(3, 4, 16).to(device)
    pos = enc(center_points(pyramid.points[-1]))
    uv = normalize_pixel_coords(torch.zeros(4, 2, device=device), 32, 48)
    for t in (img_feats_f, fused, pcd_feats_c, pcd_feats_f, patch_indices, patch_mask, pos, uv):
        assert t.device.type == device


def test_superpoint_tree_and_dense_paths_agree():
    """CPU uses a KD-tree, accelerators the dense distance matrix: same owners and distances."""
    from a2si_core.model.superpoints import _nearest_superpoint
    torch.manual_seed(5)
    points_f, points_c = torch.rand(2000, 3), torch.rand(70, 3)
    d_tree, i_tree = _nearest_superpoint(points_f, points_c, use_tree=True)
    d_dense, i_dense = _nearest_superpoint(points_f, points_c, use_tree=False)
    assert i_tree.dtype == i_dense.dtype == torch.long
    assert torch.equal(i_tree, i_dense)
    assert torch.allclose(d_tree, d_dense, atol=2e-5)   # cdist uses |a|^2 + |b|^2 - 2ab
    for use_tree in (True, False):   # no fine points: empty, not an error
        d, i = _nearest_superpoint(points_f[:0], points_c, use_tree=use_tree)
        assert d.shape == i.shape == (0,)


def test_gather_rows_matches_advanced_indexing_with_gradients():
    from a2si_core.model.kpconv import gather_rows
    torch.manual_seed(6)
    base = torch.randn(8, 50)
    index = torch.randint(0, 50, (30, 7))
    grads = []
    for fn in (lambda x: x[index], lambda x: gather_rows(x, index)):
        x = base.clone().t().requires_grad_(True)
        out = fn(x)                                    # x is a transposed (non-contiguous) view
        assert out.shape == (30, 7, 8)
        (out * torch.arange(8.0)).sum().backward()
        grads.append((out.detach(), x.grad))
    assert torch.equal(grads[0][0], grads[1][0]) and torch.allclose(grads[0][1], grads[1][1])
