"""Reading a2si bags (rosbags, Jazzy typestore) and replaying them into live ROS 2 topics.

``inspect_bag`` validates a bag and says what is in it; ``read_frames`` yields one
synchronised ``BagFrame`` per image (image, intrinsics, its cloud, ground truth);
``Replayer`` publishes the bag's serialized messages as-is with rclpy, on the bag's clock
scaled by a rate factor, and that clock on /clock for nodes run with ``use_sim_time``. The
topic layout is the one ``bags.convert`` writes; bags recorded elsewhere work when they carry
the same topics and types.

Over 400 lines on purpose: reading a bag (``inspect_bag``, ``read_frames``) and replaying
it (``Replayer``, about 145 lines, rclpy imported lazily) share the topic table, the decoders
and ``_messages``, and the tests and ``bags.evaluate_live`` import both from here. If it
grows, the cut is ``Replayer`` and its QoS helpers into a module of their own."""
from __future__ import annotations

import importlib
import threading
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from rosbags.interfaces import QosDurability, QosHistory, QosReliability
from rosbags.rosbag2 import Reader
from rosbags.rosbag2.errors import ReaderError

from a2si_core.geometry import invert_transform, make_transform
from bags.convert import (MSG_CAMERA_INFO, MSG_CLOUD, MSG_IMAGE, MSG_POSE, MSG_TF,
                          TOPIC_CAMERA_INFO, TOPIC_FRAGMENT, TOPIC_GT, TOPIC_IMAGE, TOPIC_MAP,
                          TOPIC_TF_STATIC, TYPESTORE)

REQUIRED_TOPICS = {TOPIC_IMAGE: MSG_IMAGE, TOPIC_CAMERA_INFO: MSG_CAMERA_INFO}
CLOUD_TOPICS = {TOPIC_FRAGMENT: "fragments", TOPIC_MAP: "map"}


# ----------------------------------------------------------------------------- decoding
def decode_image(msg) -> np.ndarray:
    """sensor_msgs/Image (rosbags) -> HxWx3 uint8 RGB, or HxW uint8 for mono8."""
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1}.get(msg.encoding)
    if channels is None:
        raise ValueError(f"image encoding '{msg.encoding}' is not supported "
                         "(rgb8, bgr8, rgba8, bgra8, mono8)")
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < w * channels or data.size < step * h:
        raise ValueError(f"image of {h}x{w} {msg.encoding} has step {step} and "
                         f"{data.size} bytes")
    img = data[:step * h].reshape(h, step)[:, :w * channels].reshape(h, w, channels)
    if msg.encoding in ("bgr8", "bgra8"):
        img = img[..., 2::-1]
    elif channels == 4:
        img = img[..., :3]
    return np.ascontiguousarray(img[..., 0] if channels == 1 else img)


def decode_camera_info(msg) -> np.ndarray:
    """CameraInfo -> its 3x3 K (float64); ValueError when K is non-finite or a focal length
    is not positive."""
    K = np.asarray(msg.k, dtype=np.float64).reshape(3, 3)
    if not (np.all(np.isfinite(K)) and K[0, 0] > 0 and K[1, 1] > 0):
        raise ValueError(f"camera_info has no valid intrinsics: k={K.reshape(-1).tolist()}")
    return K


def decode_cloud(msg) -> tuple[np.ndarray, np.ndarray | None]:
    """PointCloud2 with float32 x, y, z fields (any point_step) -> ((N,3) float32 points,
    (N,3) uint8 RGB from a packed ``rgb`` / ``rgba`` field, or None when it has neither)."""
    offsets = {f.name: (int(f.offset), int(f.datatype)) for f in msg.fields}
    if any(offsets.get(n, (0, 0))[1] != 7 for n in "xyz"):
        raise ValueError("PointCloud2 needs float32 x, y, z fields, has "
                         f"{sorted(offsets)}")
    if msg.is_bigendian:
        raise ValueError("big-endian PointCloud2 is not supported")
    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    raw = np.asarray(msg.data, dtype=np.uint8)
    if raw.size < n * step:
        raise ValueError(f"PointCloud2 holds {raw.size} bytes for {n} points of {step} bytes")
    rows = raw[:n * step].reshape(n, step)
    cols = [rows[:, offsets[c][0]:offsets[c][0] + 4].copy().view(np.float32) for c in "xyz"]
    pts = np.concatenate(cols, axis=1)
    finite = np.all(np.isfinite(pts), axis=1)
    name = next((c for c in ("rgb", "rgba") if c in offsets), None)
    if name is None:
        return pts[finite], None
    off = offsets[name][0]
    if off + 4 > step:
        raise ValueError(f"PointCloud2 field '{name}' at offset {off} does not fit point_step {step}")
    packed = rows[finite, off:off + 4].copy().view("<u4")[:, 0]     # the float's bits
    rgb = np.stack([(packed >> 16) & 0xFF, (packed >> 8) & 0xFF, packed & 0xFF], axis=1)
    return pts[finite], rgb.astype(np.uint8)


