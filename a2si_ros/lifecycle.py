"""register_node's lifecycle (rclpy.lifecycle, nav2's conventions): what exists in each state.

``LifecycleMixin`` is one part of ``RegisterNode`` (a2si_ros.register_node):

- unconfigured: parameters only (validated when the node is constructed);
- ``configure``: the model is loaded, the node's state, publishers, the latched map
  subscription (its index is built as soon as the map arrives, before activation), the TF
  listeners and the diagnostics timers are created; a bad model or device is a FAILURE and
  the node stays unconfigured;
- ``activate``: the camera, cloud and prior subscriptions and ``~/relocalize``;
- ``deactivate``: those are destroyed, pending input dropped (model and map stay);
- ``cleanup`` / ``shutdown``: everything ``configure`` made is released.

A nav2 ``lifecycle_manager`` drives it with ``autostart: false`` on the node (plain use:
``autostart: true``, the node configures and activates itself).
"""
from __future__ import annotations

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from rclpy.lifecycle import LifecycleState, TransitionCallbackReturn
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy,
                       qos_profile_sensor_data)
from rclpy.service import Service
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_srvs.srv import Trigger

from a2si_core.localizer import Localizer
from a2si_ros.conversions import Undistorter
from a2si_ros.inference_worker import InferenceWorker
from a2si_ros.sync import ApproximateSync, DroppedFrames, LatestSlot, RateMeter

# How often the image waiting in the slot is checked against ``max_busy_wait`` (s): its
# answer then comes at most this much later than max_busy_wait.
BUSY_WAIT_CHECK_S = 0.02


class _NoWorker:
    """``inference_thread=False``: nothing runs inference by itself; whoever built the node
    calls ``_infer`` (tests step the node this way)."""

    def trigger(self) -> None:
        pass

    def stop(self, timeout_s: float = 0.0) -> None:
        pass


