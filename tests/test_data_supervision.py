"""Overlap and patch supervision on hand-made geometry with known answers."""
import cv2
import numpy as np
import pytest

from a2si_core.data.fragments import fuse_fragment, image_fragment_overlap
from a2si_core.data.readers import Frame
from a2si_core.data.supervision import gt_correspondences, grid_patch_map, patch_overlaps
from a2si_core.geometry import make_transform

K = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
H, W = 120, 160


def _plane_frame(tmp_path, name, valid_cols=slice(None), T=np.eye(4), z=2.0):
    """A frame looking at a fronto-parallel wall at z metres; only ``valid_cols`` have depth."""
    depth = np.zeros((H, W), np.uint16)
    depth[:, valid_cols] = int(z * 1000)
    color = np.full((H, W, 3), 128, np.uint8)
    cv2.imwrite(str(tmp_path / f"{name}.depth.png"), depth)
    cv2.imwrite(str(tmp_path / f"{name}.color.png"), color)
    return Frame("s", "seq-01", 0, tmp_path / f"{name}.color.png", tmp_path / f"{name}.depth.png",
                 T, K, 1e-3)


def test_overlap_is_the_covered_share_of_the_image(tmp_path):
    full = _plane_frame(tmp_path, "full")
    half = fuse_fragment([_plane_frame(tmp_path, "half", slice(0, W // 2))])
    assert image_fragment_overlap(full, half) == pytest.approx(0.5, abs=0.03)
    assert image_fragment_overlap(full, fuse_fragment([full])) == pytest.approx(1.0)
    # the same wall 10 cm farther away is not the same surface
    away = fuse_fragment([_plane_frame(tmp_path, "far", z=2.1)])
    assert image_fragment_overlap(full, away) == 0.0
    # a camera moved 1 m sideways sees half of its wall covered by the first camera's view
    moved = _plane_frame(tmp_path, "moved", T=make_transform(np.eye(3), [2.0 * 80 / 300, 0, 0]))
    assert image_fragment_overlap(moved, fuse_fragment([full])) == pytest.approx(0.5, abs=0.03)


def _wall_cloud(step=0.01):
    """Points of the wall z = 2 seen by the camera, on a regular grid (cloud frame = camera)."""
    xs = np.arange(-80 * 2 / 300, 80 * 2 / 300, step)
    ys = np.arange(-60 * 2 / 300, 60 * 2 / 300, step)
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, 2.0)], 1).astype(np.float32)


def test_gt_correspondences_thresholds_and_mutuality():
    depth = np.full((H, W), 2.0, np.float32)
    pts = _wall_cloud(0.02)
    pix, idx = gt_correspondences(depth, K, pts, np.eye(4))
    assert len(pix) == len(pts)                           # every point finds its own pixel
    assert len(np.unique(idx)) == len(idx)
    # far points are refused by the 3-D test, even though they project onto the image
    T = make_transform(np.eye(3), [0, 0, 0.04])
    assert len(gt_correspondences(depth, K, pts, T)[0]) == 0
    T = make_transform(np.eye(3), [0, 0, 0.03])
    assert len(gt_correspondences(depth, K, pts, T)[0]) > 0.9 * len(pts)
    # one candidate pixel, one point 3 cm beside its surface point: 4.5 px away in the image
    one_px, one_pt = np.array([[80, 60]]), np.array([[0.03, 0.0, 2.0]], np.float32)
    pix1, idx1 = gt_correspondences(depth, K, one_pt, np.eye(4), pixels=one_px)
    assert pix1.tolist() == [[80, 60]] and idx1.tolist() == [0]
    assert len(gt_correspondences(depth, K, one_pt, np.eye(4), pixels=one_px,
                                  max_reproj_px=4.0)[0]) == 0
    assert len(gt_correspondences(depth, K, one_pt, np.eye(4), pixels=one_px,
                                  max_dist_3d=0.025)[0]) == 0
    with pytest.raises(ValueError):
        gt_correspondences(depth[None], K, pts, np.eye(4))


def test_patch_overlaps_bilateral_on_a_split_wall():
    depth = np.full((H, W), 2.0, np.float32)
    depth[:, W // 2:] = 0.0                                 # the right half has no depth
    pts = _wall_cloud(0.01)
    point_patch = (pts[:, 0] >= 0).astype(np.int64)         # 0: left half, 1: right half
    pixel_patch = grid_patch_map(H, W, 1, 2)                # image patches: left, right
    po = patch_overlaps(depth, K, pts, np.eye(4), pixel_patch, point_patch)
    assert po.overlap.shape == (2, 2)
    assert po.img_ratio[0, 0] == pytest.approx(1.0)         # every left pixel has a left point
    assert po.pcd_ratio[0, 0] == pytest.approx(1.0, abs=0.02)
    assert po.img_ratio[1].max() == 0.0                     # no depth, no overlap
    # the seam: left pixels near x = 0 also cover right points within 3.75 cm
    assert 0.0 < po.pcd_ratio[0, 1] < 0.1 and po.img_ratio[0, 1] < 0.1
    assert po.overlap[0, 0] == pytest.approx((po.img_ratio[0, 0] + po.pcd_ratio[0, 0]) / 2)
    with pytest.raises(ValueError):
        grid_patch_map(H, W, 7, 2)
