"""ROS message <-> numpy conversions for the registration node (no cv_bridge, no sensor_msgs_py).

Everything that reads a message validates it first and raises ``ConversionError`` (a
``ValueError``) naming the problem; no other exception type escapes for a malformed message.

- Images: rgb8, bgr8, rgba8, bgra8, mono8, mono16, any ``step`` padding, either endianness.
  ``image_to_numpy`` returns a zero-copy strided view of ``msg.data`` (channel reordering and
  alpha dropping are views too); ``to_model_image`` makes the one copy the model needs.
- PointCloud2: x, y, z as FLOAT32 or FLOAT64 at any offsets, any ``point_step`` /
  ``row_step``, organised (height > 1) or not, big- or little-endian (read through the
  matching numpy byte order); NaN/Inf points are dropped.
- CameraInfo: K, and D for the ``plumb_bob`` / ``rational_polynomial`` / ``equidistant``
  models. A non-zero D is handled by undistorting the image with OpenCV onto the same K
  (``Undistorter``), so the model always sees an ideal pinhole image; any other distortion
  model with a non-zero D is rejected. ROI and binning are folded into K.
- Poses: 4x4 ``T`` <-> geometry_msgs Pose / PoseStamped / PoseWithCovarianceStamped.
"""
from __future__ import annotations

import cv2
import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, PoseStamped, PoseWithCovarianceStamped
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField


class ConversionError(ValueError):
    """A ROS message that cannot be converted; the message says which field is wrong."""


# encoding -> (channels, numpy dtype, channel index order giving RGB (None for mono))
IMAGE_ENCODINGS: dict[str, tuple[int, str, tuple[int, ...] | None]] = {
    "rgb8": (3, "u1", (0, 1, 2)),
    "bgr8": (3, "u1", (2, 1, 0)),
    "rgba8": (4, "u1", (0, 1, 2)),
    "bgra8": (4, "u1", (2, 1, 0)),
    "mono8": (1, "u1", None),
    "mono16": (1, "u2", None),
}

_POINTFIELD_DTYPES = {PointField.INT8: "i1", PointField.UINT8: "u1", PointField.INT16: "i2",
                      PointField.UINT16: "u2", PointField.INT32: "i4", PointField.UINT32: "u4",
                      PointField.FLOAT32: "f4", PointField.FLOAT64: "f8"}

# Undistortion model names as sensor_msgs/distortion_models spells them.
_PINHOLE_MODELS = ("plumb_bob", "rational_polynomial")
_FISHEYE_MODELS = ("equidistant",)


def _buffer(data, what: str) -> memoryview:
    try:
        view = memoryview(data).cast("B")
    except TypeError as exc:
        raise ConversionError(f"{what}.data is not a byte buffer ({type(data).__name__})") from exc
    return view


def stamp_to_ns(stamp) -> int:
    """builtin_interfaces/Time -> integer nanoseconds (negative or overflowing fields refused)."""
    sec, nsec = int(stamp.sec), int(stamp.nanosec)
    if sec < 0 or not 0 <= nsec < 1_000_000_000:
        raise ConversionError(f"invalid stamp sec={sec} nanosec={nsec}")
    return sec * 1_000_000_000 + nsec


def ns_to_stamp(ns: int) -> Time:
    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


# CDR encapsulation ids of plain (not parameter-list) CDR and XCDR2 data; bit 0 = little endian.
_PLAIN_CDR = (0x0000, 0x0001, 0x0006, 0x0007)


def serialized_dims(raw: bytes) -> tuple[int, int] | None:
    """(height, width) of a serialized sensor_msgs/Image or PointCloud2, read without decoding
    it: both start with std_msgs/Header (int32 sec, uint32 nanosec, string frame_id) followed
    by uint32 height and width, 4-byte aligned in either CDR version. So a message far over a
    size limit is refused before a second copy of its payload is made. None when the bytes
    are not plain CDR or too short for those fields (the full decoding then decides).
    """
    view = memoryview(raw).cast("B")
    if len(view) < 4 + 12 or int.from_bytes(view[:2], "big") not in _PLAIN_CDR:
        return None
    order = "little" if view[1] & 1 else "big"
    body = view[4:]                       # alignment counts from the end of the encapsulation
    pos = 12 + int.from_bytes(body[8:12], order)
    pos += -pos % 4
    if len(body) < pos + 8:
        return None
    return int.from_bytes(body[pos:pos + 4], order), int.from_bytes(body[pos + 4:pos + 8], order)


# ----------------------------------------------------------------------------- images

