"""Raw readers: the real 7-Scenes / RGB-D Scenes v2 samples in ../shared/data, and small fake
layouts with malformed pose / intrinsics files."""
import re

import cv2
import numpy as np
import pytest

from a2si_core.data.readers import (RGBDV2_DEPTH_SCALE, DepthCamera, Frame, RGBDV2_K,
                                    SEVEN_SCENES_K, SEVEN_SCENES_T_COLOR_FROM_DEPTH, load_depth,
                                    open_reader, parse_frame_range, quaternion_pose)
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
    np.testing.assert_allclose(f.K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])   # colour camera
    np.testing.assert_allclose(f.depth_camera.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    assert is_rigid(f.T_world_from_cam, atol=1e-9)                          # re-orthonormalised
    for i in (0, 200, 448):
        assert _reprojection_residual(kitchen.frames[i], kitchen.frames[i + 1]) < 0.015
    # a far frame is inconsistent (the check can fail)
    assert _reprojection_residual(kitchen.frames[0], kitchen.frames[5]) < 0.02
    wrong = Frame(**{**kitchen.frames[1].__dict__,
                     "T_world_from_cam": kitchen.frames[60].T_world_from_cam})
    with pytest.raises(AssertionError):
        assert _reprojection_residual(kitchen.frames[0], wrong) < 0.015


def _edge_distance(depth, rgb):
    """Mean distance (px, capped at 15) of depth discontinuities to the nearest colour edge."""
    edges = cv2.Canny(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), 50, 150) > 0
    dist = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 3)
    jump = np.zeros(depth.shape, bool)
    jump[:, 1:] = (np.abs(np.diff(depth, axis=1)) > 0.1) & (depth[:, 1:] > 0) & (depth[:, :-1] > 0)
    return float(np.minimum(dist[jump], 15).mean())


def test_7scenes_depth_is_registered_to_colour(shared_data):
    """Depth discontinuities sit closer to the colour image's edges once registered (the raw
    depth camera's are ~2 px further off on these frames)."""
    seq = next(open_reader("7scenes", shared_data / "7scenes" / "redkitchen",
                           frames=[0, 300, 500]).sequences())
    raw, registered = [], []
    for f in seq.frames:
        rgb = f.load_color()
        raw.append(_edge_distance(load_depth(f.depth_path, f.depth_scale, f.invalid_depth), rgb))
        registered.append(_edge_distance(f.load_depth(), rgb))
    assert np.mean(registered) < np.mean(raw) - 1.0, (raw, registered)


