"""Property tests of a2si_ros.conversions: random valid layouts round-trip; random malformed
messages raise ConversionError and nothing else."""
from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rclpy")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField  # noqa: E402

from a2si_ros.conversions import (IMAGE_ENCODINGS, ConversionError, Undistorter,  # noqa: E402
                                  camera_info_to_K, cloud_to_numpy, compressed_image_to_numpy,
                                  image_to_numpy, make_pose_with_covariance, matrix_to_pose,
                                  numpy_to_cloud, numpy_to_compressed_image, numpy_to_image,
                                  pose_msg_to_matrix, pose_to_matrix, to_model_image)

SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


@st.composite
def images(draw):
    enc = draw(st.sampled_from(sorted(IMAGE_ENCODINGS)))
    h, w = draw(st.integers(1, 12)), draw(st.integers(1, 12))
    channels, kind, order = IMAGE_ENCODINGS[enc]
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    hi = 65535 if kind == "u2" else 255
    shape = (h, w) if order is None else (h, w, 3)
    arr = rng.integers(0, hi + 1, shape).astype(np.uint16 if kind == "u2" else np.uint8)
    return enc, arr, draw(st.integers(0, 7)), draw(st.booleans())


@SETTINGS
@given(images())
def test_image_round_trip_any_padding_and_endianness(case):
    enc, arr, pad, big = case
    msg = numpy_to_image(arr, enc, step_padding=pad, big_endian=big)
    out = image_to_numpy(msg)
    assert out.shape == arr.shape
    assert np.array_equal(out, arr)
    model = to_model_image(out)
    assert model.dtype == np.uint8 and model.flags["C_CONTIGUOUS"] and model.shape == arr.shape


def test_image_views_are_zero_copy():
    arr = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    for enc in ("rgb8", "bgr8", "rgba8", "bgra8"):
        msg = numpy_to_image(arr, enc, step_padding=3)
        out = image_to_numpy(msg)
        assert not out.flags["OWNDATA"] and out.base is not None
        assert np.array_equal(out, arr)


def test_mono16_is_stretched_for_the_model():
    img = np.array([[0, 1023], [512, 256]], np.uint16)   # a 10-bit sensor
    out = to_model_image(image_to_numpy(numpy_to_image(img, "mono16")))
    assert out.dtype == np.uint8 and out.max() == 255 and out.min() == 0


@st.composite
def clouds(draw):
    n_rows = draw(st.integers(1, 4))
    width = draw(st.integers(1, 20))
    dtype = draw(st.sampled_from(["f4", "f8"]))
    size = 4 if dtype == "f4" else 8
    # x, y, z at distinct non-overlapping slots, in any order, inside a padded point
    slots = draw(st.permutations([0, 1, 2, 3, 4]))[:3]
    offsets = tuple(int(s) * size for s in slots)
    point_step = max(offsets) + size + draw(st.integers(0, 9))
    seed = draw(st.integers(0, 2**32 - 1))
    pts = np.random.default_rng(seed).normal(0, 10, (n_rows * width, 3)).astype(np.float32)
    bad = draw(st.lists(st.integers(0, n_rows * width - 1), max_size=5))
    for i in bad:
        pts[i, i % 3] = [np.nan, np.inf, -np.inf][i % 3]
    return pts, dtype, offsets, point_step, n_rows, draw(st.integers(0, 11)), draw(st.booleans())


@SETTINGS
@given(clouds())
def test_cloud_round_trip_any_layout(case):
    pts, dtype, offsets, point_step, rows, pad, big = case
    msg = numpy_to_cloud(pts, "map", dtype=dtype, offsets=offsets, point_step=point_step,
                         height=rows, row_padding=pad, big_endian=big)
    out = cloud_to_numpy(msg)
    finite = np.isfinite(pts).all(axis=1)
    assert out.dtype == np.float32 and out.shape == (finite.sum(), 3)
    assert np.array_equal(out, pts[finite])