def image_to_numpy(msg: Image, max_pixels: int | None = None) -> np.ndarray:
    """sensor_msgs/Image -> zero-copy view.

    Returns HxWx3 uint8 RGB for colour encodings (alpha dropped), HxW uint8 for mono8 and
    HxW uint16 (native byte order view of the wire order) for mono16.
    """
    enc = msg.encoding
    if enc not in IMAGE_ENCODINGS:
        raise ConversionError(f"unsupported image encoding '{enc}' "
                              f"(supported: {', '.join(IMAGE_ENCODINGS)})")
    channels, kind, order = IMAGE_ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise ConversionError(f"empty image ({w}x{h})")
    if max_pixels is not None and h * w > max_pixels:
        raise ConversionError(f"image too large: {w}x{h} > {max_pixels} pixels")
    itemsize = np.dtype(kind).itemsize
    row_bytes = w * channels * itemsize
    if step < row_bytes:
        raise ConversionError(f"image step {step} < width*bytes_per_pixel {row_bytes}")
    buf = _buffer(msg.data, "image")
    need = step * (h - 1) + row_bytes
    if len(buf) < need:
        raise ConversionError(f"image data has {len(buf)} bytes, {w}x{h} {enc} with step "
                              f"{step} needs {need}")
    dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    arr = np.ndarray(shape=(h, w, channels), dtype=dtype, buffer=buf,
                     strides=(step, channels * itemsize, itemsize))
    if order is None:
        return arr[:, :, 0]
    if order == (0, 1, 2):
        return arr[:, :, :3]
    return arr[:, :, 2::-1]


def to_model_image(img: np.ndarray) -> np.ndarray:
    """A converted image as the Registrar wants it: contiguous HxWx3 or HxW uint8.

    mono16 is contrast-stretched by the image's own maximum (10/12-bit sensors fill only
    the low bits, so a fixed /257 would hand the model a black image).
    """
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    img = img.astype(np.float32)
    peak = float(img.max())
    scale = 255.0 / peak if peak > 0 else 0.0
    return np.ascontiguousarray(np.clip(img * scale + 0.5, 0, 255).astype(np.uint8))


def numpy_to_image(img: np.ndarray, encoding: str, stamp: Time | None = None,
                   frame_id: str = "", step_padding: int = 0,
                   big_endian: bool = False) -> Image:
    """numpy -> sensor_msgs/Image. ``img`` is RGB (HxWx3) for colour encodings (alpha is
    written as 255) and HxW for mono; ``step_padding`` bytes of zeros end every row."""
    if encoding not in IMAGE_ENCODINGS:
        raise ConversionError(f"unsupported image encoding '{encoding}'")
    channels, kind, order = IMAGE_ENCODINGS[encoding]
    img = np.asarray(img)
    if order is None:
        if img.ndim != 2:
            raise ConversionError(f"{encoding} needs an HxW array, got shape {img.shape}")
        px = img[:, :, None]
    else:
        if img.ndim != 3 or img.shape[2] != 3:
            raise ConversionError(f"{encoding} needs an HxWx3 RGB array, got shape {img.shape}")
        px = img[:, :, list(order)]
        if channels == 4:
            px = np.concatenate([px, np.full(img.shape[:2] + (1,), 255, img.dtype)], axis=2)
    h, w = img.shape[:2]
    px = np.ascontiguousarray(px, dtype=np.dtype(kind).newbyteorder(">" if big_endian else "<"))
    rows = px.reshape(h, -1).view(np.uint8)
    if step_padding:
        rows = np.concatenate([rows, np.zeros((h, step_padding), np.uint8)], axis=1)
    msg = Image(height=h, width=w, encoding=encoding, is_bigendian=int(big_endian),
                step=rows.shape[1])
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.data = rows.tobytes()
    return msg


# ----------------------------------------------------------------------------- clouds

