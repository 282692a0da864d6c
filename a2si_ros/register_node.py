"""register_node: live image-to-point-cloud registration (A2SI) as a ROS 2 localization node.

Fragment mode: Image + CameraInfo + a local PointCloud2, paired by approximate time.
Map mode: a latched map PointCloud2 plus a prior pose (topic or the last good estimate);
the map is cropped to the prior frustum, or searched coarsely when no prior exists.

Threading: subscriptions and the diagnostics timer share the default (mutually exclusive)
group and only convert, validate and hand off; a guard condition wakes the inference
callback, which runs alone in its own MutuallyExclusiveCallbackGroup and always takes the
newest synchronised input from a single-slot mailbox. A MultiThreadedExecutor runs both, so
no subscription ever waits for inference and memory is bounded by the sync queues plus one
slot. Topics, parameters, frames and the covariance are documented in docs/ros.md.

Input policy (every stream): a message is dropped with a diagnostic when it is malformed, when
its header says it is over the size limit (images and clouds are taken serialized and sized
from their header before decoding; the subscription is then recreated, which frees the buffer
DDS grew for it), when it is stale or stamped in the future, or when it is not newer than its
stream's last message. A future stamp never becomes the order reference, so one bad clock
reading cannot hold back the messages after it; a stamp far behind it means the stream's clock
was restarted (a bag replayed again) and resets the order, the synchroniser and the jump check.
"""
from __future__ import annotations

import dataclasses
import faulthandler
import re
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

# Before numpy (which cv2 and rclpy import too): a2si_core caps numpy's OpenBLAS pool at one
# thread and sets OpenMP's passive wait, settings that only take effect before the first import.
import a2si_core  # noqa: F401  isort: skip
import cv2
import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import InvalidParameterValueException, ParameterException
from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
from rclpy.node import Node
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_srvs.srv import Trigger

from a2si_core import frames, localization
from a2si_core.frames import OPTICAL_RPY
from a2si_core.geometry import invert_transform
from a2si_core.tracking import Tracker, TrackingConfig, TrackingState
from a2si_ros.conversions import (ConversionError, Undistorter, camera_info_to_K,
                                  cloud_to_numpy, compressed_image_to_numpy, image_to_numpy,
                                  make_pose_stamped,
                                  make_pose_with_covariance, numpy_to_image,
                                  pose_msg_to_matrix, serialized_dims, stamp_to_ns,
                                  to_model_image)
from a2si_ros.sync import ApproximateSync, LatestSlot, RateMeter

# REP-103 body axes (x forward, y left, z up) expressed in the OpenCV optical frame.
T_OPTICAL_FROM_BODY = np.array([[0.0, -1.0, 0.0, 0.0],
                                [0.0, 0.0, -1.0, 0.0],
                                [1.0, 0.0, 0.0, 0.0],
                                [0.0, 0.0, 0.0, 1.0]])
# The inference group needs one thread, conversions and diagnostics one more; a third keeps
# diagnostics flowing while a burst of large clouds is being converted.
EXECUTOR_THREADS = 3
# A stamp this far behind its stream's last one is a restart of that stream's clock (a bag
# replayed again, a driver restarted), not a reordering: DDS reorders by milliseconds, and the
# age check keeps anything older than max_image_age out before this point.
STREAM_RESTART_S = 2.0

_F, _I, _S, _B = (ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_INTEGER,
                  ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_BOOL)