@SETTINGS
@given(clouds(), st.sampled_from(["rgb", "rgba"]))
def test_cloud_colour_round_trip_any_layout(case, field):
    """Colour in and out of PointCloud2: rows stay aligned with the points that survive."""
    pts, dtype, offsets, point_step, rows, pad, big = case
    colors = np.random.default_rng(len(pts)).integers(0, 256, (len(pts), 3), np.uint8)
    size = 4 if dtype == "f4" else 8
    color_end = -(-(max(offsets) + size) // 4) * 4 + 4
    msg = numpy_to_cloud(pts, "map", dtype=dtype, offsets=offsets,
                         point_step=max(point_step, color_end), height=rows, row_padding=pad,
                         big_endian=big, colors=colors, color_field=field)
    out, got = cloud_to_numpy(msg, with_colors=True)
    finite = np.isfinite(pts).all(axis=1)
    assert np.array_equal(out, pts[finite])
    assert got.dtype == np.uint8 and np.array_equal(got, colors[finite])
    assert np.array_equal(cloud_to_numpy(msg), out)            # colour-blind callers unchanged


def test_cloud_rgb_is_pcl_packing_and_absent_colour_is_none():
    pts = np.zeros((2, 3), np.float32)
    msg = numpy_to_cloud(pts, colors=np.array([[255, 0, 0], [1, 2, 3]], np.uint8))
    (rgb,) = [f for f in msg.fields if f.name == "rgb"]
    assert rgb.datatype == PointField.FLOAT32 and rgb.offset == 12 and msg.point_step == 16
    raw = np.frombuffer(bytes(msg.data), np.uint8).reshape(2, 16)
    # PCL: the float's bits are 0x00RRGGBB (little endian here)
    assert raw[:, 12:16].copy().view("<u4")[:, 0].tolist() == [0xFF0000, 0x010203]
    assert cloud_to_numpy(numpy_to_cloud(pts), with_colors=True)[1] is None
    rgba = numpy_to_cloud(pts, colors=np.zeros((2, 3), np.uint8), color_field="rgba")
    assert rgba.fields[-1].datatype == PointField.UINT32
    assert np.frombuffer(bytes(rgba.data), np.uint8).reshape(2, 16)[:, 15].tolist() == [255, 255]
    rgba.fields[-1].offset = 14
    with pytest.raises(ConversionError, match="'rgba' at offset 14"):
        cloud_to_numpy(rgba, with_colors=True)
    assert cloud_to_numpy(rgba).shape == (2, 3)    # a broken colour field is read only on request
    rgba.fields[-1].offset, rgba.fields[-1].datatype = 12, PointField.UINT8
    with pytest.raises(ConversionError, match="'rgba' is u1"):
        cloud_to_numpy(rgba, with_colors=True)


def _smooth_rgb(h=48, w=64) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w]
    return np.stack([u * 255 // w, v * 255 // h, (u + v) * 255 // (h + w)], 2).astype(np.uint8)


def test_compressed_jpeg_and_png_decode_to_rgb():
    img = _smooth_rgb()
    png = compressed_image_to_numpy(numpy_to_compressed_image(img, "png"))
    assert png.shape == img.shape and np.array_equal(png, img)        # lossless, RGB order
    jpg = compressed_image_to_numpy(numpy_to_compressed_image(img, "jpeg", quality=98))
    assert jpg.shape == img.shape and np.abs(jpg.astype(int) - img).mean() < 3
    mono = compressed_image_to_numpy(numpy_to_compressed_image(img[:, :, 1], "png"))
    assert mono.ndim == 2 and np.array_equal(mono, img[:, :, 1])
    deep = (img[:, :, 0].astype(np.uint16) * 4)                        # a 10-bit sensor
    out = compressed_image_to_numpy(numpy_to_compressed_image(deep, "png"))
    assert out.dtype == np.uint16 and np.array_equal(out, deep)
    assert to_model_image(out).max() == 255


def test_compressed_image_refusals_name_the_problem():
    img = _smooth_rgb()
    for fmt in ("jpeg", "png"):
        with pytest.raises(ConversionError, match="too large by its .*header.*not decoded"):
            compressed_image_to_numpy(numpy_to_compressed_image(img, fmt), max_pixels=1000)
    bad = numpy_to_compressed_image(img, "png")
    bad.data = b"\x89PNG but then garbage"
    with pytest.raises(ConversionError, match="could not be decoded"):
        compressed_image_to_numpy(bad)
    bad.data = b""
    with pytest.raises(ConversionError, match="empty"):
        compressed_image_to_numpy(bad)
    bad.format = "16UC1; compressedDepth png"
    with pytest.raises(ConversionError, match="compressedDepth"):
        compressed_image_to_numpy(bad)


def test_opencv_encoding_aliases():
    img = _smooth_rgb(4, 5)
    bgr = numpy_to_image(img[:, :, ::-1], "rgb8")
    bgr.encoding = "8UC3"                  # OpenCV's order: the bytes are B, G, R
    assert np.array_equal(image_to_numpy(bgr), img[:, :, ::-1][:, :, ::-1])
    raw = numpy_to_image(img, "bgr8")
    raw.encoding = "8UC3"
    assert np.array_equal(image_to_numpy(raw), img)
    mono = numpy_to_image(img[:, :, 0], "mono8")
    mono.encoding = "8UC1"
    assert np.array_equal(image_to_numpy(mono), img[:, :, 0])
    deep = numpy_to_image(np.array([[0, 1023], [512, 256]], np.uint16), "mono16")
    deep.encoding = "16UC1"                # depth-camera IR / mono16 under its OpenCV name
    out = to_model_image(image_to_numpy(deep))
    assert out.dtype == np.uint8 and out.max() == 255 and out.min() == 0


def test_rectified_camera_info_uses_P_and_skips_undistortion():
    msg = _info(K0, (-0.3, 0.05, 0, 0, 0))
    P = np.array([[40.0, 0, 30, -4.0], [0, 41.0, 22, 0], [0, 0, 1, 0]])   # a stereo right camera
    msg.p = [float(v) for v in P.reshape(-1)]
    K, D, _, size = camera_info_to_K(msg, rectified=True)
    assert np.array_equal(K, P[:, :3]) and len(D) == 0 and size == (64, 48)
    img = np.random.default_rng(0).integers(0, 255, (48, 64), np.uint8)
    assert Undistorter()(img, K, D, "plumb_bob") is img              # not undistorted twice
    K_raw, D_raw, _, _ = camera_info_to_K(msg)
    assert np.array_equal(K_raw, K0) and Undistorter.needed(D_raw)
    with pytest.raises(ConversionError, match="camera_info P has non-positive focal"):
        camera_info_to_K(_info(K0), rectified=True)                  # P left all zero


def _mutate_image(msg: Image, what: int, value: int) -> Image:
    if what == 0:
        msg.height = value
    elif what == 1:
        msg.width = value
    elif what == 2:
        msg.step = value
    elif what == 3:
        msg.data = bytes(msg.data)[: value % max(len(msg.data), 1)]
    elif what == 4:
        msg.encoding = ["yuv422", "", "32FC1", "RGB8", "bayer_rggb8"][value % 5]
    elif what == 5:
        msg.height, msg.width = value, value
    return msg


@SETTINGS
@given(images(), st.integers(0, 5), st.integers(0, 5000))
def test_malformed_images_raise_conversion_error_only(case, what, value):
    enc, arr, pad, big = case
    msg = _mutate_image(numpy_to_image(arr, enc, step_padding=pad, big_endian=big), what, value)
    try:
        out = image_to_numpy(msg, max_pixels=10_000)
    except ConversionError as exc:
        assert str(exc)
        return
    # accepted: the mutation happened to leave a consistent message
    channels = IMAGE_ENCODINGS[msg.encoding][0]
    assert out.shape[:2] == (msg.height, msg.width)
    assert msg.step >= msg.width * channels and len(msg.data) >= msg.step * (msg.height - 1)


def _mutate_cloud(msg: PointCloud2, what: int, value: int) -> PointCloud2:
    if what == 0:
        msg.fields = [f for f in msg.fields if f.name != "xyz"[value % 3]]
    elif what == 1:
        msg.fields[value % 3].datatype = [0, 1, 2, 3, 4, 5, 6, 9][value % 8]
    elif what == 2:
        msg.fields[value % 3].offset = value
    elif what == 3:
        msg.point_step = value % 64
    elif what == 4:
        msg.row_step = value % 256
    elif what == 5:
        msg.data = bytes(msg.data)[: value % max(len(msg.data), 1)]
    elif what == 6:
        msg.height, msg.width = value % 7, value
    elif what == 7:
        msg.fields[value % 3].count = 0
    return msg


@SETTINGS
@given(clouds(), st.integers(0, 7), st.integers(0, 5000))
def test_malformed_clouds_raise_conversion_error_only(case, what, value):
    pts, dtype, offsets, point_step, rows, pad, big = case
    msg = numpy_to_cloud(pts, "map", dtype=dtype, offsets=offsets, point_step=point_step,
                         height=rows, row_padding=pad, big_endian=big)
    msg = _mutate_cloud(msg, what, value)
    try:
        out = cloud_to_numpy(msg, max_points=100_000)
    except ConversionError as exc:
        assert str(exc)
        return
    assert out.ndim == 2 and out.shape[1] == 3 and np.isfinite(out).all()
    assert len(out) <= msg.height * msg.width


def test_cloud_errors_name_the_problem():
    pts = np.zeros((4, 3), np.float32)
    msg = numpy_to_cloud(pts)
    msg.fields[2].datatype = PointField.UINT16
    with pytest.raises(ConversionError, match="'z' is u2"):
        cloud_to_numpy(msg)
    with pytest.raises(ConversionError, match="too large"):
        cloud_to_numpy(numpy_to_cloud(np.zeros((50, 3))), max_points=10)


def _info(K, D=(), model="plumb_bob", w=64, h=48):
    msg = CameraInfo(width=w, height=h, distortion_model=model)
    msg.k = [float(v) for v in np.asarray(K).reshape(-1)]
    msg.d = [float(v) for v in D]
    return msg


K0 = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])