def cloud_to_numpy(msg: PointCloud2, max_points: int | None = None) -> np.ndarray:
    """sensor_msgs/PointCloud2 -> (N,3) float32 x, y, z with non-finite points dropped.

    ``max_points`` bounds height*width (a huge cloud is refused, not silently thinned).
    """
    h, w = int(msg.height), int(msg.width)
    pstep, rstep = int(msg.point_step), int(msg.row_step)
    if h <= 0 or w <= 0:
        raise ConversionError(f"empty point cloud ({w}x{h})")
    if max_points is not None and h * w > max_points:
        raise ConversionError(f"point cloud too large: {h * w} > {max_points} points")
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise ConversionError(f"point cloud has no field(s) {', '.join(missing)} "
                              f"(fields: {sorted(fields) or 'none'})")
    order = ">" if msg.is_bigendian else "<"
    layout = []
    for name in "xyz":
        f = fields[name]
        if f.datatype not in (PointField.FLOAT32, PointField.FLOAT64):
            kind = _POINTFIELD_DTYPES.get(f.datatype, f"datatype {f.datatype}")
            raise ConversionError(f"point field '{name}' is {kind}, expected FLOAT32 or FLOAT64")
        if f.count < 1:
            raise ConversionError(f"point field '{name}' has count {f.count}")
        size = 4 if f.datatype == PointField.FLOAT32 else 8
        if f.offset < 0 or f.offset + size > pstep:
            raise ConversionError(f"point field '{name}' at offset {f.offset} (+{size} bytes) "
                                  f"does not fit point_step {pstep}")
        layout.append((int(f.offset), np.dtype(("f4" if size == 4 else "f8")).newbyteorder(order)))
    if rstep < w * pstep:
        raise ConversionError(f"row_step {rstep} < width*point_step {w * pstep}")
    buf = _buffer(msg.data, "point cloud")
    need = rstep * (h - 1) + w * pstep
    if len(buf) < need:
        raise ConversionError(f"point cloud data has {len(buf)} bytes, {w}x{h} points with "
                              f"point_step {pstep} and row_step {rstep} need {need}")
    out = np.empty((h, w, 3), np.float32)
    for axis, (offset, dtype) in enumerate(layout):
        out[:, :, axis] = np.ndarray(shape=(h, w), dtype=dtype, buffer=buf, offset=offset,
                                     strides=(rstep, pstep))
    out = out.reshape(-1, 3)
    return out[np.isfinite(out).all(axis=1)]


