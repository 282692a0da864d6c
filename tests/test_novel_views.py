"""Novel views: fusion, z-buffered splatting, hole filling, pose perturbation, supervision."""
import cv2
import numpy as np
import pytest

from _views import pixel_grid_cloud, plane_cloud, synthetic_sequence
from a2si_core.data.fragments import fuse_fragment, image_fragment_overlap
from a2si_core.data.novel_views import (ColoredCloud, PerturbConfig, RenderConfig,
                                        fuse_colored_cloud, perturbed_view, render_view)
from a2si_core.data.readers import open_reader
from a2si_core.data.supervision import gt_correspondences
from a2si_core.geometry import invert_transform, make_transform, rotation_error_deg

K_SMALL = np.array([[200.0, 0.0, 79.5], [0.0, 200.0, 59.5], [0.0, 0.0, 1.0]])
SMALL = (120, 160)


def _errors(view, rgb, depth):
    """(share of the reference's valid pixels rendered, median |depth error| m, p90 m,
    mean |colour error| in DN) on the pixels valid in both."""
    both = view.valid & (depth > 0)
    dz = np.abs(view.depth[both] - depth[both])
    dc = np.abs(view.image.astype(float) - rgb.astype(float)).mean(-1)[both]
    return (both.sum() / (depth > 0).sum(), float(np.median(dz)), float(np.percentile(dz, 90)),
            float(dc.mean()))


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    scene, seq = synthetic_sequence(tmp_path_factory.mktemp("synth"))
    return scene, seq, fuse_colored_cloud(seq.frames)


def test_plane_renders_at_its_depth_and_colour():
    cloud = plane_cloud(2.0, 1.5, 0.01)
    view = render_view(cloud, np.eye(4), K_SMALL, SMALL)
    assert view.image.dtype == np.uint8 and view.image.shape == SMALL + (3,)
    assert view.depth.dtype == np.float32 and view.valid.dtype == bool
    assert view.coverage == 1.0
    assert np.abs(view.depth - 2.0).max() < 1e-4
    # the colour at each pixel is the plane's colour where the pixel's ray meets it
    vs, us = np.mgrid[0:SMALL[0], 0:SMALL[1]]
    x, y = (us - K_SMALL[0, 2]) * 2.0 / 200.0, (vs - K_SMALL[1, 2]) * 2.0 / 200.0
    expected = np.stack([40 + 180 * (x + 1.5) / 3.0, 40 + 180 * (y + 1.5) / 3.0], -1)
    assert np.abs(view.image[..., :2] - expected).max() < 2.0
    # usable as a frame: load_depth honours max_depth like Frame.load_depth
    assert not view.load_depth(max_depth=1.5).any() and view.load_color() is view.image


def test_nearest_surface_wins():
    far = plane_cloud(3.0, 2.0, 0.01)
    near = plane_cloud(1.0, 0.1, 0.005)        # a 20 cm square 1 m ahead: 40 px wide
    both = ColoredCloud(np.concatenate([far.points, near.points]),
                        np.concatenate([far.colors, near.colors]),
                        np.concatenate([far.counts, near.counts]), 0.01)
    view = render_view(both, np.eye(4), K_SMALL, SMALL)
    centre, corner = view.depth[50:70, 70:90], view.depth[:20, :20]
    assert np.allclose(centre, 1.0, atol=1e-3)
    assert np.allclose(corner, 3.0, atol=1e-3)


def test_holes_are_filled_only_where_neighbours_agree():
    # one point per pixel (discs < 1 px), one pixel column without points
    flat = pixel_grid_cloud(K_SMALL, SMALL, lambda u: 2.0, 0.01, skip_columns=[80])
    view = render_view(flat, np.eye(4), K_SMALL, SMALL)
    inner = slice(1, SMALL[0] - 1)
    assert view.valid[inner, 80].all()                  # a hole inside one surface
    assert np.allclose(view.depth[inner, 80], 2.0, atol=1e-4)
    no_fill = render_view(flat, np.eye(4), K_SMALL, SMALL, RenderConfig(hole_fill_radius=0))
    assert not no_fill.valid[:, 80].any()               # the hole exists before filling
    step = pixel_grid_cloud(K_SMALL, SMALL, lambda u: 2.0 if u < 80 else 3.0, 0.01,
                            skip_columns=[80])
    view = render_view(step, np.eye(4), K_SMALL, SMALL)
    assert not view.valid[:, 80].any()                  # between two depths: left invalid
    assert view.valid[inner, 79].all() and view.valid[inner, 81].all()