def test_camera_info_K_roi_binning():
    K, D, model, size = camera_info_to_K(_info(K0))
    assert np.allclose(K, K0) and size == (64, 48) and len(D) == 0
    msg = _info(K0)
    msg.binning_x = msg.binning_y = 2
    K, _, _, size = camera_info_to_K(msg)
    assert np.isclose(K[0, 0], 25) and np.isclose(K[1, 2], 12) and size == (32, 24)
    with pytest.raises(ConversionError, match="focal"):
        camera_info_to_K(_info(np.zeros((3, 3))))
    with pytest.raises(ConversionError, match="finite"):
        camera_info_to_K(_info(np.full((3, 3), np.nan)))


@SETTINGS
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=0,
                max_size=12), st.sampled_from(["plumb_bob", "rational_polynomial",
                                               "equidistant", "unknown", ""]))
def test_distortion_is_undistorted_or_refused(D, model):
    img = np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8)
    try:
        K, Dv, m, _ = camera_info_to_K(_info(K0, D, model))
        out = Undistorter()(img, K, Dv, m)
    except ConversionError as exc:
        assert str(exc)
        return
    assert out.shape == img.shape and out.dtype == np.uint8
    if not np.any(np.asarray(D) != 0):
        assert out is img


def test_undistortion_moves_pixels_and_caches_maps():
    img = np.zeros((48, 64), np.uint8)
    img[10, 5] = 255
    und = Undistorter()
    out = und(img, K0, np.array([-0.3, 0.05, 0, 0, 0]), "plumb_bob")
    assert out.shape == img.shape and not np.array_equal(out, img)
    maps = und._maps
    und(img, K0, np.array([-0.3, 0.05, 0, 0, 0]), "plumb_bob")
    assert und._maps is maps


@SETTINGS
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
       st.lists(st.floats(-100, 100), min_size=3, max_size=3))
def test_pose_round_trip(q, t):
    from scipy.spatial.transform import Rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.array(q) / np.linalg.norm(q)).as_matrix()
    T[:3, 3] = t
    assert np.allclose(pose_to_matrix(matrix_to_pose(T)), T, atol=1e-9)
    msg = make_pose_with_covariance(T, np.eye(6), "map", _stamp())
    assert np.allclose(pose_msg_to_matrix(msg), T, atol=1e-9)
    assert np.allclose(np.reshape(msg.pose.covariance, (6, 6)), np.eye(6))


def _stamp():
    from builtin_interfaces.msg import Time
    return Time(sec=1, nanosec=2)


def test_bad_poses_are_refused():
    p = matrix_to_pose(np.eye(4))
    p.orientation.w = 3.0
    with pytest.raises(ConversionError, match="unit quaternion"):
        pose_to_matrix(p)
    p.orientation.w = float("nan")
    with pytest.raises(ConversionError, match="non-finite"):
        pose_to_matrix(p)
    with pytest.raises(ConversionError, match="6x6"):
        make_pose_with_covariance(np.eye(4), np.eye(3), "map", _stamp())
