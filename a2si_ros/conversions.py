"""ROS message <-> numpy conversions for the registration node (no cv_bridge, no sensor_msgs_py).

Everything that reads a message validates it first and raises ``ConversionError`` (a
``ValueError``) naming the problem; no other exception type escapes for a malformed message.

- Images: rgb8, bgr8, rgba8, bgra8, mono8, mono16, any ``step`` padding, either endianness.
  ``image_to_numpy`` returns a zero-copy strided view of ``msg.data`` (channel reordering and
  alpha dropping are views too); ``to_model_image`` makes the one copy the model needs.
- Images: the OpenCV aliases 8UC1 (= mono8), 8UC3 / 8UC4 (= bgr8 / bgra8: OpenCV's own
  channel order) and 16UC1 (= mono16); sensor_msgs/CompressedImage (jpeg, png, anything
  ``cv2.imdecode`` reads) through ``compressed_image_to_numpy``, sized from the jpeg/png
  header before decoding.
- PointCloud2: x, y, z as FLOAT32 or FLOAT64 at any offsets, any ``point_step`` /
  ``row_step``, organised (height > 1) or not, big- or little-endian (read through the
  matching numpy byte order); NaN/Inf points are dropped. Colour on request: an ``rgb``
  field (FLOAT32 whose bits are 0x00RRGGBB, PCL's packing, or UINT32) or ``rgba`` (UINT32,
  alpha in the top byte, ignored) -> (N,3) uint8 RGB rows aligned with the points.
- CameraInfo: K (or P's 3x3 for an already rectified image), and D for the ``plumb_bob`` /
  ``rational_polynomial`` / ``equidistant`` models. A non-zero D is handled by undistorting
  the image with OpenCV onto the same K (``Undistorter``), so the model always sees an ideal
  pinhole image; any other distortion model with a non-zero D is rejected. ROI and binning
  are folded into K.
- Poses: 4x4 ``T`` <-> geometry_msgs Pose / PoseStamped / PoseWithCovarianceStamped.

Longer than 400 lines on purpose: one concept (message <-> numpy, validated), each message
type a short section with its reader and writer side by side; split, every section would
still share the same buffer and error helpers.
"""
from __future__ import annotations

from typing import Literal, overload

import cv2
import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, PoseStamped, PoseWithCovarianceStamped
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2, PointField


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
    # OpenCV type names that drivers publish instead; OpenCV's native channel order is BGR.
    "8UC1": (1, "u1", None),
    "8UC3": (3, "u1", (2, 1, 0)),
    "8UC4": (4, "u1", (2, 1, 0)),
    "16UC1": (1, "u2", None),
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
    """Integer nanoseconds -> builtin_interfaces/Time (the inverse of ``stamp_to_ns`` for
    non-negative stamps)."""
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


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic): they carry the size.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def compressed_dims(data: bytes | memoryview) -> tuple[int, int] | None:
    """(height, width) from a png or jpeg header without decoding the image, so a small
    message that would inflate past the pixel limit is refused first; None when the header
    is not png/jpeg or is cut short (decoding then decides)."""
    view = memoryview(data).cast("B")
    if bytes(view[:8]) == _PNG_SIGNATURE and len(view) >= 24:
        return int.from_bytes(view[20:24], "big"), int.from_bytes(view[16:20], "big")
    if bytes(view[:2]) != b"\xff\xd8":
        return None
    pos = 2
    while pos + 4 <= len(view):
        if view[pos] != 0xFF:
            return None
        marker = view[pos + 1]
        if marker == 0xFF:                 # fill byte before a marker
            pos += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # stand-alone markers carry no length
            pos += 2
            continue
        if marker in _JPEG_SOF:
            if pos + 9 > len(view):
                return None
            return (int.from_bytes(view[pos + 5:pos + 7], "big"),
                    int.from_bytes(view[pos + 7:pos + 9], "big"))
        pos += 2 + int.from_bytes(view[pos + 2:pos + 4], "big")
    return None