def test_render_reproduces_a_synthetic_recorded_and_novel_view(synth):
    """Exact frames of a procedural room: at a recorded pose the render matches the frame, at
    a pose 25 cm / 10 deg away it matches the room ray-cast there (where the frames saw it)."""
    scene, seq, cloud = synth
    f = seq.frames[len(seq.frames) // 2]
    view = render_view(cloud, f.T_world_from_cam, f.K, (480, 640))
    covered, dz_med, dz_p90, dc = _errors(view, f.load_color(), f.load_depth())
    assert covered > 0.99 and dz_med < 0.002 and dz_p90 < 0.02 and dc < 8.0, (covered, dz_med,
                                                                              dz_p90, dc)
    R, _ = cv2.Rodrigues(np.radians(10.0) * np.array([0.0, 1.0, 0.0]))
    T = f.T_world_from_cam @ make_transform(R, [0.2, 0.0, -0.15])
    view = render_view(cloud, T, f.K, (480, 640))
    rgb, depth, _ = scene.room.render(scene.T_room_from_world @ T, scene.K)
    rgb = np.round(rgb * 255).astype(np.uint8)
    covered, dz_med, dz_p90, dc = _errors(view, rgb, depth.astype(np.float32))
    assert covered > 0.6 and dz_med < 0.002 and dz_p90 < 0.02 and dc < 8.0, (covered, dz_med,
                                                                             dz_p90, dc)


def test_render_reproduces_a_real_recorded_view(shared_data):
    """Redkitchen frames 0-24 fused, rendered at frame 12's pose, against frame 12 (measured:
    100 % of its valid pixels rendered, median depth error 0.5 cm, p90 2.1 cm, colour error
    6.8 DN). A camera 5 cm off fails the same bounds, so they measure the pose."""
    root = shared_data / "7scenes" / "redkitchen"
    seq = next(open_reader("7scenes", root, frames=range(0, 25)).sequences())
    cloud = fuse_colored_cloud(seq.frames)
    f = seq.frames[12]
    rgb, depth = f.load_color(), f.load_depth(max_depth=6.0)
    covered, dz_med, dz_p90, dc = _errors(render_view(cloud, f.T_world_from_cam, f.K,
                                                      rgb.shape[:2]), rgb, depth)
    assert covered > 0.98 and dz_med < 0.01 and dz_p90 < 0.04 and dc < 10.0, (covered, dz_med,
                                                                              dz_p90, dc)
    off = f.T_world_from_cam @ make_transform(np.eye(3), [0.05, 0.0, 0.0])
    _, off_med, off_p90, off_dc = _errors(render_view(cloud, off, f.K, rgb.shape[:2]), rgb, depth)
    assert off_p90 > 0.04 or off_dc > 10.0, (off_med, off_p90, off_dc)


def test_perturbed_poses_respect_their_bounds():
    cloud = plane_cloud(2.5, 4.0, 0.02)
    cfg = PerturbConfig(max_translation=0.5, max_rotation_deg=25.0, min_coverage=0.8,
                        max_tries=30)
    T0 = make_transform(np.eye(3), [0.3, -0.2, 0.0])
    rng = np.random.default_rng(0)
    views = [perturbed_view(cloud, T0, K_SMALL, SMALL, rng, cfg) for _ in range(20)]
    assert all(v is not None for v in views)
    moved = [np.linalg.norm(v.T_recorded_from_cam[:3, 3]) for v in views]
    turned = [rotation_error_deg(np.eye(3), v.T_recorded_from_cam[:3, :3]) for v in views]
    assert max(moved) <= 0.5 and max(turned) <= 25.0
    assert max(moved) > 0.3 and max(turned) > 12.0           # the bounds are explored
    for v in views:
        assert np.allclose(v.view.T_world_from_cam, T0 @ v.T_recorded_from_cam)
        assert v.view.coverage >= 0.8
    again = perturbed_view(cloud, T0, K_SMALL, SMALL, np.random.default_rng(0), cfg)
    assert np.array_equal(again.view.image, views[0].view.image)          # seeded
    # a cloud that fills a few per cent of the image never passes the coverage test
    small = plane_cloud(2.5, 0.15, 0.02)
    assert perturbed_view(small, np.eye(4), K_SMALL, SMALL, rng, cfg) is None
    # nor a pose inside the cloud
    close = PerturbConfig(max_translation=0.5, min_coverage=0.0, min_clearance=3.0)
    assert perturbed_view(cloud, T0, K_SMALL, SMALL, rng, close) is None
    with pytest.raises(ValueError, match="min_coverage"):
        PerturbConfig(min_coverage=1.5)


def test_supervision_from_a_novel_view_gives_gt_correspondences(synth):
    """A view 25 cm / 12 deg off the recorded one against a fragment of the same frames: many
    GT pixel-point pairs with the novel pose, few with the recorded one."""
    scene, seq, cloud = synth
    fragment = fuse_fragment(seq.frames)
    f = seq.frames[len(seq.frames) // 2]
    R, _ = cv2.Rodrigues(np.radians(12.0) * np.array([1.0, 0.0, 0.0]))
    view = render_view(cloud, f.T_world_from_cam @ make_transform(R, [-0.15, 0.1, 0.17]), f.K,
                       (480, 640))
    T = invert_transform(view.T_world_from_cam) @ fragment.T_world_from_fragment
    pixels, idx = gt_correspondences(view.depth, f.K, fragment.points, T, pixel_stride=8)
    valid_sampled = int(view.valid[::8, ::8].sum())
    assert len(pixels) > 0.3 * valid_sampled, (len(pixels), valid_sampled)
    T_recorded = invert_transform(f.T_world_from_cam) @ fragment.T_world_from_fragment
    wrong, _ = gt_correspondences(view.depth, f.K, fragment.points, T_recorded, pixel_stride=8)
    assert len(wrong) < 0.2 * len(pixels), (len(wrong), len(pixels))
    # the view stands in for a frame in the pair protocol
    assert image_fragment_overlap(view, fragment) > 0.5


def test_fusion_averages_per_voxel_and_rejects_bad_input(synth):
    _, seq, cloud = synth
    assert cloud.points.dtype == np.float32 and cloud.colors.dtype == np.uint8
    assert cloud.counts.sum() > len(cloud)                     # frames overlap: samples merge
    cells = np.floor(cloud.points / cloud.voxel_size).astype(np.int64)
    assert len(np.unique(cells, axis=0)) >= 0.999 * len(cloud)     # one point per voxel
    coarse = cloud.downsample(0.05)
    assert coarse.counts.sum() == cloud.counts.sum() and len(coarse) < len(cloud)
    with pytest.raises(ValueError, match="finer"):
        coarse.downsample(0.01)
    with pytest.raises(ValueError, match="at least one frame"):
        fuse_colored_cloud([])
    with pytest.raises(ValueError, match="positive focal"):
        render_view(cloud, np.eye(4), np.zeros((3, 3)), SMALL)