def test_depth_camera_register_geometry():
    """A depth pixel lands where its 3-D point projects in the colour camera; nearest wins."""
    K_c = np.array([[525.0, 0, 320], [0, 525.0, 240], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = -0.025                                    # colour camera 2.5 cm to the depth's +x
    cam = DepthCamera(SEVEN_SCENES_K, T)
    depth = np.zeros((480, 640), np.float32)
    depth[240, 437] = 2.0                               # x = (437-320)*2/585 = 0.4 m
    depth[100:110, 500:510] = 3.0
    out = cam.register(depth, K_c)
    u = round(525 * (0.4 - 0.025) / 2.0 + 320)
    assert out[240, u] == pytest.approx(2.0) and np.count_nonzero(out == 2.0) == 1
    assert out.shape == depth.shape and out.dtype == np.float32
    # two surfaces on one colour pixel: the nearer is kept
    two = np.zeros_like(depth)
    two[240, 320], two[240, 321] = 1.0, 1.0 + 1e-3
    assert np.count_nonzero(cam.register(two, SEVEN_SCENES_K @ np.diag([0.01, 0.01, 1]))) == 1
    assert cam.register(two, SEVEN_SCENES_K @ np.diag([0.01, 0.01, 1])).max() == 1.0
    assert DepthCamera(K_c, np.eye(4)).is_identity(K_c) and not cam.is_identity(K_c)


def test_7scenes_splits_and_frame_ranges(shared_data):
    root = shared_data / "7scenes"
    def names(split):
        return sorted(s.name for s in open_reader("7scenes", root, split=split,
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


# --- malformed files: every parse failure is a ValueError naming the file (and line) ---------

GOOD_POSE = "1 0 0 0.5\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
GOOD_K = "585 0 320\n0 585 240\n0 0 1\n"


def _fake_7scenes(root, pose=GOOD_POSE, intrinsics=GOOD_K):
    """A one-frame 7-Scenes scene under ``root`` whose pose / intrinsics text is given."""
    seq = root / "kitchen" / "seq-01"
    seq.mkdir(parents=True)
    cv2.imwrite(str(seq / "frame-000000.color.png"), np.zeros((4, 4, 3), np.uint8))
    cv2.imwrite(str(seq / "frame-000000.depth.png"), np.full((4, 4), 1000, np.uint16))
    (seq / "frame-000000.pose.txt").write_text(pose)
    if intrinsics is not None:
        (root / "kitchen" / "camera-intrinsics.txt").write_text(intrinsics)
    return seq


def _read_7scenes(root):
    return [f for s in open_reader("7scenes", root).sequences() for f in s.frames]


@pytest.mark.parametrize("remove, named", [
    ("frame-000000.pose.txt", "lacks frame-000000.pose.txt"),
    ("frame-000000.color.png", "lacks frame-000000.color.png|jpg")])
def test_7scenes_missing_file_is_named(tmp_path, remove, named):
    seq = _fake_7scenes(tmp_path)
    (seq / remove).unlink()
    with pytest.raises(ValueError, match=re.escape(named)):
        _read_7scenes(tmp_path)


def test_7scenes_fake_layout_reads(tmp_path):
    _fake_7scenes(tmp_path, pose="1.00001 0 0 0.5\n0 1 0 0\n\n0 0 1 0\n0 0 0 1\n")
    (f,) = _read_7scenes(tmp_path)
    # the file's pose is the depth camera's; the frame's is the colour camera's
    T_depth = np.array([[1, 0, 0, 0.5], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    np.testing.assert_allclose(
        f.T_world_from_cam, T_depth @ invert_transform(SEVEN_SCENES_T_COLOR_FROM_DEPTH), atol=1e-4)
    assert is_rigid(f.T_world_from_cam, atol=1e-9)
    np.testing.assert_array_equal(f.K, [[525, 0, 320], [0, 525, 240], [0, 0, 1]])
    assert f.depth_camera is not None and f.load_depth().shape == (4, 4)
    # one camera (what a2si-synth writes): no registration, the pose as written
    (tmp_path / "kitchen" / "color-intrinsics.txt").write_text(GOOD_K)
    (tmp_path / "kitchen" / "depth-to-color.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    (f,) = _read_7scenes(tmp_path)
    assert f.depth_camera is None and f.T_world_from_cam[0, 3] == 0.5
    np.testing.assert_array_equal(f.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    np.testing.assert_array_equal(f.load_depth(), np.ones((4, 4), np.float32))


@pytest.mark.parametrize("pose, problem", [
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "3 non-blank lines, expected the 4 rows"),
    ("1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n", ":2: 3 values, expected 4"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 x0\n0 0 0 1\n", ":3: 'x0' is not a number"),
    ("1 0 0 nan\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", ":1: non-finite"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 inf\n", ":4: non-finite"),
    ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", "last row of a rigid transform"),
    ("2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n", "no rotation"),              # scaled
    ("1 0 0 0\n0 1 0 0\n0 0 -1 0\n0 0 0 1\n", "no rotation"),             # mirrored
    ("", "0 non-blank lines"),
])
def test_7scenes_bad_pose_file_is_named(tmp_path, pose, problem):
    _fake_7scenes(tmp_path, pose=pose)
    with pytest.raises(ValueError) as err:
        _read_7scenes(tmp_path)
    assert "frame-000000.pose.txt" in str(err.value) and problem in str(err.value)


def test_7scenes_binary_pose_file_is_named(tmp_path):
    seq = _fake_7scenes(tmp_path)
    (seq / "frame-000000.pose.txt").write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ValueError, match=r"frame-000000\.pose\.txt: not a text file"):
        _read_7scenes(tmp_path)


@pytest.mark.parametrize("intrinsics, problem", [
    ("585 0 320\n0 585 240\n", "2 non-blank lines, expected the 3 rows"),
    ("585 0 320 1\n0 585 240\n0 0 1\n", ":1: 4 values, expected 3"),
    ("585 0 320\n0 five 240\n0 0 1\n", ":2: 'five' is not a number"),
    ("585 0 320\n0 585 240\n0 0 -inf\n", ":3: non-finite"),
    ("585 0 320\n0 585 240\n0 0 2\n", "not a pinhole K"),
    ("585 0 320\n0 -585 240\n0 0 1\n", "focal lengths must be positive"),
])
def test_7scenes_bad_intrinsics_file_is_named(tmp_path, intrinsics, problem):
    _fake_7scenes(tmp_path, intrinsics=intrinsics)
    with pytest.raises(ValueError) as err:
        _read_7scenes(tmp_path)
    assert "camera-intrinsics.txt" in str(err.value) and problem in str(err.value)


def _fake_rgbdv2(root, pose_text):
    scene = root / "imgs" / "scene_01"
    scene.mkdir(parents=True)
    for i in range(2):
        cv2.imwrite(str(scene / f"{i:05d}-color.png"), np.zeros((4, 4, 3), np.uint8))
        cv2.imwrite(str(scene / f"{i:05d}-depth.png"), np.full((4, 4), 10000, np.uint16))
    (root / "pc").mkdir()
    (root / "pc" / "01.pose").write_text(pose_text)


IDENTITY_LINE = "1 0 0 0 -0 -0 -0 \n"


def test_rgbdv2_fake_layout_reads(tmp_path):
    _fake_rgbdv2(tmp_path, IDENTITY_LINE + "\n0.999999 0 0 0.001 0.1 0.2 0.3\n")
    (seq,) = list(open_reader("rgbdv2", tmp_path).sequences())
    assert [f.index for f in seq.frames] == [0, 1]
    np.testing.assert_array_equal(seq.frames[0].T_world_from_cam, np.eye(4))
    np.testing.assert_allclose(seq.frames[1].T_world_from_cam[:3, 3], [0.1, 0.2, 0.3])


@pytest.mark.parametrize("second, problem", [
    ("1 0 0 0 0 0\n", ":2: 6 values, expected 7 (qw qx qy qz tx ty tz)"),
    ("1 0 0 0 0 0 0 0\n", ":2: 8 values, expected 7"),
    ("1 0 0 0 0,1 0 0\n", ":2: '0,1' is not a number"),
    ("1 0 0 0 0 nan 0\n", ":2: non-finite"),
    ("1 0 0 0 0 0 1e999\n", ":2: non-finite"),
    ("0 0 0 0 0 0 0\n", ":2: quaternion norm 0 is not 1"),
    ("2 0 0 0 0 0 0\n", ":2: quaternion norm 2 is not 1"),
])
def test_rgbdv2_bad_pose_line_is_named(tmp_path, second, problem):
    _fake_rgbdv2(tmp_path, IDENTITY_LINE + second)
    with pytest.raises(ValueError) as err:
        list(open_reader("rgbdv2", tmp_path).sequences())
    assert "01.pose" in str(err.value) and problem in str(err.value)