# name -> (default, description, range (lo, hi) or choices tuple or None, read_only)
PARAMETERS: dict[str, tuple] = {
    "mode": ("fragment", "fragment (image+camera_info+local cloud) or map (latched map + prior)",
             ("fragment", "map"), True),
    "checkpoint": ("", "model checkpoint path; empty = the shipped default "
                   "(a2si_core/weights), random weights with a warning if none is shipped",
                   None, True),
    "preset": ("", "empty = use the checkpoint; live/paper = build that preset with RANDOM "
               "weights (tests and benchmarks only)", ("", "live", "paper"), True),
    "variant": ("M8", "paper variant used with preset", ("M1", "M2", "M3", "M4", "M5", "M6",
                                                          "M7", "M8"), True),
    "device": ("cpu", "torch device: cpu, cuda or cuda:N", None, True),
    "image_topic": ("image", "sensor_msgs/Image input", None, True),
    "image_transport": ("raw", "raw: sensor_msgs/Image on image_topic; compressed: "
                        "sensor_msgs/CompressedImage (jpeg/png) on <image_topic>/compressed",
                        ("raw", "compressed"), True),
    "image_rect": (False, "the image is already rectified (image_proc's image_rect): "
                   "intrinsics from CameraInfo P, no undistortion", None, True),
    "camera_info_topic": ("camera_info", "sensor_msgs/CameraInfo input", None, True),
    "cloud_topic": ("cloud", "fragment mode: local sensor_msgs/PointCloud2", None, True),
    "map_topic": ("map_cloud", "map mode: latched (transient-local) map PointCloud2", None, True),
    "prior_pose_topic": ("prior_pose", "map mode: geometry_msgs/PoseStamped prior camera pose",
                         None, True),
    "initialpose_topic": ("initialpose", "map mode: PoseWithCovarianceStamped prior (RViz)",
                          None, True),
    "pose_topic": ("pose", "geometry_msgs/PoseStamped output", None, True),
    "pose_cov_topic": ("pose_with_covariance", "PoseWithCovarianceStamped output", None, True),
    "match_image_topic": ("match_image", "match visualisation output", None, True),
    "frame_id": ("", "frame of the published poses; empty = the cloud's/map's header frame; "
                 "non-empty = clouds/maps/priors in another (non-empty) frame are rejected",
                 None, True),
    "camera_frame_id": ("", "expected image/camera_info frame; empty = accept any", None, True),
    "pose_convention": ("optical", "pose of the optical frame (z forward, x right, y down) "
                        "or of the REP-103 body frame (x forward, y left, z up) at the same "
                        "origin; priors are read in the same convention", ("optical", "body"),
                        False),
    "initialpose_frame": ("base_link", "initialpose is the pose of: base_link (RViz's 2D Pose "
                          "Estimate; the camera prior goes through base_from_camera_xyz_rpy "
                          "and camera_height) or camera (read like prior_pose)",
                          ("base_link", "camera"), False),
    "camera_height": (1.0, "m the camera is lifted above base_link, on top of the extrinsic's "
                      "z (for users without a measured extrinsic)", (-100.0, 100.0), False),
    "base_from_camera_xyz_rpy": ([0.0, 0.0, 0.0, *OPTICAL_RPY], "camera optical frame in "
                                 "base_link: x, y, z (m), roll, pitch, yaw (rad, URDF order); "
                                 "default: looking along base +x", None, False),
    "sync_slop": (0.05, "max stamp spread (s) within one synchronised set", (0.0, 10.0), False),
    "sync_queue_size": (10, "messages kept per input stream while waiting for a match",
                        (1, 100), True),
    "sync_camera_info": (True, "true: CameraInfo is part of the synchronised set; false: the "
                         "latest CameraInfo is used with every image", None, True),
    "max_image_age": (1.0, "images, clouds and synchronised CameraInfo older than this many "
                      "seconds against the node clock are rejected; 0 disables", (0.0, 3600.0),
                      False),
    "max_future_stamp": (0.1, "messages stamped more than this many seconds ahead of the node "
                         "clock are rejected (a clock fault; as the order reference they would "
                         "hold back every later message); 0 disables", (0.0, 3600.0), False),
    "max_image_pixels": (4096 * 4096, "larger images are rejected", (1, 1 << 28), False),
    "max_cloud_points": (2_000_000, "larger clouds (height*width) are rejected", (1, 1 << 28),
                         False),
    "min_cloud_points": (50, "clouds/crops with fewer finite points are rejected",
                         (1, 1 << 28), False),
    "min_inliers": (15, "fewer PnP inliers: rejected (diagnostic only)", (0, 1_000_000), False),
    "min_inlier_ratio": (0.0, "lower inlier ratio: rejected", (0.0, 1.0), False),
    "max_translation_jump": (1.0, "metres the camera may move between accepted poses within "
                             "jump_timeout; 0 disables", (0.0, 1000.0), False),
    "max_rotation_jump": (45.0, "degrees the camera may turn between accepted poses within "
                          "jump_timeout; 0 disables", (0.0, 180.0), False),
    "jump_timeout": (2.0, "an accepted pose older than this (s, by image stamp) no longer "
                     "constrains jumps", (0.0, 3600.0), False),
    "crop_depth_min": (0.1, "map mode: nearest kept depth (m) of the prior frustum",
                       (0.0, 1000.0), False),
    "crop_depth_max": (6.0, "map mode: farthest kept depth (m)", (0.01, 1000.0), False),
    "crop_margin": (0.25, "map mode: frustum margin as a fraction of the image size per side",
                    (0.0, 5.0), False),
    "global_search": (True, "map mode without prior (or an empty prior crop): search map crops",
                      None, False),
    "global_crop_size": (4.0, "global search cube side (m)", (0.1, 1000.0), False),
    "global_stride": (2.0, "global search crop-centre pitch (m)", (0.05, 1000.0), False),
    "global_max_crops": (50, "global search: at most this many crops (most populated)",
                         (1, 100_000), False),
    "max_rejections": (5, "map mode: consecutive frames without an accepted pose while "
                       "TRACKING before the node is LOST and searches the map globally",
                       (1, 1_000_000), False),
    "pnp_seeded_iterations": (100, "map mode: RANSAC iterations when the matches agree with the "
                              "predicted pose (it then seeds PnP); 0 = always full RANSAC",
                              (0, 1_000_000), False),
    "pnp_reprojection_error": (0.0, "PnP RANSAC threshold in network-input pixels; 0 = the "
                               "model config's", (0.0, 100.0), True),
    "pnp_iterations": (0, "PnP RANSAC iterations; 0 = the model config's", (0, 1_000_000), True),
    "pnp_confidence": (0.0, "PnP RANSAC confidence; 0 = the model config's", (0.0, 1.0), True),
    "pnp_guided": ("model", "guided re-matching after PnP (more accurate on scenes unlike the "
                   "training data, costs CPU time): on, off, or model = the model config's",
                   ("model", "on", "off"), True),
    "use_cloud_color": (True, "pass the rgb/rgba colour of clouds and the map to the model "
                        "(colour models use it, others ignore it)", None, True),
    "covariance_min_pixel_sigma": (1.0, "floor of the pixel noise used for the covariance",
                                   (0.01, 100.0), False),
    "publish_match_image": (False, "publish the match visualisation", None, False),
    "diagnostics_period": (1.0, "seconds between periodic /diagnostics", (0.05, 60.0), True),
    "log_throttle": (5.0, "seconds between terminal WARN lines of one rejection reason or "
                     "bad-input kind (the rest are counted in the next line); 0 = every one",
                     (0.0, 3600.0), False),
    "status_log_period": (5.0, "seconds between one-line INFO status reports (rates, "
                          "counts, drops); 0 = none", (0.0, 3600.0), True),
}

