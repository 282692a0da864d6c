"""``a2si-bag-convert``: a 7-Scenes sequence, an RGB-D Scenes v2 scene or a synthetic scene ->
one rosbag2 bag (Jazzy typestore, mcap by default) that the node can be replayed against.

Bag layout (docs/bags.md is the user-facing copy of this list):

| topic | type | frame | when |
| --- | --- | --- | --- |
| /camera/image_raw | sensor_msgs/msg/Image (rgb8) | camera_color_optical_frame | every image |
| /camera/camera_info | sensor_msgs/msg/CameraInfo (plumb_bob, d=0) | same | every image |
| /cloud/fragment | sensor_msgs/msg/PointCloud2 (x,y,z float32, rgb) | fragment_XXXXXX | every image (fragments mode) |
| /map/cloud | sensor_msgs/msg/PointCloud2 (x,y,z float32, rgb) | map | once, latched (map mode) |
| /ground_truth/pose | geometry_msgs/msg/PoseStamped | the cloud's frame | every image |
| /tf_static | tf2_msgs/msg/TFMessage | map -> cloud frames, camera_link -> optical | once, latched |

The ground-truth pose is the camera's pose in the frame of the cloud it is paired with
(``T_cloud_from_cam``, position = camera centre), the way a ROS localization node reports a
pose; its inverse is the registration target ``T_cam_from_cloud``. All messages of one image
share its stamp: ``start_time + index / rate`` with ``index`` the dataset frame number, so the
stamps run at the dataset's frame rate (30 Hz for 7-Scenes) with gaps of ``stride`` frames.

Over 400 lines on purpose: the topic table above is the bag format's one definition; the
message builders, the atomic bag writer and the per-dataset planning are short functions
over it, and ``bags.replay`` reads the same constants from here, so the writer stays whole."""
from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator, Sequence

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from rosbags.interfaces import (Qos, QosDurability, QosHistory, QosLiveliness,
                                QosReliability, QosTime)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from a2si_core.data.fragments import (FRAGMENT_FRAMES, VOXEL_SIZE, fragment_windows,
                                     fuse_fragment, voxel_means)
from a2si_core.data.readers import open_reader, parse_frame_range
from a2si_core.data.sources import parse_frames
from a2si_core.data.synthetic import incomplete_sequences, make_scene, partial_sibling
from a2si_core.geometry import invert_transform, orthonormalize, transform_points

TOPIC_IMAGE = "/camera/image_raw"
TOPIC_CAMERA_INFO = "/camera/camera_info"
TOPIC_FRAGMENT = "/cloud/fragment"
TOPIC_MAP = "/map/cloud"
TOPIC_GT = "/ground_truth/pose"
TOPIC_TF_STATIC = "/tf_static"

MSG_IMAGE = "sensor_msgs/msg/Image"
MSG_CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
MSG_CLOUD = "sensor_msgs/msg/PointCloud2"
MSG_POSE = "geometry_msgs/msg/PoseStamped"
MSG_TF = "tf2_msgs/msg/TFMessage"

MAP_FRAME = "map"
CAMERA_FRAME = "camera_color_optical_frame"
CAMERA_BODY_FRAME = "camera_link"

# The up direction of each dataset's world frame. Map bags publish the map in a z-up frame,
# as REP 103 has it (the view search turns its viewpoints around the map's up, RViz shows it
# upright): the real recordings' worlds are their first camera's frame (7-Scenes, RGB-D v2),
# y down while that camera was held level (redkitchen's cameras: 12 deg from it on average);
# a2si-synth's rooms are z up already.
WORLD_UP = {"7scenes": (0.0, -1.0, 0.0), "rgbdv2": (0.0, -1.0, 0.0),
            "synthetic": (0.0, 0.0, 1.0)}
# Native frame rates of the recordings (both Kinect v1 streams); synthetic scenes follow 7-Scenes.
FRAME_RATES = {"7scenes": 30.0, "rgbdv2": 30.0, "synthetic": 30.0}
DEFAULT_START_TIME_NS = 1_700_000_000 * 10**9  # a plausible wall-clock origin; 0 reads as "unset" to ROS tools
CLOUDS = ("fragments", "map")
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}

