"""Raw readers on the real 7-Scenes / RGB-D Scenes v2 samples in ../shared/data."""
import numpy as np
import pytest

from a2si_core.data.readers import (RGBDV2_DEPTH_SCALE, Frame, RGBDV2_K, open_reader,
                                    parse_frame_range, quaternion_pose)
from a2si_core.geometry import backproject_depth, invert_transform, is_rigid, project, transform_points


def _reprojection_residual(fa, fb):
    """Median |z_b(projected) - depth_b| of frame a's depth moved into frame b (metres)."""
    da, db = fa.load_depth(), fb.load_depth()
    pa, _ = backproject_depth(da, fa.K, stride=2)
    pb = transform_points(invert_transform(fb.T_world_from_cam) @ fa.T_world_from_cam, pa)
    uv, z = project(fb.K, pb)
    ui = np.round(uv).astype(int)
    ok = (ui[:, 0] >= 0) & (ui[:, 0] < db.shape[1]) & (ui[:, 1] >= 0) & (ui[:, 1] < db.shape[0])
    zb = db[ui[ok, 1], ui[ok, 0]]
    hit = zb > 0
    assert hit.mean() > 0.5
    return float(np.median(np.abs(zb[hit] - z[ok][hit])))


def test_7scenes_reads_and_frames_are_consistent(shared_data):
    root = shared_data / "7scenes"
    seqs = {(s.scene, s.name): s for s in open_reader("7scenes", root).sequences()}
    kitchen = seqs[("redkitchen", "seq-01")]
    assert len(kitchen.frames) == 600 and kitchen.split is None
    f = kitchen.frames[0]
    rgb, depth = f.load_color(), f.load_depth()
    assert rgb.shape == (480, 640, 3) and rgb.dtype == np.uint8
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    assert 0.5 < np.median(depth[depth > 0]) < 4.0 and depth.max() < 10.0  # 65535 is invalid
    np.testing.assert_allclose(f.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    assert is_rigid(f.T_world_from_cam, atol=1e-9)                          # re-orthonormalised
    for i in (0, 200, 448):
        assert _reprojection_residual(kitchen.frames[i], kitchen.frames[i + 1]) < 0.015
    # a far frame is inconsistent (the check can fail)
    assert _reprojection_residual(kitchen.frames[0], kitchen.frames[5]) < 0.02
    wrong = Frame(**{**kitchen.frames[1].__dict__,
                     "T_world_from_cam": kitchen.frames[60].T_world_from_cam})
    with pytest.raises(AssertionError):
        assert _reprojection_residual(kitchen.frames[0], wrong) < 0.015


def test_7scenes_splits_and_frame_ranges(shared_data):
    root = shared_data / "7scenes"
    names = lambda split: sorted(s.name for s in open_reader("7scenes", root, split=split,
                                                               scenes=["stairs"]).sequences())
    assert names("test") == ["seq-01", "seq-04"]                # TestSplit.txt
    assert names("train") == ["seq-02"] and names("val") == ["seq-03"]
    train = next(open_reader("7scenes", root, scenes=["redkitchen"], frames=range(0, 450)).sequences())
    val = next(open_reader("7scenes", root / "redkitchen", frames=parse_frame_range("450:")).sequences())
    assert [f.index for f in train.frames] == list(range(450))
    assert [f.index for f in val.frames] == list(range(450, 600))
    with pytest.raises(ValueError):
        parse_frame_range("10:5")
    with pytest.raises(ValueError):
        open_reader("kitti", root)


def test_rgbdv2_real_frame_depth_scale(shared_data):
    folder = shared_data / "rgbd-scenes-v2" / "imgs" / "scene_unknown"
    f = Frame("scene_unknown", "scene_unknown", 0, folder / "00000-color.png",
              folder / "00000-depth.png", np.eye(4), RGBDV2_K, RGBDV2_DEPTH_SCALE)
    depth = f.load_depth()
    assert f.load_color().shape == (480, 640, 3)
    assert np.median(depth[depth > 0]) == pytest.approx(1.26, abs=0.03)


def test_rgbdv2_real_pose_files(shared_data):
    from a2si_core.data.readers import read_rgbdv2_poses
    poses = read_rgbdv2_poses(shared_data / "rgbd-scenes-v2" / "pc" / "01.pose")
    assert len(poses) == 888
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    assert all(is_rigid(T, atol=1e-9) for T in poses)
    steps = [np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(poses, poses[1:])]
    assert np.median(steps) < 0.05                              # hand-held, smooth
    q = quaternion_pose(np.cos(0.25), 0, 0, np.sin(0.25), 1, 2, 3)   # 0.5 rad about z
    assert q[0, 0] == pytest.approx(np.cos(0.5)) and q[1, 0] == pytest.approx(np.sin(0.5))
