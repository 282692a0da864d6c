"""register_node's input callbacks: every message is converted, checked and handed on.

``InputsMixin`` is one part of ``RegisterNode`` (a2si_ros.register_node): the subscription
callbacks for images (raw and compressed), CameraInfo, clouds, the map, priors and the
relocalize service, the stamp policy of every synchronised stream and the size-before-decoding
subscriptions. A bad message becomes a diagnostic (``_bad_input``), never an exception; a
good set goes through the synchroniser into the single-slot mailbox the inference callback
takes from. The policy is described in the node module's docstring and docs/ros.md.
"""
from __future__ import annotations

import traceback
from dataclasses import dataclass

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import PoseWithCovarianceStamped
from rclpy.qos import DurabilityPolicy, QoSProfile
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_srvs.srv import Trigger

from a2si_core import frames, localization
from a2si_core.geometry import invert_transform
from a2si_ros.conversions import (ConversionError, camera_info_to_K, cloud_to_numpy,
                                  compressed_image_to_numpy, image_to_numpy, pose_msg_to_matrix,
                                  serialized_dims, stamp_to_ns)
from a2si_ros.sync import BUSY_DROP, WAIT_DROP

# REP-103 body axes (x forward, y left, z up) expressed in the OpenCV optical frame.
T_OPTICAL_FROM_BODY = np.array([[0.0, -1.0, 0.0, 0.0],
                                [0.0, 0.0, -1.0, 0.0],
                                [1.0, 0.0, 0.0, 0.0],
                                [0.0, 0.0, 0.0, 1.0]])
# A stamp this far behind its stream's last one is a restart of that stream's clock (a bag
# replayed again, a driver restarted), not a reordering: DDS reorders by milliseconds, and the
# age check keeps anything older than max_image_age out before this point.
STREAM_RESTART_S = 2.0


@dataclass
class Frame:
    """One synchronised input, converted."""
    stamp_ns: int
    header_stamp: object
    image: np.ndarray
    image_frame: str
    K: np.ndarray
    D: np.ndarray
    distortion_model: str
    info_size: tuple[int, int]
    info_frame: str
    cloud: np.ndarray | None
    cloud_frame: str
    cloud_colors: np.ndarray | None = None   # (N,3) uint8 RGB rows of ``cloud``