_INFINITE = QosTime(sec=0, nsec=0)      # rosbag2 / rclpy read 0 as "default = infinite"
# Streams: reliable keep-last so both reliable and best-effort subscribers can match on replay.
QOS_STREAM = Qos(QosHistory.KEEP_LAST, 10, QosReliability.RELIABLE, QosDurability.VOLATILE,
                 _INFINITE, _INFINITE, QosLiveliness.AUTOMATIC, _INFINITE, False)
# Latched: a subscriber that joins after the map or tf was published still receives it.
QOS_LATCHED = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
                  _INFINITE, _INFINITE, QosLiveliness.AUTOMATIC, _INFINITE, False)

# REP 103: camera_link is x forward, y left, z up; the optical frame is x right, y down, z forward.
R_BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


# ----------------------------------------------------------------------------- messages
def _types():
    return TYPESTORE.types


def stamp_of(ns: int):
    """Integer nanoseconds -> the typestore's builtin_interfaces/Time."""
    return _types()["builtin_interfaces/msg/Time"](sec=int(ns // 10**9), nanosec=int(ns % 10**9))


def header(ns: int, frame_id: str):
    """std_msgs/Header at ``ns`` in ``frame_id``."""
    return _types()["std_msgs/msg/Header"](stamp=stamp_of(ns), frame_id=frame_id)


def image_msg(ns: int, frame_id: str, rgb: np.ndarray):
    """HxWx3 uint8 RGB -> rgb8 Image, HxW uint8 -> mono8."""
    rgb = np.ascontiguousarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim not in (2, 3) or (rgb.ndim == 3 and rgb.shape[2] != 3):
        raise ValueError(f"image must be HxWx3 or HxW uint8, got {rgb.dtype} {rgb.shape}")
    h, w = rgb.shape[:2]
    channels = 1 if rgb.ndim == 2 else 3
    return _types()[MSG_IMAGE](header=header(ns, frame_id), height=h, width=w,
                               encoding="mono8" if channels == 1 else "rgb8", is_bigendian=0,
                               step=w * channels, data=rgb.reshape(-1))


def camera_info_msg(ns: int, frame_id: str, K: np.ndarray, height: int, width: int):
    """CameraInfo for an undistorted pinhole camera: ``K``, zero plumb_bob D, identity R,
    P = [K | 0]; ValueError unless ``K`` is a finite 3x3."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)):
        raise ValueError(f"K must be a finite 3x3 matrix, got {K.shape}")
    T = _types()
    P = np.concatenate([K, np.zeros((3, 1))], axis=1)
    roi = T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                 do_rectify=False)
    return T[MSG_CAMERA_INFO](header=header(ns, frame_id), height=height, width=width,
                              distortion_model="plumb_bob", d=np.zeros(5), k=K.reshape(-1),
                              r=np.eye(3).reshape(-1), p=P.reshape(-1), binning_x=0,
                              binning_y=0, roi=roi)


def cloud_msg(ns: int, frame_id: str, points: np.ndarray, colors: np.ndarray | None = None):
    """(N,3) float32 -> unorganised PointCloud2 with x, y, z float32 fields; ``colors`` (N,3)
    uint8 RGB add an ``rgb`` field: FLOAT32 whose bits are 0x00RRGGBB, as PCL, RViz and
    ``a2si_ros.conversions`` read it."""
    points = np.ascontiguousarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N,3), got {points.shape}")
    T = _types()
    names = "xyz" if colors is None else ("x", "y", "z", "rgb")
    fields = [T["sensor_msgs/msg/PointField"](name=n, offset=4 * i, datatype=7, count=1)
              for i, n in enumerate(names)]        # 7 = PointField.FLOAT32
    if colors is None:
        data = points.view(np.uint8).reshape(-1)
    else:
        colors = np.asarray(colors)
        if colors.shape != points.shape or colors.dtype != np.uint8:
            raise ValueError(f"colors must be {points.shape} uint8, got {colors.shape} "
                             f"{colors.dtype}")
        c = colors.astype(np.uint32)
        packed = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype("<u4")
        data = np.concatenate([points.astype("<f4").view(np.uint8).reshape(-1, 12),
                               packed.view(np.uint8).reshape(-1, 4)], axis=1).reshape(-1)
    step = 4 * len(names)
    return T[MSG_CLOUD](header=header(ns, frame_id), height=1, width=len(points), fields=fields,
                        is_bigendian=False, point_step=step, row_step=step * len(points),
                        data=data, is_dense=bool(np.all(np.isfinite(points))))


def _pose_parts(T_parent_from_child: np.ndarray):
    T = np.asarray(T_parent_from_child, dtype=np.float64)
    q = Rotation.from_matrix(orthonormalize(T[:3, :3])).as_quat()   # x, y, z, w
    return T[:3, 3], q


def pose_msg(ns: int, frame_id: str, T_frame_from_body: np.ndarray):
    """PoseStamped of ``body`` expressed in ``frame_id``."""
    t, q = _pose_parts(T_frame_from_body)
    M = _types()
    pose = M["geometry_msgs/msg/Pose"](
        position=M["geometry_msgs/msg/Point"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
        orientation=M["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]),
                                                      z=float(q[2]), w=float(q[3])))
    return M[MSG_POSE](header=header(ns, frame_id), pose=pose)


def tf_msg(ns: int, transforms: Sequence[tuple[str, str, np.ndarray]]):
    """TFMessage from (parent, child, T_parent_from_child) triples."""
    M = _types()
    out = []
    for parent, child, T in transforms:
        t, q = _pose_parts(T)
        out.append(M["geometry_msgs/msg/TransformStamped"](
            header=header(ns, parent), child_frame_id=child,
            transform=M["geometry_msgs/msg/Transform"](
                translation=M["geometry_msgs/msg/Vector3"](x=float(t[0]), y=float(t[1]),
                                                           z=float(t[2])),
                rotation=M["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]),
                                                           z=float(q[2]), w=float(q[3])))))
    return M[MSG_TF](transforms=out)


# ----------------------------------------------------------------------------- bag writing
@dataclass
class BagImage:
    """One image of the bag and everything published with it (all at one stamp)."""
    index: int                       # dataset frame number (sets the stamp)
    rgb: np.ndarray                  # HxWx3 uint8 RGB
    K: np.ndarray                    # (3,3)
    T_cloud_from_cam: np.ndarray     # ground truth, camera pose in the cloud's frame
    cloud_frame: str                 # frame_id of the paired cloud
    cloud: np.ndarray | None = None  # (N,3) float32 fragment; None in map mode
    colors: np.ndarray | None = None  # (N,3) uint8 RGB of ``cloud``


@dataclass
class BagPlan:
    """Everything but the per-image data, known before the first image is written."""
    clouds: str                                       # "fragments" | "map"
    rate_hz: float
    num_images: int
    static_frames: dict[str, np.ndarray]              # cloud frame -> T_map_from_cloud
    map_cloud: np.ndarray | None = None               # (N,3) float32, map mode
    map_colors: np.ndarray | None = None              # (N,3) uint8 RGB of map_cloud
    custom: dict[str, str] | None = None              # rosbag2 metadata custom_data
    start_time_ns: int = DEFAULT_START_TIME_NS


def stamp_ns(index: int, rate_hz: float, start_time_ns: int = DEFAULT_START_TIME_NS) -> int:
    """Bag stamp (ns) of frame ``index`` at ``rate_hz``: frames are evenly spaced from
    ``start_time_ns`` (rounded to the nanosecond)."""
    return int(start_time_ns + round(index * 1e9 / rate_hz))


@contextlib.contextmanager
def _atomic_bag_dir(out: Path) -> Iterator[Path]:
    """Yields a path to write the bag at; renamed to ``out`` only if the block completes.

    The bag is written inside a hidden sibling folder (``.NAME.partial-PID-*``) so the rename
    stays on one filesystem, and under its final name so its storage file is already called
    ``<out>.mcap``. Partial folders left beside ``out`` by a killed conversion (no cleanup
    runs on SIGKILL) are removed first; a running conversion's are left alone.
    """
    out = Path(out)
    if out.exists():
        raise ValueError(f"output {out} exists already; remove it or choose another --out")
    tmp = partial_sibling(out)
    try:
        yield tmp / out.name
        os.rename(tmp / out.name, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@contextlib.contextmanager
def _sigterm_as_exit():
    """SIGTERM -> SystemExit, so an interrupted conversion still runs its cleanup."""
    def handler(signum, frame):
        raise SystemExit(128 + signum)
    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:               # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def write_bag(out: Path, plan: BagPlan, images: Iterable[BagImage], storage: str = "mcap",
              progress: bool = True) -> Path:
    """Write the bag at ``out`` (a rosbag2 folder); nothing is left at ``out`` on failure."""
    if plan.clouds not in CLOUDS:
        raise ValueError(f"clouds must be one of {CLOUDS}, got '{plan.clouds}'")
    if storage not in STORAGES:
        raise ValueError(f"storage must be one of {sorted(STORAGES)}, got '{storage}'")
    if not plan.rate_hz > 0:
        raise ValueError(f"frame rate must be positive, got {plan.rate_hz}")
    if plan.clouds == "map" and plan.map_cloud is None:
        raise ValueError("map mode needs a map cloud")
    out = Path(out)
    with _sigterm_as_exit(), _atomic_bag_dir(out) as path:
        writer = Writer(path, version=9, storage_plugin=STORAGES[storage])
        for key, value in (plan.custom or {}).items():
            writer.set_custom_data(key, value)
        with writer:
            def conn(topic, msgtype, qos):
                return writer.add_connection(topic, msgtype, typestore=TYPESTORE,
                                             offered_qos_profiles=[qos])
            c_tf = conn(TOPIC_TF_STATIC, MSG_TF, QOS_LATCHED)
            c_info = conn(TOPIC_CAMERA_INFO, MSG_CAMERA_INFO, QOS_STREAM)
            c_image = conn(TOPIC_IMAGE, MSG_IMAGE, QOS_STREAM)
            c_gt = conn(TOPIC_GT, MSG_POSE, QOS_STREAM)
            if plan.clouds == "map":
                c_cloud = conn(TOPIC_MAP, MSG_CLOUD, QOS_LATCHED)
            else:
                c_cloud = conn(TOPIC_FRAGMENT, MSG_CLOUD, QOS_STREAM)

            def put(connection, ns, msg):
                writer.write(connection, ns,
                             bytes(TYPESTORE.serialize_cdr(msg, connection.msgtype)))

            first = True
            bar = tqdm(images, total=plan.num_images, desc=f"bag {out.name}", unit="img",
                       disable=not progress)
            for item in bar:
                ns = stamp_ns(item.index, plan.rate_hz, plan.start_time_ns)
                if first:
                    # Static frames and the latched map come first, stamped with the first image.
                    statics = [(MAP_FRAME, frame, T) for frame, T in plan.static_frames.items()
                               if frame != MAP_FRAME]
                    body = np.eye(4)
                    body[:3, :3] = R_BODY_FROM_OPTICAL
                    statics.append((CAMERA_BODY_FRAME, CAMERA_FRAME, body))
                    put(c_tf, ns, tf_msg(ns, statics))
                    if plan.clouds == "map":
                        put(c_cloud, ns, cloud_msg(ns, MAP_FRAME, plan.map_cloud,
                                                   plan.map_colors))
                    first = False
                if plan.clouds == "fragments":
                    if item.cloud is None:
                        raise ValueError(f"frame {item.index}: fragments mode needs a cloud")
                    put(c_cloud, ns, cloud_msg(ns, item.cloud_frame, item.cloud, item.colors))
                h, w = item.rgb.shape[:2]
                put(c_info, ns, camera_info_msg(ns, CAMERA_FRAME, item.K, h, w))
                put(c_image, ns, image_msg(ns, CAMERA_FRAME, item.rgb))
                put(c_gt, ns, pose_msg(ns, item.cloud_frame, item.T_cloud_from_cam))
            if first:
                raise ValueError("no images to write: the frame selection is empty")
    return out


# ----------------------------------------------------------------------------- datasets
def fragment_frame_id(fragment) -> str:
    """frame_id of a fragment's cloud: its window's first frame index."""
    return f"fragment_{fragment.start:06d}"


def plan_sequence(seq, clouds: str = "fragments", stride: int | None = None,
                  rate_hz: float = 30.0, map_voxel: float = VOXEL_SIZE,
                  custom: dict[str, str] | None = None, progress: bool = True,
                  map_frames: list | None = None,
                  world_up: tuple[float, float, float] = (0.0, 0.0, 1.0)
                  ) -> tuple[BagPlan, Iterator[BagImage]]:
    """The bag of one reader ``Sequence`` (frames already selected): plan + lazy images.

    fragments: the frames are cut into 25-frame windows (``fragments.fragment_windows``); the
    images are every ``stride``-th frame (default 25: one per window, its first frame) and
    each is published with the fragment of its own window. Images in an incomplete last
    window have no fragment and are left out.
    map: one cloud fused from every selected frame (voxel ``map_voxel``) in the sequence's
    world frame, published once; images every ``stride``-th frame (default 1).
    ``map_frames`` (map only): the frames of the same sequence the map is fused from instead
    (a map of another stretch of the trajectory than the images: views it was not made
    from).
    ``world_up`` (map only): the world frame's up; the map and the camera poses are turned
    so that it is the map frame's +z (``WORLD_UP``).
    Both carry each point's colour (the voxel's mean RGB) in an ``rgb`` field.
    """
    frames = list(seq.frames)
    if not frames:
        raise ValueError(f"sequence {seq.scene}/{seq.name} has no frames in the selection")
    if clouds not in CLOUDS:
        raise ValueError(f"clouds must be one of {CLOUDS}, got '{clouds}'")
    if stride is None:
        stride = FRAGMENT_FRAMES if clouds == "fragments" else 1
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    if map_frames is not None and (clouds != "map" or not map_frames):
        raise ValueError("map_frames needs clouds='map' and at least one frame")
    custom = dict(custom or {})
    custom.update({"a2si.scene": seq.scene, "a2si.sequence": seq.name,
                   "a2si.clouds": clouds, "a2si.frame_rate_hz": f"{rate_hz:g}",
                   "a2si.image_stride": str(stride),
                   "a2si.frames": f"{frames[0].index}:{frames[-1].index + 1}"})
    if clouds == "fragments":
        windows = fragment_windows(frames, FRAGMENT_FRAMES)
        if not windows:
            raise ValueError(f"{seq.scene}/{seq.name}: {len(frames)} frames selected, a "
                             f"fragment needs {FRAGMENT_FRAMES} consecutive frames")
        picked = [(w, f) for w in windows for k, f in enumerate(w)
                  if (frames.index(w[0]) + k) % stride == 0]
        anchors = {w[0].index: w[len(w) // 2] for w in windows}
        static = {f"fragment_{start:06d}": a.T_world_from_cam for start, a in anchors.items()}
        custom["a2si.fragment_frames"] = str(FRAGMENT_FRAMES)
        plan = BagPlan("fragments", rate_hz, len(picked), static, custom=custom)

        def images():
            cache: dict = {}
            for window, frame in picked:
                key = window[0].index
                if key not in cache:
                    cache.clear()            # windows come in order: keep only the current one
                    cache[key] = fuse_fragment(window, with_colors=True)
                frag = cache[key]
                yield BagImage(frame.index, frame.load_color(), frame.K,
                               invert_transform(frag.T_world_from_fragment)
                               @ frame.T_world_from_cam, fragment_frame_id(frag), frag.points,
                               frag.colors)
        return plan, images()

    # Fused window by window (bounded memory, visible progress), merged in the world frame.
    fused_frames = frames if map_frames is None else list(map_frames)
    chunks = [fused_frames[i:i + FRAGMENT_FRAMES]
              for i in range(0, len(fused_frames), FRAGMENT_FRAMES)]
    parts, color_parts = [], []
    for chunk in tqdm(chunks, desc="map: fusing depth", unit="window", disable=not progress):
        fused = fuse_fragment(chunk, voxel_size=map_voxel, with_colors=True)
        parts.append(transform_points(fused.T_world_from_fragment,
                                      fused.points.astype(np.float64)))
        color_parts.append(fused.colors.astype(np.float64))
    # Windows overlap in space: merge their voxels again, averaging the colours with the points.
    points, rgb = voxel_means(np.concatenate(parts), map_voxel, np.concatenate(color_parts))
    T_map_from_world = z_up_transform(world_up)
    map_cloud = np.ascontiguousarray(transform_points(T_map_from_world, points), dtype=np.float32)
    map_colors = np.clip(np.round(rgb), 0, 255).astype(np.uint8)
    picked = frames[::stride]
    custom["a2si.map_voxel_m"] = f"{map_voxel:g}"
    custom["a2si.map_from_world"] = (f"turned so that the world's up {list(world_up)} is +z "
                                     "(REP 103)")
    plan = BagPlan("map", rate_hz, len(picked), {}, map_cloud=map_cloud, map_colors=map_colors,
                   custom=custom)
    return plan, (BagImage(f.index, f.load_color(), f.K, T_map_from_world @ f.T_world_from_cam,
                           MAP_FRAME) for f in picked)


def z_up_transform(up: tuple[float, float, float]) -> np.ndarray:
    """(4, 4) the smallest rotation that takes the direction ``up`` to +z."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(up, z)
    s, c = np.linalg.norm(axis), float(up @ z)
    T = np.eye(4)
    if s < 1e-12:
        T[:3, :3] = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
        return T
    k = axis / s
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    T[:3, :3] = np.eye(3) + s * Kx + (1 - c) * Kx @ Kx
    return T


def open_sequence(dataset: str, root: str | Path, scene: str | None = None,
                  sequence: str | None = None, frames: str | None = None, split: str = "all"):
    """The one reader ``Sequence`` a conversion is about (an error lists the choices)."""
    reader = open_reader(dataset, root, split=split,
                         scenes=[scene] if scene else None,
                         frames=parse_frame_range(frames) if frames else None)
    seqs = list(reader.sequences())
    if sequence:
        seqs = [s for s in seqs if s.name == sequence]
    if not seqs:
        raise ValueError(f"no {dataset} sequence matches scene={scene!r} sequence={sequence!r} "
                         f"frames={frames!r} under '{root}'")
    if len(seqs) > 1:
        names = ", ".join(f"{s.scene}/{s.name}" for s in seqs)
        raise ValueError(f"{len(seqs)} sequences match under '{root}' ({names}); pick one with "
                         "--scene / --sequence")
    return seqs[0]


def _render_synthetic(root: Path, seed: int, frames: int, progress: bool) -> None:
    """Render a 7-Scenes-layout scene at ``root``, atomically: into a hidden sibling that is
    renamed to ``root`` once complete, so a killed render never leaves a root a rerun of the
    same command would trust (it renders again, and removes the dead render's folder)."""
    work = partial_sibling(root)
    try:
        make_scene(work, layout="7scenes", seed=seed, frames=frames, progress=progress)
        os.rename(work, root)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _check_synthetic_complete(root: Path) -> None:
    """An existing synthetic root is used only when every sequence in it finished rendering."""
    incomplete = incomplete_sequences(root)
    if incomplete:
        names = ", ".join(str(p.relative_to(root)) for p in incomplete)
        raise ValueError(f"synthetic root '{root}' has sequences without a completion marker "
                         f"({names}): an interrupted or pre-marker a2si-synth render, which may "
                         "lack frames or its intrinsics; delete the root (it is rendered again "
                         "when absent) or rerun a2si-synth into it")


def convert(dataset: str, root: str | Path, out: str | Path, *, scene: str | None = None,
            sequence: str | None = None, frames: str | None = None, clouds: str = "fragments",
            stride: int | None = None, storage: str = "mcap", rate_hz: float | None = None,
            map_voxel: float = VOXEL_SIZE, synth_seed: int = 0, synth_frames: int = 150,
            map_frames: str | None = None, progress: bool = True) -> Path:
    """One dataset sequence -> one bag at ``out``; returns ``out``.

    ``dataset="synthetic"`` reads a folder written by ``a2si-synth`` (either layout), refused
    when a sequence in it lacks its completion marker; when ``root`` does not exist, a
    7-Scenes-layout scene of ``synth_frames`` frames of room ``synth_seed`` is rendered there
    first (atomically: a killed render leaves no ``root``). ``map_frames``
    ('START:END[,START:END...]', map bags): the frames of the same sequence the map is fused
    from (default: the images' frames).
    """
    if dataset not in FRAME_RATES:
        raise ValueError(f"unknown dataset '{dataset}', expected one of {sorted(FRAME_RATES)}")
    out = Path(out)
    if out.exists():
        raise ValueError(f"output {out} exists already; remove it or choose another --out")
    root = Path(root)
    if dataset == "synthetic":
        if root.exists():
            _check_synthetic_complete(root)
        else:
            with _sigterm_as_exit():
                _render_synthetic(root, synth_seed, synth_frames, progress)
        # a2si-synth writes either raw layout; RGB-D v2 is the one with imgs/.
        reader_dataset = "rgbdv2" if (root / "imgs").is_dir() else "7scenes"
    else:
        reader_dataset = dataset
    seq = open_sequence(reader_dataset, root, scene, sequence, frames)
    fused = None
    if map_frames is not None:
        selected = [i for r in parse_frames(map_frames) for i in r]
        fused = open_sequence(reader_dataset, root, seq.scene, seq.name,
                              f"{selected[0]}:{selected[-1] + 1}").frames
        keep = set(selected)
        fused = [f for f in fused if f.index in keep]
        if not fused:
            raise ValueError(f"--map-frames '{map_frames}' selects no frame of "
                             f"{seq.scene}/{seq.name}")
    rate = rate_hz or FRAME_RATES[dataset]
    plan, images = plan_sequence(seq, clouds, stride, rate, map_voxel,
                                 custom={"a2si.dataset": dataset,
                                         **({"a2si.map_frames": map_frames} if fused else {})},
                                 progress=progress, map_frames=fused,
                                 world_up=WORLD_UP[dataset])
    return write_bag(out, plan, images, storage=storage, progress=progress)


def main(argv: list[str] | None = None) -> int:
    """``a2si-bag-convert``: parse the flags and ``convert``; returns the exit status (0, 2 after
    a ValueError, 130 when interrupted, no bag left behind)."""
    p = argparse.ArgumentParser(prog="a2si-bag-convert", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", required=True, choices=sorted(FRAME_RATES))
    p.add_argument("--root", required=True, help="dataset folder as downloaded (see docs/bags.md)")
    p.add_argument("--scene", default=None, help="7-Scenes scene (e.g. redkitchen) or "
                   "RGB-D v2 scene (e.g. scene_01); needed when the root holds several")
    p.add_argument("--sequence", default=None, help="7-Scenes sequence, e.g. seq-01")
    p.add_argument("--frames", default=None, help="START:END frame-number range, END exclusive")
    p.add_argument("--clouds", default="fragments", choices=CLOUDS,
                   help="fragments: per-image 25-frame fragment on /cloud/fragment; "
                        "map: one latched map on /map/cloud")
    p.add_argument("--stride", type=int, default=None,
                   help="one image every N frames (default 25 with fragments, 1 with map)")
    p.add_argument("--rate", type=float, default=None,
                   help="frame rate of the stamps in Hz (default: the dataset's, 30)")
    p.add_argument("--map-voxel", type=float, default=VOXEL_SIZE, help="map voxel size (m)")
    p.add_argument("--map-frames", default=None,
                   help="map bags: START:END[,START:END...] frames of the same sequence the map "
                        "is fused from (default: the images' frames), e.g. a map of the rest "
                        "of the trajectory")
    p.add_argument("--storage", default="mcap", choices=sorted(STORAGES))
    p.add_argument("--synth-seed", type=int, default=0,
                   help="synthetic: room seed when --root does not exist yet")
    p.add_argument("--synth-frames", type=int, default=150,
                   help="synthetic: frames to render when --root does not exist yet")
    p.add_argument("--out", required=True, help="bag folder to create (must not exist)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        out = convert(a.dataset, a.root, a.out, scene=a.scene, sequence=a.sequence,
                      frames=a.frames, clouds=a.clouds, stride=a.stride, storage=a.storage,
                      rate_hz=a.rate, map_voxel=a.map_voxel, synth_seed=a.synth_seed,
                      synth_frames=a.synth_frames, map_frames=a.map_frames,
                      progress=not a.no_progress)
    except ValueError as exc:
        print(f"a2si-bag-convert: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("a2si-bag-convert: interrupted; no bag written", file=sys.stderr)
        return 130
    print(f"[a2si-bag-convert] wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