_DEVICE = re.compile(r"^(cpu|cuda(:\d+)?)$")


def _descriptor(name, default, text, spec, read_only) -> ParameterDescriptor:
    d = ParameterDescriptor(name=name, description=text, read_only=read_only)
    if isinstance(default, bool):
        d.type = _B
    elif isinstance(default, int):
        d.type = _I
    elif isinstance(default, float):
        d.type = _F
    elif isinstance(default, list):
        d.type = ParameterType.PARAMETER_DOUBLE_ARRAY
    else:
        d.type = _S
    if isinstance(spec, tuple) and not isinstance(default, str):
        lo, hi = spec
        if d.type == _I:
            d.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=0)]
        else:
            d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi),
                                                         step=0.0)]
    elif isinstance(spec, tuple):
        d.additional_constraints = "one of: " + ", ".join(repr(c) for c in spec)
    return d


def _check_value(name: str, value) -> str:
    """'' when ``value`` is acceptable for ``name`` beyond what the descriptor enforces."""
    default, _, spec, _ = PARAMETERS[name]
    if isinstance(default, str) and isinstance(spec, tuple) and value not in spec:
        return f"{name}={value!r} is not one of {list(spec)}"
    if name == "device" and not _DEVICE.match(value):
        return f"device={value!r} is not cpu, cuda or cuda:N"
    if name == "base_from_camera_xyz_rpy":
        try:
            frames.xyz_rpy_to_matrix(value)
        except ValueError as exc:
            return f"{name}: {exc}"
    return ""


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