def decode_pose(pose) -> np.ndarray:
    """geometry_msgs/Pose -> 4x4 T_frame_from_body."""
    q = pose.orientation
    R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    p = pose.position
    return make_transform(R, [p.x, p.y, p.z])


def decode_tf(msg) -> dict[tuple[str, str], np.ndarray]:
    """TFMessage -> {(parent, child): T_parent_from_child}."""
    out = {}
    for tr in msg.transforms:
        t, q = tr.transform.translation, tr.transform.rotation
        R = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
        out[(tr.header.frame_id, tr.child_frame_id)] = make_transform(R, [t.x, t.y, t.z])
    return out


def stamp_to_ns(stamp) -> int:
    """builtin_interfaces/Time -> integer nanoseconds (no validation; see
    ``a2si_ros.conversions.stamp_to_ns`` for the checked one)."""
    return int(stamp.sec) * 10**9 + int(stamp.nanosec)


# ----------------------------------------------------------------------------- bag contents
@dataclass
class BagInfo:
    """What ``inspect_bag`` reads from a converted bag: its cloud mode, topics and message
    counts, the converter's custom metadata, time span, storage plugin and offered QoS."""
    path: Path
    clouds: str                          # "fragments" | "map"
    cloud_topic: str
    topics: dict[str, str]               # topic -> msgtype
    counts: dict[str, int]               # topic -> messages
    custom: dict[str, str]               # metadata custom_data (a2si.* keys from the converter)
    start_ns: int
    end_ns: int
    storage: str
    qos: dict[str, list] = field(default_factory=dict)   # topic -> offered rosbags Qos list

    @property
    def num_images(self) -> int:
        """Image messages in the bag."""
        return self.counts.get(TOPIC_IMAGE, 0)

    @property
    def has_ground_truth(self) -> bool:
        """True when the bag carries ground-truth poses."""
        return self.counts.get(TOPIC_GT, 0) > 0


def _open(path: Path) -> Reader:
    path = Path(path)
    if not path.exists():
        raise ValueError(f"bag '{path}' does not exist")
    try:
        reader = Reader(path)
        reader.open()
    except (ReaderError, FileNotFoundError, OSError, KeyError, ValueError) as exc:
        raise ValueError(f"'{path}' is not a readable rosbag2 bag: {exc}") from None
    return reader


def inspect_bag(path: str | Path) -> BagInfo:
    """Validate ``path`` (a rosbag2 folder or a .mcap/.db3 file) and describe it.

    Raises ValueError naming the problem: unreadable or truncated files, missing topics,
    topics of the wrong type, or an empty image stream.
    """
    path = Path(path)
    reader = _open(path)
    try:
        topics, counts, qos = {}, {}, {}
        for c in reader.connections:
            topics[c.topic] = c.msgtype
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
            qos[c.topic] = list(getattr(c.ext, "offered_qos_profiles", []) or [])
        missing = [t for t in REQUIRED_TOPICS if t not in topics]
        clouds = [t for t in CLOUD_TOPICS if t in topics]
        if missing or not clouds:
            need = missing + ([] if clouds else [f"one of {sorted(CLOUD_TOPICS)}"])
            raise ValueError(f"bag '{path}' lacks the expected topic(s) {need}; it has "
                             f"{sorted(topics) or 'no topics'}")
        if len(clouds) > 1:
            raise ValueError(f"bag '{path}' has both {clouds}; expected one cloud topic")
        expect = dict(REQUIRED_TOPICS, **{clouds[0]: MSG_CLOUD, TOPIC_GT: MSG_POSE,
                                          TOPIC_TF_STATIC: MSG_TF})
        for topic, msgtype in expect.items():
            if topic in topics and topics[topic] != msgtype:
                raise ValueError(f"bag '{path}': topic {topic} has type {topics[topic]}, "
                                 f"expected {msgtype}")
        if counts[TOPIC_IMAGE] == 0:
            raise ValueError(f"bag '{path}' has no messages on {TOPIC_IMAGE}")
        custom = dict(getattr(reader.storage.metadata, "custom", None) or {})
        files = [path] if path.is_file() else sorted(path.iterdir())
        storage = "mcap" if any(f.suffix == ".mcap" for f in files) else "sqlite3"
        return BagInfo(path=path, clouds=CLOUD_TOPICS[clouds[0]], cloud_topic=clouds[0],
                       topics=topics, counts=counts, custom=custom, start_ns=reader.start_time,
                       end_ns=reader.end_time, storage=str(storage), qos=qos)
    finally:
        reader.close()