class LifecycleMixin:
    """The transition callbacks of ``RegisterNode``."""

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Load the model; create the state, the publishers, the map and TF listeners and the
        diagnostics timers. A bad model or device is a FAILURE (back to unconfigured)."""
        try:
            self._configure()
        except BaseException as exc:    # noqa: BLE001 - reported, and raised by autostart
            self._configure_error = exc
            if not isinstance(exc, Exception):
                raise                   # Ctrl-C while the model loads: a stop, not a failure
            self.get_logger().error(f"configure failed: {exc}")
            self._release()
            return TransitionCallbackReturn.FAILURE
        self.lifecycle_state = "inactive"
        return TransitionCallbackReturn.SUCCESS

    def _configure(self) -> None:
        p, g = self.p, self._guarded
        self.get_logger().info("loading the model")
        self.registrar = self._build_registrar()
        streams = ["image"] + (["camera_info"] if p["sync_camera_info"] else [])
        if not self.map_mode:
            streams.append("cloud")
        self.sync = ApproximateSync(streams, p["sync_slop"], p["sync_queue_size"])
        self.slot = LatestSlot()
        # map mode: the images the slot dropped, for the flow to follow after a slow
        # registration (Localizer.catch_up)
        self.dropped_frames = DroppedFrames(p["catch_up_images"] if self.map_mode else 0)
        self.undistort = Undistorter()
        self.rates = {k: RateMeter() for k in ("image", "camera_info", "cloud", "pose")}
        self.bad_inputs: dict[str, int] = {}
        self.counts = {"registered": 0, "rejected": 0, "not_registered": 0, "errors": 0,
                       "stream_restarts": 0, "caught_up": 0}
        self.last = {"level": DiagnosticStatus.OK, "message": "waiting for input",
                     "inliers": 0, "inlier_ratio": 0.0, "inference_ms": 0.0, "latency_ms": 0.0}
        # newest accepted stamp per synchronised stream: the out-of-order reference
        self.last_received = {stream: -1 for stream in streams}
        self.latest_info: tuple | None = None
        self.camera_frame = ""     # the latest image's frame_id
        # map, prior, tracker and acceptance gate: the ROS-free per-image policy
        self.localizer = Localizer(self.registrar, p, self.map_mode, log=self.get_logger().info,
                                   background_checks=True)
        # log key -> (monotonic time of its last line, lines suppressed since): see _log_event
        self._log_last: dict[str, tuple[float, int]] = {}
        # inference runs on its own thread, outside the executor (a2si_ros.inference_worker)
        self.wake = InferenceWorker(self._infer) if self._inference_thread else _NoWorker()
        self.pub_pose = self.create_publisher(PoseStamped, p["pose_topic"], 10)
        self.pub_cov = self.create_publisher(PoseWithCovarianceStamped, p["pose_cov_topic"], 10)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self.pub_match = self.create_publisher(Image, p["match_image_topic"], 1)
        # kind -> (subscription, how to create it again); see _sized_subscription
        self._sized: dict[str, tuple[object, tuple]] = {}
        if self.map_mode:
            latched = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                                 reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self._load_map_paint_file()
            if p["map_file"]:
                self._load_map_file()
            else:
                self._sized_subscription("map", PointCloud2, p["map_topic"], self._on_map,
                                         latched, "max_cloud_points")
        self._setup_tf()
        self.busy = False          # inference is processing a set (the slot's waiting one waits)
        self._timers = [self.create_timer(p["diagnostics_period"],
                                          g("diagnostics", self._periodic_diagnostics))]
        self._busy_timer = None
        self._watch_busy_wait()
        if p["status_log_period"] > 0:
            self._timers.append(self.create_timer(p["status_log_period"],
                                                  g("status_log", self._status_log)))
        self._setup_painted_map()
        self._active: list = []    # what activate creates and deactivate destroys

    def _watch_busy_wait(self) -> None:
        """The timer of ``max_busy_wait`` (``_answer_waiting``), made the first time the
        parameter is > 0 (at configure or later); off, no timer runs."""
        if self._busy_timer is None and self.p["max_busy_wait"] > 0:
            self._busy_timer = self.create_timer(BUSY_WAIT_CHECK_S,
                                                 self._guarded("busy_wait", self._answer_waiting))
            self._timers.append(self._busy_timer)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Subscribe to the camera, the clouds and the priors; offer ~/relocalize."""
        p, g = self.p, self._guarded
        if p["image_transport"] == "compressed":
            # image_transport's naming; its size limit is read from the jpeg/png header
            self._active.append(self.create_subscription(
                CompressedImage, p["image_topic"] + "/compressed",
                g("image", self._on_compressed_image), qos_profile_sensor_data))
        else:
            self._sized_subscription("image", Image, p["image_topic"], self._on_image,
                                     qos_profile_sensor_data, "max_image_pixels")
        self._active.append(self.create_subscription(
            CameraInfo, p["camera_info_topic"], g("camera_info", self._on_info),
            qos_profile_sensor_data))
        if self.map_mode:
            self._active += [
                self.create_subscription(PoseStamped, p["prior_pose_topic"],
                                         g("prior", self._on_prior), 10),
                self.create_subscription(PoseWithCovarianceStamped, p["initialpose_topic"],
                                         g("prior", self._on_initialpose), 10)]
        else:
            self._sized_subscription("cloud", PointCloud2, p["cloud_topic"], self._on_cloud,
                                     qos_profile_sensor_data, "max_cloud_points")
        self._active.append(self.create_service(Trigger, "~/relocalize", self._on_relocalize))
        self.lifecycle_state = "active"
        self.get_logger().info(f"register_node ready in {p['mode']} mode on {p['device']}")
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Unsubscribe from the inputs (the map and the model stay); pending sets are dropped."""
        self._deactivate()
        return TransitionCallbackReturn.SUCCESS

    def _deactivate(self) -> None:
        for kind in ("image", "cloud"):
            if kind in self._sized:
                self.destroy_subscription(self._sized.pop(kind)[0])
        for entity in self._active:
            if isinstance(entity, Service):
                self.destroy_service(entity)
            else:
                self.destroy_subscription(entity)
        self._active = []
        self.sync.reset()
        self.slot.take()
        self.dropped_frames.drain()
        self.lifecycle_state = "inactive"

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Drop the model, the map and everything configure created."""
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """From any primary state: deactivate and clean up what is there."""
        if self.lifecycle_state == "active":
            self._deactivate()
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """A transition raised: release everything, back to unconfigured."""
        self.get_logger().error(f"lifecycle error from {state.label}: cleaning up")
        self._release()
        return TransitionCallbackReturn.SUCCESS

    def destroy_node(self):
        """Stop the inference thread before the node goes (whoever destroys it: the
        executable, a test, a container)."""
        self._stop_inference()
        self._last_painted_map()
        return super().destroy_node()

    def _last_painted_map(self) -> None:
        """What was painted since the timer's last publication, before the publisher goes
        (the node's end, a cleanup): written to painted_map_file, and published if it can."""
        if getattr(self, "pub_painted", None) is None or self.localizer is None:
            return
        try:
            self.publish_painted_map(publish=self.context.ok())
        except Exception as exc:    # noqa: BLE001 - reported; the node is going either way
            self.get_logger().error(f"the painted map's last publication failed: {exc}")

    def _stop_inference(self) -> None:
        """A running inference finishes (the thread is joined), then no other starts; a view
        index being built stops."""
        if getattr(self, "wake", None) is not None:
            self.wake.stop()
            self.wake = None
        if getattr(self, "localizer", None) is not None:
            self.localizer.close()     # a view index being built stops too

    def _release(self) -> None:
        """Destroy what configure made (whatever part of it exists), inference first: it
        publishes on what follows."""
        self._stop_inference()
        self._last_painted_map()
        for sub, _ in getattr(self, "_sized", {}).values():
            self.destroy_subscription(sub)
        self._sized = {}
        for sub in getattr(self, "_tf_subs", []):
            self.destroy_subscription(sub)
        self._tf_subs = []
        for timer in getattr(self, "_timers", []):
            self.destroy_timer(timer)
        self._timers, self._busy_timer = [], None
        for name in ("pub_pose", "pub_cov", "pub_diag", "pub_match", "pub_tf", "pub_painted"):
            if getattr(self, name, None) is not None:
                self.destroy_publisher(getattr(self, name))
                setattr(self, name, None)
        self.registrar = self.localizer = None
        self.lifecycle_state = "unconfigured"