def compressed_image_to_numpy(msg: CompressedImage, max_pixels: int | None = None
                              ) -> np.ndarray:
    """sensor_msgs/CompressedImage (jpeg, png, ...) -> HxWx3 uint8 RGB, HxW uint8 or HxW
    uint16 (16-bit png), as ``image_to_numpy`` returns them; alpha is dropped. The size is
    checked against ``max_pixels`` from the header before decoding where it is png/jpeg."""
    if "compresseddepth" in msg.format.lower():
        raise ConversionError(f"compressed image format '{msg.format}' is a depth image "
                              "(compressedDepth), not a camera image")
    buf = _buffer(msg.data, "compressed image")
    if len(buf) == 0:
        raise ConversionError("empty compressed image")
    dims = compressed_dims(buf)
    if max_pixels is not None and dims is not None and dims[0] * dims[1] > max_pixels:
        raise ConversionError(f"image too large by its {msg.format or 'compressed'} header: "
                              f"{dims[1]}x{dims[0]} > {max_pixels} pixels; not decoded")
    img = cv2.imdecode(np.frombuffer(buf, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise ConversionError(f"compressed image ({len(buf)} bytes, format "
                              f"'{msg.format}') could not be decoded")
    if max_pixels is not None and img.shape[0] * img.shape[1] > max_pixels:
        raise ConversionError(f"image too large: {img.shape[1]}x{img.shape[0]} > "
                              f"{max_pixels} pixels")
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3:                      # OpenCV decodes to BGR(A)
        img = img[:, :, 2::-1]
    return img


def numpy_to_compressed_image(img: np.ndarray, fmt: str = "jpeg", stamp: Time | None = None,
                              frame_id: str = "", quality: int = 95) -> CompressedImage:
    """RGB HxWx3 or mono HxW -> CompressedImage in ``fmt`` ('jpeg' or 'png'), the way
    image_transport's compressed plugin publishes it."""
    if fmt not in ("jpeg", "png"):
        raise ConversionError(f"compressed format must be 'jpeg' or 'png', got {fmt!r}")
    img = np.asarray(img)
    bgr = img[:, :, ::-1] if img.ndim == 3 else img
    flags = [cv2.IMWRITE_JPEG_QUALITY, quality] if fmt == "jpeg" else []
    ok, data = cv2.imencode("." + ("jpg" if fmt == "jpeg" else "png"),
                            np.ascontiguousarray(bgr), flags)
    if not ok:
        raise ConversionError(f"OpenCV could not encode a {img.shape} {img.dtype} image as {fmt}")
    msg = CompressedImage(format=fmt)
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.data = data.tobytes()
    return msg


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

# Colour fields, in the order they are looked for: PCL packs 0x00RRGGBB into a FLOAT32
# 'rgb' (some drivers declare it UINT32); 'rgba' is UINT32 with alpha in the top byte.
COLOR_FIELDS = ("rgb", "rgba")
_COLOR_DATATYPES = (PointField.FLOAT32, PointField.UINT32, PointField.INT32)


@overload
def cloud_to_numpy(msg: PointCloud2, max_points: int | None = None, *,
                   with_colors: Literal[False] = False) -> np.ndarray: ...
@overload
def cloud_to_numpy(msg: PointCloud2, max_points: int | None = None, *,
                   with_colors: Literal[True]) -> tuple[np.ndarray, np.ndarray | None]: ...


def cloud_to_numpy(msg: PointCloud2, max_points: int | None = None, *,
                   with_colors: bool = False):
    """sensor_msgs/PointCloud2 -> (N,3) float32 x, y, z with non-finite points dropped.

    ``max_points`` bounds height*width (a huge cloud is refused, not silently thinned).
    ``with_colors``: returns ``(points, colors)``, colors (N,3) uint8 RGB of the same rows
    from the ``rgb`` / ``rgba`` field, or None when the cloud has neither.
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
    color = None
    if with_colors:
        name = next((n for n in COLOR_FIELDS if n in fields), None)
        if name is not None:
            f = fields[name]
            if f.datatype not in _COLOR_DATATYPES or f.count < 1:
                kind = _POINTFIELD_DTYPES.get(f.datatype, f"datatype {f.datatype}")
                raise ConversionError(f"point field '{name}' is {kind} x {f.count}, expected "
                                      "one packed FLOAT32 or UINT32")
            if f.offset < 0 or f.offset + 4 > pstep:
                raise ConversionError(f"point field '{name}' at offset {f.offset} (+4 bytes) "
                                      f"does not fit point_step {pstep}")
            color = int(f.offset)
    if rstep < w * pstep:
        raise ConversionError(f"row_step {rstep} < width*point_step {w * pstep}")
    buf = _buffer(msg.data, "point cloud")
    need = rstep * (h - 1) + w * pstep
    if len(buf) < need:
        raise ConversionError(f"point cloud data has {len(buf)} bytes, {w}x{h} points with "
                              f"point_step {pstep} and row_step {rstep} need {need}")
    out = np.empty((h, w, 3), np.float32)
    # a float64 coordinate beyond float32's range becomes inf, dropped below as not finite
    with np.errstate(over="ignore"):
        for axis, (offset, dtype) in enumerate(layout):
            out[:, :, axis] = np.ndarray(shape=(h, w), dtype=dtype, buffer=buf, offset=offset,
                                         strides=(rstep, pstep))
    out = out.reshape(-1, 3)
    finite = np.isfinite(out).all(axis=1)
    if not with_colors:
        return out[finite]
    if color is None:
        return out[finite], None
    # The float's bits are the packed colour: read them as an integer, never as a value.
    packed = np.ndarray(shape=(h, w), dtype=np.dtype("u4").newbyteorder(order), buffer=buf,
                        offset=color, strides=(rstep, pstep)).reshape(-1)[finite]
    rgb = np.stack([(packed >> 16) & 0xFF, (packed >> 8) & 0xFF, packed & 0xFF], axis=1)
    return out[finite], rgb.astype(np.uint8)


def numpy_to_cloud(points: np.ndarray, frame_id: str = "", stamp: Time | None = None,
                   dtype: str = "f4", offsets: tuple[int, int, int] | None = None,
                   point_step: int | None = None, height: int = 1, row_padding: int = 0,
                   big_endian: bool = False, colors: np.ndarray | None = None,
                   color_field: str = "rgb") -> PointCloud2:
    """(N,3) points -> PointCloud2 with any layout: x, y, z as ``dtype`` ('f4'/'f8') at
    ``offsets`` (default packed), ``point_step`` bytes per point, ``height`` rows (N must
    divide), ``row_padding`` extra bytes per row. Unused bytes are zero.

    ``colors`` (N,3) uint8 RGB add a ``color_field``: 'rgb' (FLOAT32 holding 0x00RRGGBB, as
    PCL and RViz read it) or 'rgba' (UINT32, alpha 255), 4-byte aligned after x, y, z."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if dtype not in ("f4", "f8"):
        raise ConversionError(f"cloud dtype must be 'f4' or 'f8', got {dtype!r}")
    size = np.dtype(dtype).itemsize
    offsets = offsets or (0, size, 2 * size)
    n = len(points)
    color_offset = None
    if colors is not None:
        if color_field not in COLOR_FIELDS:
            raise ConversionError(f"color_field must be one of {COLOR_FIELDS}, got {color_field!r}")
        colors = np.asarray(colors)
        if colors.shape != (n, 3) or colors.dtype != np.uint8:
            raise ConversionError(f"colors must be ({n}, 3) uint8, got {colors.shape} "
                                  f"{colors.dtype}")
        color_offset = -(-(max(offsets) + size) // 4) * 4
    end = max(offsets) + size if color_offset is None else color_offset + 4
    point_step = point_step or end
    if end > point_step:
        raise ConversionError("field offsets do not fit point_step")
    if height < 1 or n % height:
        raise ConversionError(f"{n} points cannot form {height} rows")
    width = n // height
    row_step = width * point_step + row_padding
    raw = np.zeros((height, row_step), np.uint8)
    view = raw[:, :width * point_step].reshape(height, width, point_step)
    typed = np.dtype(dtype).newbyteorder(">" if big_endian else "<")
    for axis, off in enumerate(offsets):
        col = points[:, axis].astype(typed).reshape(height, width)
        view[:, :, off:off + size] = col.view(np.uint8).reshape(height, width, size)
    datatype = PointField.FLOAT32 if size == 4 else PointField.FLOAT64
    fields = [PointField(name=nm, offset=int(off), datatype=datatype, count=1)
              for nm, off in zip("xyz", offsets)]
    if color_offset is not None:
        c = colors.astype(np.uint32)
        packed = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]
        if color_field == "rgba":
            packed |= np.uint32(0xFF000000)
        packed = packed.astype(np.dtype("u4").newbyteorder(">" if big_endian else "<"))
        view[:, :, color_offset:color_offset + 4] = \
            packed.reshape(height, width).view(np.uint8).reshape(height, width, 4)
        fields.append(PointField(name=color_field, offset=color_offset, count=1,
                                 datatype=PointField.FLOAT32 if color_field == "rgb"
                                 else PointField.UINT32))
    msg = PointCloud2(height=height, width=width, point_step=point_step, row_step=row_step,
                      is_bigendian=big_endian, is_dense=bool(np.isfinite(points).all()),
                      fields=fields)
    msg.header.frame_id = frame_id
    if stamp is not None:
        msg.header.stamp = stamp
    msg.data = raw.tobytes()
    return msg


# ----------------------------------------------------------------------------- camera info

def camera_info_to_K(msg: CameraInfo, rectified: bool = False
                     ) -> tuple[np.ndarray, np.ndarray, str, tuple[int, int]]:
    """sensor_msgs/CameraInfo -> (K (3,3) float64 of the delivered image, D (n,) float64,
    distortion model, (width, height) of the delivered image; (0, 0) when not given).

    ``rectified``: the image is already rectified (``image_rect``, image_proc's output), so
    its intrinsics are P's left 3x3 and D is returned empty (undistorting it again would
    warp it a second time). P's fourth column (a stereo baseline) is not used: the pose is of
    this camera's rectified frame. ROI and binning (what the camera actually delivered) are
    folded into K and the size.
    """
    if rectified:
        P = np.asarray(msg.p, dtype=np.float64)
        if P.shape != (12,) or not np.isfinite(P).all():
            raise ConversionError("camera_info P is not 12 finite numbers")
        K, what = P.reshape(3, 4)[:, :3].copy(), "P"
    else:
        K = np.asarray(msg.k, dtype=np.float64)
        if K.shape != (9,) or not np.isfinite(K).all():
            raise ConversionError("camera_info K is not 9 finite numbers")
        K, what = K.reshape(3, 3).copy(), "K"
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ConversionError(f"camera_info {what} has non-positive focal length "
                              f"(fx={K[0, 0]}, fy={K[1, 1]}); is the camera calibrated?")
    if not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise ConversionError(f"camera_info {what} is not a pinhole matrix "
                              f"(rows 2-3: {K[1:].tolist()})")
    D = np.zeros(0) if rectified else np.asarray(msg.d, dtype=np.float64).reshape(-1)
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
        """True when ``D`` has a non-zero coefficient, i.e. the image must be remapped."""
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
    """4x4 rigid transform -> geometry_msgs/Pose, the quaternion with w >= 0 (one sign, so
    consecutive poses compare); ConversionError for a non-finite or non-4x4 matrix."""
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
    """PoseStamped of ``T`` (via ``matrix_to_pose``) in ``frame_id`` at ``stamp``."""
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