class InputsMixin:
    """Subscription callbacks of ``RegisterNode``."""

    def _guarded(self, kind: str, callback):
        """An exception escaping a callback would stop the executor: report it instead."""
        def run(*args):
            try:
                callback(*args)
            except Exception as exc:
                self.get_logger().error(f"{kind} callback failed: {exc}\n{traceback.format_exc()}")
                self._bad_input(kind, DiagnosticStatus.ERROR, f"internal error: {exc}")
        return run

    def _check_stamp(self, kind: str, header) -> int | None:
        """The stamp policy of every synchronised stream; the stamp (ns), or None = dropped.

        Stale and future stamps are refused before the order check, so neither ever becomes
        the stream's order reference; a stamp far behind that reference restarts the streams.
        """
        try:
            ns = stamp_to_ns(header.stamp)
        except ConversionError as exc:
            self._bad_input(kind, DiagnosticStatus.ERROR, str(exc))
            return None
        image_ns = ns if kind == "image" else None      # diagnostics name images by stamp
        age = (self.get_clock().now().nanoseconds - ns) * 1e-9
        max_age, max_future = self.p["max_image_age"], self.p["max_future_stamp"]
        if max_age > 0 and age > max_age:
            self._bad_input(kind, DiagnosticStatus.WARN,
                            f"stale: stamp is {age:.2f} s old > max_image_age {max_age}", image_ns)
            return None
        if max_future > 0 and -age > max_future:
            self._bad_input(kind, DiagnosticStatus.WARN,
                            f"stamp {-age:.2f} s in the future > max_future_stamp {max_future} "
                            f"(clock fault?)", image_ns)
            return None
        last = self.last_received[kind]
        if ns <= last:
            if (last - ns) * 1e-9 <= STREAM_RESTART_S:
                self._bad_input(kind, DiagnosticStatus.WARN,
                                f"out-of-order: stamp {ns} not newer than {last}", image_ns)
                return None
            self._restart_streams(kind, ns, last)
        self.last_received[kind] = ns
        return ns

    def _restart_streams(self, kind: str, ns: int, last: int) -> None:
        """The clock of ``kind`` jumped back: start the stamp order afresh on every stream."""
        for stream in self.last_received:
            self.last_received[stream] = -1
        self.sync.reset()
        with self._lock:
            self.counts["stream_restarts"] += 1
        self.localizer.restart()
        message = (f"{kind}: stamp jumped back {(last - ns) * 1e-9:.2f} s (> {STREAM_RESTART_S} "
                   f"s): stream restarted, e.g. a bag replayed again; stamp order, synchroniser "
                   f"and jump reference reset")
        self.get_logger().warn(message)
        self._publish_status(self._status(DiagnosticStatus.WARN, message,
                                          {"reason": message, "input": kind}))

    def _offer(self, stream: str, ns: int, item) -> None:
        match = self.sync.add(stream, ns, item)
        if match is None:
            return
        image_ns, (img, header, img_frame) = match["image"]
        if "camera_info" in match:
            info = match["camera_info"][1]
        elif self.latest_info is not None:
            info = self.latest_info
        else:
            self._bad_input("camera_info", DiagnosticStatus.WARN,
                            f"no CameraInfo received on '{self.p['camera_info_topic']}' yet",
                            image_ns)
            return
        cloud, cloud_frame, colors = match["cloud"][1] if "cloud" in match else (None, "", None)
        replaced = self.slot.put(Frame(image_ns, header.stamp, img, img_frame, *info, cloud,
                                       cloud_frame, colors))
        self.wake.trigger()
        if replaced is not None:        # every image gets an answer, a dropped one at once
            self._answer_dropped(replaced, BUSY_DROP)

    def _answer_dropped(self, frame: Frame, reason: str) -> None:
        """The answer for an image that inference will not take (``sync.BUSY_DROPS``)."""
        self._publish_status(self._status(DiagnosticStatus.WARN, reason, {
            "reason": reason, "image_stamp": str(frame.stamp_ns)}))
        self.dropped_frames.add(frame)     # map mode: the flow may follow it later

    def _answer_waiting(self) -> None:
        """Timer: the image waiting in the slot for longer than ``max_busy_wait`` after its
        stamp, while inference is busy, is answered as dropped now: else a camera slower than
        1 / max_busy_wait would get that answer only when its next image replaced it (at
        6 Hz, 167 ms). The image that comes next is then registered, the fresher one."""
        wait_ns = int(round(self.p["max_busy_wait"] * 1e9))
        if wait_ns <= 0 or not self.busy:
            return
        oldest_ns = self.get_clock().now().nanoseconds - wait_ns
        frame = self.slot.drop_if(lambda f: f.stamp_ns <= oldest_ns)
        if frame is not None:
            self._answer_dropped(frame, WAIT_DROP)

    def _sized_subscription(self, kind: str, msg_type, topic: str, callback, qos,
                            limit: str) -> None:
        """Subscribe to a stream whose messages can be huge (images, clouds, the map) in raw
        form: height x width are read from the serialized header and a message over the
        ``limit`` parameter is refused before it is decoded into a second full copy. DDS keeps
        the receive buffer it grew for that message for the reader's lifetime, so the
        subscription is then recreated (``_renew``), which gives the memory back."""
        what, unit = ("image", "pixels") if msg_type is Image else ("point cloud", "points")

        def on_raw(raw: bytes) -> None:
            if kind in self.rates:
                self.rates[kind].tick()
            dims = serialized_dims(raw)
            if dims is not None and dims[0] * dims[1] > self.p[limit]:
                self._bad_input(kind, DiagnosticStatus.ERROR,
                                f"{what} too large by its header: {dims[1]}x{dims[0]} = "
                                f"{dims[0] * dims[1]} {unit} > {limit} {self.p[limit]}; "
                                "not decoded")
                self._renew(kind)
                return
            try:
                msg = deserialize_message(raw, msg_type)
            except Exception as exc:  # noqa: BLE001 - any undecodable payload is bad input
                self._bad_input(kind, DiagnosticStatus.ERROR,
                                f"undecodable {msg_type.__name__} ({len(raw)} bytes): {exc}")
                return
            callback(msg)

        spec = (msg_type, topic, self._guarded(kind, on_raw), qos)
        self._sized[kind] = (self.create_subscription(*spec, raw=True), spec)

    def _renew(self, kind: str) -> None:
        """Recreate the subscription of ``kind`` (frees what DDS buffered for an oversized
        message). The map's comes back volatile: a transient-local reader would be handed the
        same latched oversized map again at once; later maps still arrive as published."""
        old, (msg_type, topic, callback, qos) = self._sized[kind]
        if qos.durability == DurabilityPolicy.TRANSIENT_LOCAL:
            qos = QoSProfile(depth=qos.depth, history=qos.history, reliability=qos.reliability,
                             durability=DurabilityPolicy.VOLATILE)
        self.destroy_subscription(old)
        spec = (msg_type, topic, callback, qos)
        self._sized[kind] = (self.create_subscription(*spec, raw=True), spec)

    def _on_image(self, msg: Image) -> None:
        try:
            img = image_to_numpy(msg, self.p["max_image_pixels"])
        except ConversionError as exc:
            self._bad_input("image", DiagnosticStatus.ERROR, str(exc), self._safe_ns(msg))
            return
        self._accept_image(msg, img)

    def _on_compressed_image(self, msg: CompressedImage) -> None:
        self.rates["image"].tick()
        try:
            img = compressed_image_to_numpy(msg, self.p["max_image_pixels"])
        except ConversionError as exc:
            self._bad_input("image", DiagnosticStatus.ERROR, str(exc), self._safe_ns(msg))
            return
        self._accept_image(msg, img)

    def _accept_image(self, msg: Image | CompressedImage, img: np.ndarray) -> None:
        """The checks after decoding, the same for raw and compressed images."""
        rows, cols = self.registrar.min_image_size
        if img.shape[0] < rows or img.shape[1] < cols:
            self._bad_input("image", DiagnosticStatus.ERROR,
                            f"image {img.shape[1]}x{img.shape[0]} is smaller than the model's "
                            f"coarse patch grid {cols}x{rows}", self._safe_ns(msg))
            return
        if not self._frame_ok("image", msg.header.frame_id, self.p["camera_frame_id"],
                              self._safe_ns(msg)):
            return
        ns = self._check_stamp("image", msg.header)
        if ns is not None:
            self.camera_frame = msg.header.frame_id   # the extrinsic's child for /initialpose
            self._offer("image", ns, (img, msg.header, msg.header.frame_id))

    def _on_info(self, msg: CameraInfo) -> None:
        self.rates["camera_info"].tick()
        try:
            K, D, model, size = camera_info_to_K(msg, rectified=self.p["image_rect"])
        except ConversionError as exc:
            self._bad_input("camera_info", DiagnosticStatus.ERROR, str(exc))
            return
        if not self._frame_ok("camera_info", msg.header.frame_id, self.p["camera_frame_id"]):
            return
        info = (K, D, model, size, msg.header.frame_id)
        if self.p["sync_camera_info"]:
            ns = self._check_stamp("camera_info", msg.header)
            if ns is not None:
                self._offer("camera_info", ns, info)
        else:
            self.latest_info = info   # used with every image: its stamp plays no part

    def _read_cloud(self, msg: PointCloud2) -> tuple[np.ndarray, np.ndarray | None]:
        """Points and, with ``use_cloud_color``, their colours (None when the cloud has none).
        Without it a colour field is not even read, so a malformed one costs nothing."""
        if self.p["use_cloud_color"]:
            return cloud_to_numpy(msg, self.p["max_cloud_points"], with_colors=True)
        return cloud_to_numpy(msg, self.p["max_cloud_points"]), None

    def _on_cloud(self, msg: PointCloud2) -> None:
        try:
            pts, colors = self._read_cloud(msg)
        except ConversionError as exc:
            self._bad_input("cloud", DiagnosticStatus.ERROR, str(exc))
            return
        if len(pts) < self.p["min_cloud_points"]:
            self._bad_input("cloud", DiagnosticStatus.WARN,
                            f"{len(pts)} finite points < min_cloud_points "
                            f"{self.p['min_cloud_points']}")
            return
        if not self._frame_ok("cloud", msg.header.frame_id, self.p["frame_id"]):
            return
        ns = self._check_stamp("cloud", msg.header)
        if ns is not None:
            self._offer("cloud", ns, (pts, msg.header.frame_id, colors))

    def _on_map(self, msg: PointCloud2) -> None:
        try:
            pts, colors = self._read_cloud(msg)
        except ConversionError as exc:
            self._bad_input("map", DiagnosticStatus.ERROR, str(exc))
            return
        if self._frame_ok("map", msg.header.frame_id, self.p["frame_id"]):
            self._take_map(pts, colors, msg.header.frame_id, "map received")

    def _take_map(self, pts: np.ndarray, colors: np.ndarray | None, frame: str,
                  what: str) -> str:
        """A map from the topic or ``map_file``, checked and indexed: '', or why it was refused
        (reported as a bad map input too)."""
        # Stray far points would size the global search grid and the crops around them.
        far = localization.far_outliers(pts)
        if far.any():
            pts = pts[~far]
            colors = None if colors is None else colors[~far]
        if len(pts) < self.p["min_cloud_points"]:
            return self._refuse_map(DiagnosticStatus.WARN,
                                    f"{len(pts)} finite points < min_cloud_points")
        reach = float(np.abs(pts).max())
        if reach > localization.MAX_COORDINATE_M:
            return self._refuse_map(DiagnosticStatus.ERROR,
                                    f"map coordinates reach {reach:.3g} m, beyond "
                                    f"{localization.MAX_COORDINATE_M:g} m from its origin, where "
                                    "float32 points are coarser than the model's voxels; give "
                                    "it in a local frame")
        try:
            indexed = self.localizer.set_map(pts, colors, frame,
                                             None if colors is not None else self.carried_paint)
        except ValueError as exc:
            return self._refuse_map(DiagnosticStatus.ERROR, f"cannot index the map: {exc}")
        dropped = f", {int(far.sum())} far outlier point(s) dropped" if far.any() else ""
        self.get_logger().info(f"{what}: {len(pts)} points in '{frame}'{dropped}; {indexed}")
        return ""

    def _refuse_map(self, level, reason: str) -> str:
        self._bad_input("map", level, reason)
        return reason

    def _on_initialpose(self, msg: PoseWithCovarianceStamped) -> None:
        """RViz's "2D Pose Estimate": with ``initialpose_frame: base_link`` a pose of the base,
        turned into the camera prior through the extrinsic (a2si_core.frames)."""
        if self.p["initialpose_frame"] == "camera":
            self._on_prior(msg)
            return
        try:
            T_map_from_base = pose_msg_to_matrix(msg)
            uncertainty = frames.planar_uncertainty(msg.pose.covariance)
        except (ConversionError, ValueError) as exc:
            self._bad_input("prior", DiagnosticStatus.ERROR, f"initialpose: {exc}")
            return
        # the camera's extrinsic from TF when known (camera_extrinsic), else the parameters
        camera_frame = self.p["camera_frame_id"] or self.camera_frame
        T_base_from_camera, source = self._extrinsic(camera_frame)
        if T_base_from_camera is None:
            self._bad_input("prior", DiagnosticStatus.WARN,
                            f"initialpose: no camera extrinsic {self.p['base_frame']} -> "
                            f"'{camera_frame}' ({source})")
            return
        T_cam_from_map = frames.camera_prior_from_base_pose(T_map_from_base, T_base_from_camera)
        self._on_prior(msg, invert_transform(T_cam_from_map), uncertainty, T_base_from_camera)

    def _on_prior(self, msg, T_map_from_cam: np.ndarray | None = None,
                  uncertainty: frames.PlanarUncertainty | None = None,
                  T_base_from_camera: np.ndarray | None = None) -> None:
        """A prior camera pose; ``T_map_from_cam`` given = already in the optical convention
        (from a base pose), else read from ``msg`` in ``pose_convention``."""
        try:
            T_map_from_pose = pose_msg_to_matrix(msg) if T_map_from_cam is None else T_map_from_cam
        except ConversionError as exc:
            self._bad_input("prior", DiagnosticStatus.ERROR, str(exc))
            return
        reach = float(np.abs(T_map_from_pose[:3, 3]).max())
        if reach > localization.MAX_COORDINATE_M:
            self._bad_input("prior", DiagnosticStatus.ERROR,
                            f"prior position {reach:.3g} m from the origin is beyond "
                            f"{localization.MAX_COORDINATE_M:g} m, farther than any float32 map "
                            "reaches")
            return
        expected = self.p["frame_id"] or self.localizer.map_frame
        if not self._frame_ok("prior", msg.header.frame_id, expected):
            return
        if self.p["pose_convention"] == "body" and T_map_from_cam is None:
            T_map_from_pose = T_map_from_pose @ invert_transform(T_OPTICAL_FROM_BODY)
        self.localizer.set_prior(invert_transform(T_map_from_pose), uncertainty,
                                 T_base_from_camera)
        self.get_logger().info("prior pose received")

    def _on_relocalize(self, request: Trigger.Request, response: Trigger.Response
                       ) -> Trigger.Response:
        """``~/relocalize``: forget the pose and search the map globally from the next image.
        Only raises a flag: the tracker belongs to the inference thread."""
        if not self.map_mode:
            response.success, response.message = False, "relocalize needs mode:=map"
        elif not self.p["global_search"]:
            response.success = False
            response.message = "global_search is off: publish a prior pose instead"
        else:
            self.localizer.request_relocalize()
            response.success = True
            response.message = "global search from the next image"
            self.get_logger().info("relocalization requested")
        return response

    def _frame_ok(self, kind: str, got: str, expected: str, stamp_ns: int | None = None) -> bool:
        if expected and got and got != expected:
            self._bad_input(kind, DiagnosticStatus.WARN,
                            f"mismatched frame_id '{got}' (expected '{expected}')", stamp_ns)
            return False
        return True

    @staticmethod
    def _safe_ns(msg) -> int | None:
        try:
            return stamp_to_ns(msg.header.stamp)
        except ConversionError:
            return None