def _messages(path: Path, topics: list[str] | None = None) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log-time ns, serialized bytes) in bag order; truncation -> ValueError."""
    reader = _open(path)
    try:
        conns = [c for c in reader.connections if topics is None or c.topic in topics]
        try:
            for conn, ns, raw in reader.messages(connections=conns):
                yield conn.topic, ns, raw
        except (ReaderError, OSError, EOFError, KeyError, ValueError, IndexError) as exc:
            raise ValueError(f"bag '{path}' is truncated or corrupt: {exc}") from None
    finally:
        reader.close()


@dataclass
class BagFrame:
    """One synchronised input of the registration, as the node would see it."""
    stamp_ns: int
    image: np.ndarray                    # HxWx3 uint8 RGB (or HxW)
    K: np.ndarray                        # (3,3)
    points: np.ndarray                   # (N,3) float32, in ``cloud_frame``
    cloud_frame: str
    T_cam_from_cloud_gt: np.ndarray | None   # None where the bag has no ground truth here
    colors: np.ndarray | None = None     # (N,3) uint8 RGB of ``points``; None: none in the bag
    image_frame: str = ""                # the image's header frame_id (the camera's TF frame)


def read_frames(path: str | Path, info: BagInfo | None = None) -> Iterator[BagFrame]:
    """One ``BagFrame`` per image that has intrinsics and a cloud at or before its stamp.

    Clouds: the latest fragment stamped at or before the image, or the latched map. Camera
    info: the latest at or before the image. Ground truth: the pose with the image's stamp.
    """
    info = info or inspect_bag(path)
    want = [TOPIC_IMAGE, TOPIC_CAMERA_INFO, info.cloud_topic, TOPIC_GT]
    K = cloud = colors = cloud_frame = None
    pending: list = []                   # images of the current stamp, waiting for their GT
    gts: dict[int, tuple[str, np.ndarray]] = {}

    def flush():
        for stamp, img, K_, pts, rgb, frame, img_frame in pending:
            gt = gts.get(stamp)
            T = None
            if gt is not None and gt[0] == frame:
                T = invert_transform(gt[1])
            yield BagFrame(stamp, img, K_, pts, frame, T, rgb, img_frame)
        pending.clear()
        gts.clear()

    current = None
    for topic, _, raw in _messages(info.path, want):
        msg = TYPESTORE.deserialize_cdr(raw, info.topics[topic])
        stamp = stamp_to_ns(msg.header.stamp)
        if current is not None and stamp != current:
            yield from flush()
        current = stamp
        if topic == TOPIC_CAMERA_INFO:
            K = decode_camera_info(msg)
        elif topic == info.cloud_topic:
            (cloud, colors), cloud_frame = decode_cloud(msg), msg.header.frame_id
        elif topic == TOPIC_GT:
            gts[stamp] = (msg.header.frame_id, decode_pose(msg.pose))
        elif topic == TOPIC_IMAGE:
            if K is None or cloud is None:
                warnings.warn(f"image at {stamp} ns has no camera_info or cloud before it; skipped")
                continue
            pending.append((stamp, decode_image(msg), K, cloud, colors, cloud_frame,
                            msg.header.frame_id))
    yield from flush()


def read_ground_truth(path: str | Path, info: BagInfo | None = None
                      ) -> dict[int, tuple[str, np.ndarray]]:
    """{stamp ns: (frame_id, T_frame_from_cam)} of every /ground_truth/pose message."""
    info = info or inspect_bag(path)
    out = {}
    for _, _, raw in _messages(info.path, [TOPIC_GT]):
        msg = TYPESTORE.deserialize_cdr(raw, MSG_POSE)
        out[stamp_to_ns(msg.header.stamp)] = (msg.header.frame_id, decode_pose(msg.pose))
    return out


# The covariance RViz's 2D Pose Estimate sends (x and y variance 0.25 m^2, yaw 0.0685 rad^2:
# 0.5 m and 15 deg), given to a rough initial pose (``initial_prior``'s ``error``) offline
# and live alike.
ROUGH_POSE_COVARIANCE = np.zeros(36)
ROUGH_POSE_COVARIANCE[[0, 7, 35]] = (0.25, 0.25, 0.0685)


def initial_prior(bag: str | Path, info: BagInfo,
                  error: tuple[float, float] = (0.0, 0.0)) -> tuple[str, np.ndarray]:
    """(map frame, T_map_from_cam) of the bag's first image with ground truth; ``error``
    (metres, degrees) moves that camera sideways (along its x axis) and turns it about its
    y axis by as much, as a rough pose from a person or another system would be off."""
    if info.clouds != "map":
        raise ValueError(f"an initial pose needs a map bag (a2si-bag-convert --clouds map); "
                         f"'{bag}' has {info.clouds}")
    for f in read_frames(bag, info):
        if f.T_cam_from_cloud_gt is not None:
            return f.cloud_frame, invert_transform(f.T_cam_from_cloud_gt) @ _camera_offset(*error)
    raise ValueError(f"an initial pose needs ground truth: '{bag}' has no pose for any image")


def _camera_offset(metres: float, degrees: float) -> np.ndarray:
    """T_cam_from_moved_cam: ``metres`` along the camera's x axis, turned ``degrees`` about
    its y axis (a yaw for an upright camera)."""
    a = np.radians(degrees)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0.0, np.sin(a)], [0.0, 1.0, 0.0], [-np.sin(a), 0.0, np.cos(a)]]
    T[0, 3] = metres
    return T


def read_static_transforms(path: str | Path) -> dict[tuple[str, str], np.ndarray]:
    """All /tf_static transforms of the bag: {(parent, child): T_parent_from_child}."""
    info = inspect_bag(path)
    out = {}
    if TOPIC_TF_STATIC in info.topics:
        for _, _, raw in _messages(info.path, [TOPIC_TF_STATIC]):
            out.update(decode_tf(TYPESTORE.deserialize_cdr(raw, MSG_TF)))
    return out


# ----------------------------------------------------------------------------- live replay
def _rclpy_type(msgtype: str):
    """'pkg/msg/Name' -> the rclpy message class, or None where the package is not installed."""
    pkg, _, name = msgtype.split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), name)
    except (ImportError, AttributeError):
        return None


def _rclpy_qos(profiles: list, topic: str = ""):
    """The bag's offered QoS (first profile) as an rclpy QoSProfile; if none, reliable depth
    10, latched for /tf_static (tf2's static QoS: a listener started later still gets it)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    if not profiles:
        if topic == TOPIC_TF_STATIC:
            return QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
        return QoSProfile(depth=10)
    p = profiles[0]
    latched = p.durability == QosDurability.TRANSIENT_LOCAL
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if p.history == QosHistory.KEEP_ALL
        else HistoryPolicy.KEEP_LAST,
        depth=max(1, int(p.depth)),
        reliability=ReliabilityPolicy.BEST_EFFORT if p.reliability == QosReliability.BEST_EFFORT
        else ReliabilityPolicy.RELIABLE,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


CLOCK_TOPIC = "/clock"
CLOCK_HZ = 100.0                  # /clock messages per wall second (`ros2 bag play --clock`: 40)


class Replayer:
    """Publishes a bag's serialized messages as-is on an rclpy node, on the bag clock / rate.

    ``on_publish(topic, stamp_ns, wall_time)`` is called after each message is published, with
    the bag log time, so callers can measure latency from publication. /tf_static and /tf are
    replayed like any topic (/tf_static latched) where tf2_msgs imports: ./run setup builds it,
    a full ROS install has it. Topics whose message package is not installed for rclpy are not
    replayed; ``skipped`` lists them.

    With ``clock`` (default), /clock (rosgraph_msgs/Clock) carries the bag time, so a node run
    with ``use_sim_time`` judges the recorded stamps against it: ``clock_hz`` times per wall
    second, and at each message's log time just before the message itself (never going back).
    ``start_clock`` starts it at the bag's first log time (held there until ``run``); during
    ``run`` it follows the replay, and afterwards it runs on at the rate factor until
    ``stop_clock``, so the node's timers and stale checks keep working while the last images
    are answered. ``run`` starts and stops it itself when ``start_clock`` was not called.
    A /clock recorded in the bag is not replayed then.
    """

    def __init__(self, node, path: str | Path, rate: float = 1.0,
                 topics: list[str] | None = None,
                 on_publish: Callable[[str, int, float], None] | None = None,
                 clock: bool = True, clock_hz: float = CLOCK_HZ):
        if not rate > 0:
            raise ValueError(f"replay rate must be positive, got {rate}")
        if clock and not clock_hz > 0:
            raise ValueError(f"clock rate must be positive, got {clock_hz}")
        self.info = inspect_bag(path)
        self.rate = rate
        self.on_publish = on_publish
        self.publishers = {}
        self.skipped: list[str] = []
        for topic, msgtype in self.info.topics.items():
            if topics is not None and topic not in topics:
                continue
            if clock and topic == CLOCK_TOPIC:
                continue
            cls = _rclpy_type(msgtype)
            if cls is None:
                self.skipped.append(topic)
                continue
            self.publishers[topic] = node.create_publisher(
                cls, topic, _rclpy_qos(self.info.qos.get(topic), topic))
        self.stop_event = threading.Event()
        self.clock_pub = None
        self.clock_period = 1.0 / clock_hz if clock else None
        if clock:
            from rclpy.qos import QoSProfile
            from rosgraph_msgs.msg import Clock
            self._clock_cls = Clock
            # reliable: matches rclpy's best-effort /clock subscription as well
            self.clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, QoSProfile(depth=10))
        self._clock_lock = threading.Lock()
        self._clock_ns = -1                       # last published bag time
        self._origin: tuple[int, float] | None = None   # (bag ns, monotonic) of the replay
        self._clock_stop = threading.Event()
        self._clock_thread: threading.Thread | None = None
        self.clock_count = 0                      # /clock messages published

    def _publisher(self, topic: str):
        return self.clock_pub if topic == CLOCK_TOPIC else self.publishers[topic]

    def wait_for_subscribers(self, topics: list[str], timeout_s: float) -> bool:
        """True once every topic in ``topics`` (may include /clock) has a matched subscription."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all(self._publisher(t).get_subscription_count() > 0 for t in topics):
                return True
            time.sleep(0.05)
        return False

    # ------------------------------------------------------------------ /clock
    def bag_time_ns(self) -> int:
        """The bag time now: the first log time before ``run``, then the replay's schedule."""
        if self._origin is None:
            return self.info.start_ns
        ns0, wall0 = self._origin
        return ns0 + int((time.monotonic() - wall0) * self.rate * 1e9)

    def publish_clock(self, ns: int | None = None) -> None:
        """One /clock message at bag time ``ns`` (default: now), never behind the last one."""
        if self.clock_pub is None:
            return
        with self._clock_lock:
            ns = max(self._clock_ns, self.bag_time_ns() if ns is None else int(ns))
            msg = self._clock_cls()
            msg.clock.sec, msg.clock.nanosec = divmod(ns, 10**9)
            self.clock_pub.publish(msg)
            self._clock_ns = ns
            self.clock_count += 1

    def start_clock(self) -> None:
        """Publish /clock from a thread, ``clock_hz`` times a second, until ``stop_clock``."""
        if self.clock_pub is None or self._clock_thread is not None:
            return
        self._clock_stop.clear()

        def loop():
            while not self._clock_stop.is_set():
                try:
                    self.publish_clock()
                except Exception:             # the context was shut down under us
                    return
                self._clock_stop.wait(self.clock_period)
        self._clock_thread = threading.Thread(target=loop, name="a2si-clock", daemon=True)
        self._clock_thread.start()

    def stop_clock(self) -> None:
        """Stop the /clock thread started by ``start_clock`` (waits up to 2 s for it); no-op
        without one."""
        if self._clock_thread is not None:
            self._clock_stop.set()
            self._clock_thread.join(timeout=2.0)
            self._clock_thread = None

    # ------------------------------------------------------------------ replay
    def run(self) -> int:
        """Replay the whole bag (blocking); returns the number of bag messages published
        (/clock not counted)."""
        own_clock = self.clock_pub is not None and self._clock_thread is None
        if own_clock:
            self.start_clock()
        sent = 0
        t0_bag = t0_wall = None
        try:
            for topic, ns, raw in _messages(self.info.path, list(self.publishers)):
                if self.stop_event.is_set():
                    break
                if t0_bag is None:
                    t0_bag, t0_wall = ns, time.monotonic()
                    with self._clock_lock:
                        self._origin = (t0_bag, t0_wall)
                delay = t0_wall + (ns - t0_bag) / 1e9 / self.rate - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                self.publish_clock(ns)
                self.publishers[topic].publish(bytes(raw))
                sent += 1
                if self.on_publish is not None:
                    self.on_publish(topic, ns, time.time())
        finally:
            if own_clock:
                self.stop_clock()
        return sent