class RegisterNode(Node):
    def __init__(self, **kwargs):
        super().__init__("register_node", **kwargs)
        for name, (default, text, spec, ro) in PARAMETERS.items():
            self.declare_parameter(name, default, _descriptor(name, default, text, spec, ro))
        for name in PARAMETERS:
            problem = _check_value(name, self.get_parameter(name).value)
            if problem:
                raise InvalidParameterValueException(name, self.get_parameter(name).value,
                                                     problem)
        self.p = {name: self.get_parameter(name).value for name in PARAMETERS}
        problem = self._cross_check(self.p)
        if problem:
            raise InvalidParameterValueException("crop_depth_min", self.p["crop_depth_min"],
                                                 problem)
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self.get_logger().info("loading the model")
        self.registrar = self._build_registrar()
        self.map_mode = self.p["mode"] == "map"
        streams = ["image"] + (["camera_info"] if self.p["sync_camera_info"] else [])
        if not self.map_mode:
            streams.append("cloud")
        self.sync = ApproximateSync(streams, self.p["sync_slop"], self.p["sync_queue_size"])
        self.slot = LatestSlot()
        self.undistort = Undistorter()
        self.rates = {k: RateMeter() for k in ("image", "camera_info", "cloud", "pose")}
        self.bad_inputs: dict[str, int] = {}
        self.counts = {"registered": 0, "rejected": 0, "not_registered": 0, "errors": 0,
                       "stream_restarts": 0}
        self.last = {"level": DiagnosticStatus.OK, "message": "waiting for input",
                     "inliers": 0, "inlier_ratio": 0.0, "inference_ms": 0.0, "latency_ms": 0.0}
        # newest accepted stamp per synchronised stream: the out-of-order reference
        self.last_received = {stream: -1 for stream in streams}
        self.latest_info: tuple | None = None
        self.map_points: np.ndarray | None = None
        self.map_colors: np.ndarray | None = None   # (N,3) uint8 rows of map_points
        self.map_frame = ""
        self.map_crops: list[np.ndarray] | None = None
        # per-map cell index for the frustum crop, built when the map arrives (content-keyed)
        self.map_index: localization.MapIndex | None = None
        # an external prior (topic) not yet applied: it seeds the tracker at the next image
        self.prior: np.ndarray | None = None   # T_cam_from_map
        # an /initialpose base pose's uncertainty, pending with ``prior`` (under the lock), then,
        # once it seeded the tracker, ``seed_uncertainty`` (inference thread only): it widens the
        # crops around that seed until a pose is accepted (None: crop_margin alone)
        self.prior_uncertainty: frames.PlanarUncertainty | None = None
        self.seed_uncertainty: frames.PlanarUncertainty | None = None
        self.accepted: tuple[int, np.ndarray, str] | None = None  # (stamp, T_cam_from_cloud, frame)
        # map mode: motion model and TRACKING / LOST / SEARCHING; touched by the inference
        # thread only (the service only raises relocalize_requested)
        self.tracker = Tracker(self._tracking_config(self.p))
        self.registrar.tracking = self.tracker.cfg
        self.relocalize_requested = False
        self._lock = threading.Lock()

        self.infer_group = MutuallyExclusiveCallbackGroup()
        self.wake = self.create_guard_condition(self._infer, callback_group=self.infer_group)
        p, g = self.p, self._guarded
        # kind -> (subscription, how to create it again); see _sized_subscription
        self._sized: dict[str, tuple[object, tuple]] = {}
        if p["image_transport"] == "compressed":
            # image_transport's naming; its size limit is read from the jpeg/png header
            self.create_subscription(CompressedImage, p["image_topic"] + "/compressed",
                                     g("image", self._on_compressed_image),
                                     qos_profile_sensor_data)
        else:
            self._sized_subscription("image", Image, p["image_topic"], self._on_image,
                                     qos_profile_sensor_data, "max_image_pixels")
        self.create_subscription(CameraInfo, p["camera_info_topic"],
                                 g("camera_info", self._on_info), qos_profile_sensor_data)
        if self.map_mode:
            latched = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                                 reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self._sized_subscription("map", PointCloud2, p["map_topic"], self._on_map, latched,
                                     "max_cloud_points")
            self.create_subscription(PoseStamped, p["prior_pose_topic"],
                                     g("prior", self._on_prior), 10)
            self.create_subscription(PoseWithCovarianceStamped, p["initialpose_topic"],
                                     g("prior", self._on_initialpose), 10)
        else:
            self._sized_subscription("cloud", PointCloud2, p["cloud_topic"], self._on_cloud,
                                     qos_profile_sensor_data, "max_cloud_points")
        self.pub_pose = self.create_publisher(PoseStamped, p["pose_topic"], 10)
        self.pub_cov = self.create_publisher(PoseWithCovarianceStamped, p["pose_cov_topic"], 10)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.pub_match = self.create_publisher(Image, p["match_image_topic"], 1)
        self.create_service(Trigger, "~/relocalize", self._on_relocalize)
        self.create_timer(p["diagnostics_period"], g("diagnostics", self._periodic_diagnostics))
        # log key -> (monotonic time of its last line, lines suppressed since): see _log_event
        self._log_last: dict[str, tuple[float, int]] = {}
        if p["status_log_period"] > 0:
            self.create_timer(p["status_log_period"], g("status_log", self._status_log))
        self.get_logger().info(f"register_node ready in {p['mode']} mode on {p['device']}")

    # ------------------------------------------------------------------ parameters
    @staticmethod
    def _cross_check(values: dict) -> str:
        if values["crop_depth_min"] >= values["crop_depth_max"]:
            return (f"crop_depth_min {values['crop_depth_min']} must be < crop_depth_max "
                    f"{values['crop_depth_max']}")
        return ""

    def _on_set_parameters(self, params) -> SetParametersResult:
        new = dict(self.p)
        for prm in params:
            if prm.name in PARAMETERS:
                problem = _check_value(prm.name, prm.value)
                if problem:
                    return SetParametersResult(successful=False, reason=problem)
                new[prm.name] = prm.value
        problem = self._cross_check(new)
        if problem:
            return SetParametersResult(successful=False, reason=problem)
        if any(new[k] != self.p[k] for k in ("global_crop_size", "global_stride",
                                              "global_max_crops", "min_cloud_points")):
            self.map_crops = None
        self.p = new
        self.sync.slop_ns = int(round(new["sync_slop"] * 1e9))
        self.tracker.cfg = self.registrar.tracking = self._tracking_config(new)
        return SetParametersResult(successful=True)

    @staticmethod
    def _tracking_config(values: dict) -> TrackingConfig:
        # seeded_iterations 0 (no seeding) is honoured by not passing the prior; the config
        # itself needs >= 1
        return TrackingConfig(max_rejections=values["max_rejections"],
                              seeded_iterations=max(values["pnp_seeded_iterations"], 1))

    def _build_registrar(self):
        from a2si_core.config import make_config
        from a2si_core.registrar import Registrar
        p = self.p
        pnp = {k: v for k, v in (("reprojection_error", p["pnp_reprojection_error"]),
                                 ("iterations", p["pnp_iterations"]),
                                 ("confidence", p["pnp_confidence"])) if v}
        if p["pnp_guided"] != "model":
            pnp["guided"] = p["pnp_guided"] == "on"
        device = p["device"]
        if device.startswith("cuda"):
            import torch
            if not torch.cuda.is_available():
                raise InvalidParameterValueException("device", device, "CUDA is not available")
        if p["preset"]:
            reg = Registrar.from_config(make_config(p["preset"], p["variant"]), device=device)
        else:
            path = p["checkpoint"] or None
            if path is not None and not Path(path).is_file():
                raise InvalidParameterValueException("checkpoint", path, "file does not exist")
            try:
                reg = Registrar.from_checkpoint(path, device=device)
            except ValueError as exc:     # unreadable, malformed or not this model's file
                raise InvalidParameterValueException("checkpoint", path or "(shipped)",
                                                     str(exc)) from None
        # The Registrar reads cfg.pnp on every call, so overriding it here is enough.
        reg.cfg = dataclasses.replace(reg.cfg, pnp=dataclasses.replace(reg.cfg.pnp, **pnp))
        if reg.metadata.get("weights") == "random":
            self.get_logger().warn("model has RANDOM weights (preset given or no shipped "
                                   "checkpoint): registrations are meaningless")
        else:
            self.get_logger().info(f"model: {reg.metadata.get('checkpoint', '?')}")
        return reg

    # ------------------------------------------------------------------ diagnostics
    def _status(self, level, message: str, extra: dict | None = None) -> DiagnosticStatus:
        values = {"mode": self.p["mode"], "event": message}
        values.update(extra or {})
        values.update({f"rate_{k}_hz": f"{m.rate():.2f}" for k, m in self.rates.items()})
        values.update({f"dropped.{k}": str(v) for k, v in self.sync.drop_counts().items()})
        values["dropped.busy"] = str(self.slot.busy_drops)
        values["sync_pending"] = str(self.sync.pending())
        if self.map_mode:
            values["tracking_state"] = self.tracker.state.value
            values["consecutive_rejections"] = str(self.tracker.consecutive_rejections)
        with self._lock:
            values.update({f"bad_input.{k}": str(v) for k, v in sorted(self.bad_inputs.items())})
            values.update({k: str(v) for k, v in self.counts.items()})
        return DiagnosticStatus(level=level, name="a2si: register_node", message=message,
                                hardware_id=self.get_fully_qualified_name(),
                                values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])

    def _publish_status(self, status: DiagnosticStatus) -> None:
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(arr)

    def _bad_input(self, kind: str, level, reason: str, stamp_ns: int | None = None) -> None:
        """A message that cannot be used: counted, reported at once, never raised."""
        with self._lock:
            self.bad_inputs[kind] = self.bad_inputs.get(kind, 0) + 1
        extra = {"reason": reason, "input": kind}
        if stamp_ns is not None:
            extra["image_stamp"] = str(stamp_ns)
        self._publish_status(self._status(level, f"{kind}: {reason}", extra))
        self._log_event(level, kind, reason)

    def _log_event(self, level, kind: str, message: str) -> None:
        """A terminal line for a problem, at most one per ``log_throttle`` seconds for each
        kind of it, so a pip install without ``ros2 topic echo /diagnostics`` still says what
        goes wrong without flooding. The kind is ``kind`` plus the message with its numbers
        and its parenthesised details blanked ("9 inliers < min_inliers 15" and "12 inliers
        < ..." are one reason); the next line says how many were held back."""
        key = kind + ": " + re.sub(r"\d+(\.\d+)?", "#", message.split(" (", 1)[0])
        now = time.monotonic()
        with self._lock:
            if len(self._log_last) > 1000:   # endless distinct frame names: forget, stay bounded
                self._log_last.clear()
            last, held = self._log_last.get(key, (None, 0))
            if last is not None and now - last < self.p["log_throttle"]:
                self._log_last[key] = (last, held + 1)
                return
            self._log_last[key] = (now, 0)
        more = f" [+{held} more like it in the last {now - last:.0f} s]" if held else ""
        # two call sites: rclpy refuses one site that logs at two severities
        if level == DiagnosticStatus.ERROR:
            self.get_logger().error(f"{kind}: {message}{more}")
        else:
            self.get_logger().warn(f"{kind}: {message}{more}")

    def _status_log(self) -> None:
        """One INFO line per ``status_log_period``: rates, outcomes and drops at a glance."""
        with self._lock:
            counts, bad = dict(self.counts), sum(self.bad_inputs.values())
        unmatched = sum(v for k, v in self.sync.drop_counts().items() if k.endswith("unmatched"))
        rates = ", ".join(f"{k} {m.rate():.1f}" for k, m in self.rates.items())
        self.get_logger().info(
            f"status: rates (Hz) {rates}; registered {counts['registered']}, rejected "
            f"{counts['rejected']}, not registered {counts['not_registered']}, bad inputs {bad}, "
            f"errors {counts['errors']}; dropped busy {self.slot.busy_drops}, unmatched "
            f"{unmatched}; last: {self.last['message']}")

    def _periodic_diagnostics(self) -> None:
        last = self.last
        extra = {"reason": last["message"], "inliers": last["inliers"],
                 "inlier_ratio": f"{last['inlier_ratio']:.3f}",
                 "inference_ms": f"{last['inference_ms']:.1f}",
                 "latency_ms": f"{last['latency_ms']:.1f}",
                 "map_points": 0 if self.map_points is None else len(self.map_points),
                 "has_prior": (self.prior is not None
                               or self.tracker.state is TrackingState.TRACKING)}
        self._publish_status(self._status(last["level"], last["message"], extra))

    # ------------------------------------------------------------------ subscriptions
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
            self.accepted = None          # poses before the jump say nothing about the next
            # nor does the motion model built from them: search again (an external prior
            # still pending seeds the tracker instead)
            self.relocalize_requested = self.map_mode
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
        self.slot.put(Frame(image_ns, header.stamp, img, img_frame, *info, cloud, cloud_frame,
                            colors))
        self.wake.trigger()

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
        # Stray far points would size the global search grid and the crops around them.
        far = localization.far_outliers(pts)
        if far.any():
            pts = pts[~far]
            colors = None if colors is None else colors[~far]
        if len(pts) < self.p["min_cloud_points"]:
            self._bad_input("map", DiagnosticStatus.WARN,
                            f"{len(pts)} finite points < min_cloud_points")
            return
        reach = float(np.abs(pts).max())
        if reach > localization.MAX_COORDINATE_M:
            self._bad_input("map", DiagnosticStatus.ERROR,
                            f"map coordinates reach {reach:.3g} m, beyond "
                            f"{localization.MAX_COORDINATE_M:g} m from its origin, where float32 "
                            "points are coarser than the model's voxels; publish it in a local "
                            "frame")
            return
        if not self._frame_ok("map", msg.header.frame_id, self.p["frame_id"]):
            return
        # The same map published again (a latched map re-sent, a renewed subscription) keeps
        # its index and search crops; a new one is indexed once, here, not per frame.
        t0 = time.monotonic()
        key = localization.map_content_hash(pts)
        index = self.map_index
        same = index is not None and index.key == key
        if not same:
            try:
                index = localization.MapIndex(pts, key=key)
            except ValueError as exc:
                self._bad_input("map", DiagnosticStatus.ERROR, f"cannot index the map: {exc}")
                return
        with self._lock:
            self.map_points, self.map_frame = pts, msg.header.frame_id
            self.map_colors = colors
            self.map_index = index
            if not same:
                self.map_crops = None
            self.accepted = None
        dropped = f", {int(far.sum())} far outlier point(s) dropped" if far.any() else ""
        indexed = ("same content as the current map, index kept" if same else
                   f"indexed in {index.num_cells} cells in {time.monotonic() - t0:.2f} s")
        self.get_logger().info(f"map received: {len(pts)} points in '{msg.header.frame_id}'"
                               f"{dropped}; {indexed}")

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
        T_base_from_camera = frames.base_from_camera(self.p["base_from_camera_xyz_rpy"],
                                                     self.p["camera_height"])
        T_cam_from_map = frames.camera_prior_from_base_pose(T_map_from_base, T_base_from_camera)
        self._on_prior(msg, invert_transform(T_cam_from_map), uncertainty)

    def _on_prior(self, msg, T_map_from_cam: np.ndarray | None = None,
                  uncertainty: frames.PlanarUncertainty | None = None) -> None:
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
        expected = self.p["frame_id"] or self.map_frame
        if not self._frame_ok("prior", msg.header.frame_id, expected):
            return
        if self.p["pose_convention"] == "body" and T_map_from_cam is None:
            T_map_from_pose = T_map_from_pose @ invert_transform(T_OPTICAL_FROM_BODY)
        with self._lock:
            self.prior = invert_transform(T_map_from_pose)   # seeds the tracker at the next image
            self.prior_uncertainty = uncertainty
            self.accepted = None  # an external prior is a re-initialisation, not a jump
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
            with self._lock:
                self.relocalize_requested = True
                self.prior = None       # the request overrides a prior not yet applied
                self.prior_uncertainty = None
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

    # ------------------------------------------------------------------ inference
    def _infer(self) -> None:
        # imported with the model in _build_registrar, not with this module (torch is heavy)
        from a2si_core.registrar import InputError
        frame = self.slot.take()
        if frame is None:
            return
        try:
            self._process(frame)
        except InputError as exc:     # the pair's data, named by the Registrar: not a fault here
            self._track_rejection()   # a prior that keeps failing must still end in LOST
            self._bad_input("pair", DiagnosticStatus.ERROR, f"refused by the registrar: {exc}",
                            frame.stamp_ns)
        except Exception as exc:  # the node must outlive any single bad frame
            self._track_rejection()
            self.counts["errors"] += 1
            self.get_logger().error(f"registration failed: {exc}\n{traceback.format_exc()}")
            self._outcome(frame, DiagnosticStatus.ERROR, f"internal error: {exc}")

    def _outcome(self, frame: Frame, level, message: str, res=None, t_infer=0.0) -> None:
        latency = (self.get_clock().now().nanoseconds - frame.stamp_ns) * 1e-6
        self.last = {"level": level, "message": message,
                     "inliers": getattr(res, "num_inliers", 0),
                     "inlier_ratio": float(getattr(res, "inlier_ratio", 0.0)),
                     "inference_ms": t_infer * 1e3, "latency_ms": latency}
        extra = {"reason": message, "image_stamp": str(frame.stamp_ns),
                 "inliers": self.last["inliers"], "inlier_ratio": f"{self.last['inlier_ratio']:.3f}",
                 "inference_ms": f"{t_infer * 1e3:.1f}", "latency_ms": f"{latency:.1f}"}
        if res is not None:
            extra.update({f"stage_ms.{k}": f"{v:.1f}" for k, v in res.timings_ms.items()})
        self._publish_status(self._status(level, message, extra))
        if level == DiagnosticStatus.WARN:    # internal errors are logged with their traceback
            self._log_event(level, "registration", message)

    def _prepare(self, frame: Frame) -> np.ndarray | None:
        """Checks that need the pair (sizes, frames, age) and undistorts; None = rejected."""
        h, w = frame.image.shape[:2]
        if frame.info_size != (0, 0) and frame.info_size != (w, h):
            self._bad_input("camera_info", DiagnosticStatus.WARN,
                            f"mismatched size: CameraInfo {frame.info_size[0]}x"
                            f"{frame.info_size[1]} vs image {w}x{h}", frame.stamp_ns)
            return None
        if frame.image_frame and frame.info_frame and frame.image_frame != frame.info_frame:
            self._bad_input("camera_info", DiagnosticStatus.WARN,
                            f"mismatched frame_id: image '{frame.image_frame}' vs CameraInfo "
                            f"'{frame.info_frame}'", frame.stamp_ns)
            return None
        max_age = self.p["max_image_age"]
        age = (self.get_clock().now().nanoseconds - frame.stamp_ns) * 1e-9
        if max_age > 0 and age > max_age:
            self._bad_input("image", DiagnosticStatus.WARN,
                            f"stale before inference: {age:.2f} s old", frame.stamp_ns)
            return None
        try:
            return self.undistort(to_model_image(frame.image), frame.K, frame.D,
                                  frame.distortion_model)
        except ConversionError as exc:
            self._bad_input("camera_info", DiagnosticStatus.ERROR, str(exc), frame.stamp_ns)
            return None

    def _track_rejection(self) -> None:
        """Map mode: this image got no accepted pose; ``max_rejections`` in a row -> LOST."""
        if self.map_mode:
            self.tracker.on_rejected()

    def _process(self, frame: Frame) -> None:
        image = self._prepare(frame)
        if image is None:
            return
        t0 = time.monotonic()
        if self.map_mode:
            res, cloud_frame, note = self._register_map(frame, image)
            if res is None:
                self.counts["not_registered"] += 1
                self._track_rejection()
                self._outcome(frame, DiagnosticStatus.WARN, note, None, time.monotonic() - t0)
                return
        else:
            res = self.registrar.register(image, frame.K, frame.cloud, frame.cloud_colors)
            cloud_frame, note = frame.cloud_frame, ""
        t_infer = time.monotonic() - t0
        if not res.registered:
            self.counts["not_registered"] += 1
            self._track_rejection()
            self._outcome(frame, DiagnosticStatus.WARN, f"not registered: {res.reason}{note}",
                          res, t_infer)
            return
        reject = self._rejection(frame, res, cloud_frame)
        if reject:
            self.counts["rejected"] += 1
            self._track_rejection()
            self._outcome(frame, DiagnosticStatus.WARN, f"rejected: {reject}{note}", res,
                          t_infer)
            return
        self._publish_pose(frame, image, res, cloud_frame)
        with self._lock:
            self.accepted = (frame.stamp_ns, res.T_cam_from_cloud, cloud_frame)
        if self.map_mode:
            self.tracker.on_accepted(frame.stamp_ns * 1e-9, res.T_cam_from_cloud)
            self.seed_uncertainty = None    # the accepted pose, not the seed, is the prior now
        self.counts["registered"] += 1
        self.rates["pose"].tick()
        self._outcome(frame, DiagnosticStatus.OK,
                      f"registered with {res.num_inliers} inliers{note}", res, t_infer)

    def _register_map(self, frame: Frame, image: np.ndarray):
        """Register against the crop at the tracker's prediction, or search the map globally
        (no trusted pose: the first image, LOST after ``max_rejections``, ``~/relocalize``)."""
        with self._lock:
            pts, map_frame, index = self.map_points, self.map_frame, self.map_index
            colors = self.map_colors
            if pts is None:
                return None, "", f"no map received on '{self.p['map_topic']}' yet"
            external, self.prior = self.prior, None
            uncertainty, self.prior_uncertainty = self.prior_uncertainty, None
            relocalize, self.relocalize_requested = self.relocalize_requested, False
        p, tracker, stamp_s = self.p, self.tracker, frame.stamp_ns * 1e-9
        if relocalize:
            tracker.relocalize()
        if external is not None:
            tracker.seed(stamp_s, external)
            self.seed_uncertainty = uncertainty
        prior = tracker.prior(stamp_s)
        if prior is None:
            self.seed_uncertainty = None    # LOST or searching: the seed no longer applies
        if prior is not None:
            source = "topic" if external is not None else "motion model"
            margin = p["crop_margin"]
            if self.seed_uncertainty is not None:
                margin = frames.prior_crop_margin(
                    self.seed_uncertainty,
                    frames.base_from_camera(p["base_from_camera_xyz_rpy"], p["camera_height"]),
                    float(frame.K[0, 0]), image.shape[1],
                    0.5 * (p["crop_depth_min"] + p["crop_depth_max"]), margin)
            idx = index.crop(prior, frame.K, image.shape[:2], p["crop_depth_min"],
                             p["crop_depth_max"], margin)
            n = len(idx)
            if n >= p["min_cloud_points"]:
                seed = prior if p["pnp_seeded_iterations"] > 0 else None
                res = self.registrar.register(image, frame.K, pts[idx],
                                              None if colors is None else colors[idx],
                                              prior=seed)
                widened = "" if margin == p["crop_margin"] else f", margin {margin:.2f}"
                return res, map_frame, (f" (prior from {source}, crop of {n} points{widened}; PnP "
                                        f"{res.pnp_iterations} iterations, {res.pnp_seeding})")
            if not p["global_search"]:
                return None, "", (f"prior frustum crop has {n} points < min_cloud_points "
                                  f"{p['min_cloud_points']}")
            # the prediction sees (almost) none of the map: search now, not after N frames
            tracker.relocalize()
        elif not p["global_search"]:
            return None, "", "no prior pose and global_search is off"
        if tracker.state is TrackingState.LOST:
            tracker.begin_search()
        with self._lock:
            self.accepted = None   # a relocalization is a re-initialisation, not a jump
        if self.map_crops is None:
            try:
                self.map_crops = localization.grid_crops(pts, p["global_crop_size"],
                                                         p["global_stride"],
                                                         p["min_cloud_points"],
                                                         p["global_max_crops"])
            except ValueError as exc:   # a map too large for the grid the parameters ask
                return None, "", f"global search impossible: {exc}"
        # global_search hands the callback points[crop]; given the identity index array as
        # the points, it hands over the crop's indices, which select the colours as well.
        out = localization.global_search(
            lambda idx: self.registrar.register(image, frame.K, pts[idx],
                                                None if colors is None else colors[idx]),
            self.map_crops, np.arange(len(pts)), time.monotonic)
        self.get_logger().info(f"global search: {out.num_tried} crops in {out.seconds:.1f} s")
        if out.result is None:
            return None, "", f"global search: none of {out.num_tried} map crops registered"
        return out.result, map_frame, (f" (global search, best of {out.num_tried} crops, "
                                       f"{out.seconds:.1f} s)")

    def _rejection(self, frame: Frame, res, cloud_frame: str) -> str:
        p = self.p
        if res.num_inliers < p["min_inliers"]:
            return f"{res.num_inliers} inliers < min_inliers {p['min_inliers']}"
        if res.inlier_ratio < p["min_inlier_ratio"]:
            return f"inlier ratio {res.inlier_ratio:.3f} < min_inlier_ratio {p['min_inlier_ratio']}"
        with self._lock:
            ref = self.accepted
        if ref is None or ref[2] != cloud_frame:
            return ""
        if (frame.stamp_ns - ref[0]) * 1e-9 > p["jump_timeout"]:
            return ""
        dt, dr = localization.pose_jump(ref[1], res.T_cam_from_cloud)
        if p["max_translation_jump"] > 0 and dt > p["max_translation_jump"]:
            return f"implausible jump of {dt:.2f} m > max_translation_jump {p['max_translation_jump']}"
        if p["max_rotation_jump"] > 0 and dr > p["max_rotation_jump"]:
            return f"implausible turn of {dr:.1f} deg > max_rotation_jump {p['max_rotation_jump']}"
        return ""

    def _publish_pose(self, frame: Frame, image: np.ndarray, res, cloud_frame: str) -> None:
        frame_id = self.p["frame_id"] or cloud_frame
        T_cloud_from_cam = invert_transform(res.T_cam_from_cloud)
        if self.p["pose_convention"] == "body":
            T_cloud_from_cam = T_cloud_from_cam @ T_OPTICAL_FROM_BODY
        inl = np.asarray(res.inliers, bool)
        try:
            cov = localization.pnp_pose_covariance(res.T_cam_from_cloud, frame.K,
                                                   res.pixels[inl], res.points[inl],
                                                   self.p["covariance_min_pixel_sigma"])
        except ValueError:
            cov = np.eye(6) * 1e6  # too few inliers to say anything: "unknown"
        self.pub_pose.publish(make_pose_stamped(T_cloud_from_cam, frame_id, frame.header_stamp))
        self.pub_cov.publish(make_pose_with_covariance(T_cloud_from_cam, cov, frame_id,
                                                       frame.header_stamp))
        if self.p["publish_match_image"]:
            self.pub_match.publish(self._match_image(frame, image, res))

    @staticmethod
    def _match_image(frame: Frame, image: np.ndarray, res) -> Image:
        """The processed image with every correspondence: inliers green, outliers red."""
        vis = image if image.ndim == 3 else cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
        vis = vis.copy()
        for (u, v), ok in zip(np.asarray(res.pixels), np.asarray(res.inliers, bool)):
            cv2.circle(vis, (int(round(u)), int(round(v))), 2,
                       (0, 255, 0) if ok else (255, 0, 0), -1)
        return numpy_to_image(vis, "rgb8", frame.header_stamp, frame.image_frame)


def main(args=None) -> int:
    # A crash in native code (DDS, torch) then leaves the Python stacks of every thread in the
    # log instead of a bare exit status.
    faulthandler.enable()
    rclpy.init(args=args)
    node = None
    try:
        try:
            node = RegisterNode()
        except (ParameterException, InvalidParameterValueException, ValueError) as exc:
            print(f"register_node: invalid parameters: {exc}", file=sys.stderr)
            return 2
        except (Exception, KeyboardInterrupt) as exc:
            # Ctrl-C while the model loads shuts the context down under the constructor: a
            # stop request, not a crash to show as a traceback.
            if isinstance(exc, KeyboardInterrupt) or not rclpy.ok():
                print("register_node: interrupted during start-up", file=sys.stderr)
                return 0
            raise
        executor = MultiThreadedExecutor(num_threads=EXECUTOR_THREADS)
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except Exception:
            # A shutdown request racing the executor's wait surfaces as an RCLError ("the
            # given context is not valid") instead of ExternalShutdownException: still a stop.
            if rclpy.ok():
                raise
        finally:
            executor.shutdown()
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