def numpy_to_cloud(points: np.ndarray, frame_id: str = "", stamp: Time | None = None,
                   dtype: str = "f4", offsets: tuple[int, int, int] | None = None,
                   point_step: int | None = None, height: int = 1, row_padding: int = 0,
                   big_endian: bool = False) -> PointCloud2:
    """(N,3) points -> PointCloud2 with any layout: x, y, z as ``dtype`` ('f4'/'f8') at
    ``offsets`` (default packed), ``point_step`` bytes per point, ``height`` rows (N must
    divide), ``row_padding`` extra bytes per row. Unused bytes are zero."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if dtype not in ("f4", "f8"):
        raise ConversionError(f"cloud dtype must be 'f4' or 'f8', got {dtype!r}")
    size = np.dtype(dtype).itemsize
    offsets = offsets or (0, size, 2 * size)
    point_step = point_step or max(offsets) + size
    if max(offsets) + size > point_step:
        raise ConversionError("field offsets do not fit point_step")
    n = len(points)
    if height < 1 or n % height:
        raise ConversionError(f"{n} points cannot form {height} rows")
    width = n // height
    row_step = width * point_step + row_padding
    raw = np.zeros((height, row_step), np.uint8)
    typed = np.dtype(dtype).newbyteorder(">" if big_endian else "<")
    for axis, off in enumerate(offsets):
        col = points[:, axis].astype(typed).reshape(height, width)
        view = raw[:, :width * point_step].reshape(height, width, point_step)
        view[:, :, off:off + size] = col.view(np.uint8).reshape(height, width, size)
    datatype = PointField.FLOAT32 if size == 4 else PointField.FLOAT64
    msg = PointCloud2(height=height, width=width, point_step=point_step, row_step=row_step,
                      is_bigendian=big_endian, is_dense=bool(np.isfinite(points).all()),
                      fields=[PointField(name=nm, offset=int(off), datatype=datatype, count=1)
                              for nm, off in zip("xyz", offsets)])
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.data = raw.tobytes()
    return msg


# ----------------------------------------------------------------------------- camera info

def camera_info_to_K(msg: CameraInfo) -> tuple[np.ndarray, np.ndarray, str, tuple[int, int]]:
    """sensor_msgs/CameraInfo -> (K (3,3) float64 of the delivered image, D (n,) float64,
    distortion model, (width, height) of the delivered image; (0, 0) when not given).

    ROI and binning (what the camera actually delivered) are folded into K and the size.
    """
    K = np.asarray(msg.k, dtype=np.float64)
    if K.shape != (9,) or not np.isfinite(K).all():
        raise ConversionError("camera_info K is not 9 finite numbers")
    K = K.reshape(3, 3).copy()
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConversionError(f"camera_info K has non-positive focal length "
                              f"(fx={K[0, 0]}, fy={K[1, 1]}); is the camera calibrated?")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise ConversionError(f"camera_info K is not a pinhole matrix (rows 2-3: {K[1:].tolist()})")
    D = np.asarray(msg.d, dtype=np.float64).reshape(-1)
    if not np.isfinite(D).all():
        raise ConversionError("camera_info D has non-finite coefficients")
    w, h = int(msg.width), int(msg.height)
    roi = msg.roi
    if roi.width > 0 and roi.height > 0:
        K[0, 2] -= roi.x_offset
        K[1, 2] -= roi.y_offset
        w, h = int(roi.width), int(roi.height)
    bx, by = max(int(msg.binning_x), 1), max(int(msg.binning_y), 1)
    if bx > 1 or by > 1:
        K[0] /= bx
        K[1] /= by
        w, h = w // bx, h // by
    return K, D, msg.distortion_model, (w, h)


class Undistorter:
    """Removes lens distortion onto the same K with cached OpenCV remap tables.

    The maps are rebuilt only when K, D, the model or the image size change, so a steady
    camera costs one ``cv2.remap`` per processed image (never per received image).
    """

    def __init__(self):
        self._key = None
        self._maps = None

    @staticmethod
    def needed(D: np.ndarray) -> bool:
        return bool(np.any(D != 0))

    def __call__(self, img: np.ndarray, K: np.ndarray, D: np.ndarray, model: str) -> np.ndarray:
        if not self.needed(D):
            return img
        h, w = img.shape[:2]
        key = (K.tobytes(), D.tobytes(), model, h, w)
        if key != self._key:
            self._maps = self._build(K, D, model, (w, h))
            self._key = key
        return cv2.remap(np.ascontiguousarray(img), *self._maps, interpolation=cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_CONSTANT)

    @staticmethod
    def _build(K, D, model, size):
        if model in _PINHOLE_MODELS:
            if len(D) not in (4, 5, 8, 12, 14):
                raise ConversionError(f"{model} distortion needs 4, 5, 8, 12 or 14 coefficients, "
                                      f"got {len(D)}")
            return cv2.initUndistortRectifyMap(K, D, None, K, size, cv2.CV_16SC2)
        if model in _FISHEYE_MODELS:
            if len(D) != 4:
                raise ConversionError(f"equidistant distortion needs 4 coefficients, got {len(D)}")
            return cv2.fisheye.initUndistortRectifyMap(K, D, np.eye(3), K, size, cv2.CV_16SC2)
        raise ConversionError(f"distortion model '{model}' with non-zero D is not supported "
                              f"(supported: {', '.join(_PINHOLE_MODELS + _FISHEYE_MODELS)})")


# ----------------------------------------------------------------------------- poses

def matrix_to_pose(T: np.ndarray) -> Pose:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ConversionError("pose matrix must be a finite 4x4 array")
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
    if q[3] < 0:  # one canonical sign keeps consecutive poses comparable
        q = -q
    p = Pose()
    p.position.x, p.position.y, p.position.z = (float(v) for v in T[:3, 3])
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = (float(v) for v in q)
    return p


def pose_to_matrix(pose: Pose) -> np.ndarray:
    """geometry_msgs/Pose -> 4x4; a quaternion whose norm is off 1 by > 1 % is refused."""
    t = np.array([pose.position.x, pose.position.y, pose.position.z], np.float64)
    q = np.array([pose.orientation.x, pose.orientation.y, pose.orientation.z,
                  pose.orientation.w], np.float64)
    if not (np.isfinite(t).all() and np.isfinite(q).all()):
        raise ConversionError("pose has non-finite position or orientation")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 0.01:
        raise ConversionError(f"pose orientation is not a unit quaternion (norm {norm:.4f})")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q / norm).as_matrix()
    T[:3, 3] = t
    return T


def make_pose_stamped(T: np.ndarray, frame_id: str, stamp: Time) -> PoseStamped:
    msg = PoseStamped(pose=matrix_to_pose(T))
    msg.header.frame_id = frame_id
    msg.header.stamp = stamp
    return msg


def make_pose_with_covariance(T: np.ndarray, covariance: np.ndarray, frame_id: str,
                              stamp: Time) -> PoseWithCovarianceStamped:
    """``covariance`` is 6x6 over (x, y, z, rotation about the frame's X, Y, Z) as in
    geometry_msgs/PoseWithCovariance; stored row-major."""
    cov = np.asarray(covariance, dtype=np.float64)
    if cov.shape != (6, 6) or not np.isfinite(cov).all():
        raise ConversionError("covariance must be a finite 6x6 array")
    msg = PoseWithCovarianceStamped()
    msg.header.frame_id = frame_id
    msg.header.stamp = stamp
    msg.pose.pose = matrix_to_pose(T)
    msg.pose.covariance = [float(v) for v in cov.reshape(-1)]
    return msg


def pose_msg_to_matrix(msg) -> np.ndarray:
    """PoseStamped or PoseWithCovarianceStamped -> 4x4 T (the pose of the child in
    ``msg.header.frame_id``)."""
    pose = msg.pose.pose if isinstance(msg, PoseWithCovarianceStamped) else msg.pose
    return pose_to_matrix(pose)

