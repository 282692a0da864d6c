"""register_node's TF side (REP-105): listen to /tf and /tf_static, broadcast the localization.

tf2_ros is not on PyPI; tf2_msgs (the message) is built by ./run setup, or comes with a full
ROS install. ``TfMixin`` keeps the latest transform of every frame in a
``a2si_core.tf_tree.TransformTree`` fed by TFMessage subscriptions, reads the camera
extrinsic (base_frame -> the image's frame) from it, and broadcasts ``map -> odom`` (given
odom -> base_link on /tf) or ``map -> base_link``. A transform it needs and does not have
is a throttled WARN and a ``tf`` diagnostic value, never an exception. Without tf2_msgs the
node runs as before, on the extrinsic parameters, and says so.
"""
from __future__ import annotations

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from geometry_msgs.msg import TransformStamped
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from scipy.spatial.transform import Rotation

from a2si_core import base_pose
from a2si_core.node_params import base_from_camera
from a2si_core.tf_tree import TransformMissing, TransformTree
from a2si_ros.conversions import ConversionError, ns_to_stamp, stamp_to_ns

try:
    from tf2_msgs.msg import TFMessage
except ImportError:      # a pip install where ./run setup did not build it
    TFMessage = None

# tf2_ros's QoS: listeners keep 100, the static topic is latched (transient local).
TF_QOS = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST,
                    reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
TF_STATIC_QOS = QoSProfile(depth=100, history=HistoryPolicy.KEEP_LAST,
                           reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL)


def transform_to_matrix(msg: TransformStamped) -> np.ndarray:
    """geometry_msgs/TransformStamped -> 4x4 T_parent_from_child; ConversionError when it
    is not finite or its quaternion is not a unit one."""
    t, q = msg.transform.translation, msg.transform.rotation
    t = np.array([t.x, t.y, t.z], np.float64)
    q = np.array([q.x, q.y, q.z, q.w], np.float64)
    norm = float(np.linalg.norm(q))
    if not (np.isfinite(t).all() and np.isfinite(q).all()) or abs(norm - 1.0) > 0.01:
        raise ConversionError(f"transform '{msg.header.frame_id}' -> '{msg.child_frame_id}' "
                              f"is not finite with a unit quaternion")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q / norm).as_matrix()
    T[:3, 3] = t
    return T


def matrix_to_transform(T: np.ndarray, parent: str, child: str, stamp) -> TransformStamped:
    """4x4 T_parent_from_child -> geometry_msgs/TransformStamped."""
    msg = TransformStamped()
    msg.header.frame_id, msg.header.stamp, msg.child_frame_id = parent, stamp, child
    x, y, z, w = Rotation.from_matrix(np.asarray(T)[:3, :3]).as_quat()
    if w < 0:                 # one canonical sign, as the pose messages have
        x, y, z, w = -x, -y, -z, -w
    r, t = msg.transform.rotation, msg.transform.translation
    r.x, r.y, r.z, r.w = float(x), float(y), float(z), float(w)
    t.x, t.y, t.z = (float(v) for v in np.asarray(T)[:3, 3])
    return msg


class TfMixin:
    """TF for ``RegisterNode``: ``_setup_tf`` (listeners, broadcaster), ``_extrinsic``,
    ``_base_pose`` and ``_broadcast``."""

    def _setup_tf(self) -> None:
        """The tree, the /tf and /tf_static listeners and the /tf broadcaster, as needed."""
        p = self.p
        self.tf_tree = TransformTree()
        self.tf_problem = ""           # the last missing transform ("" = none): diagnostics
        self.pub_tf = None
        self._tf_subs = []
        wanted = p["publish_tf"] or p["camera_extrinsic"] != "parameter"
        if TFMessage is None:
            if wanted:
                self.tf_problem = "tf2_msgs is not installed: no TF (./run setup builds it)"
                self.get_logger().warn(self.tf_problem)
            return
        if wanted:
            g = self._guarded
            self._tf_subs = [
                self.create_subscription(TFMessage, "/tf", g("tf", lambda m: self._on_tf(m, False)),
                                         TF_QOS),
                self.create_subscription(TFMessage, "/tf_static",
                                         g("tf", lambda m: self._on_tf(m, True)), TF_STATIC_QOS)]
        if p["publish_tf"]:
            self.pub_tf = self.create_publisher(TFMessage, "/tf", TF_QOS)

    def _on_tf(self, msg, static: bool) -> None:
        for tr in msg.transforms:
            try:
                self.tf_tree.set(tr.header.frame_id, tr.child_frame_id, transform_to_matrix(tr),
                                 stamp_to_ns(tr.header.stamp), static)
            except (ConversionError, ValueError) as exc:
                self._bad_input("tf", DiagnosticStatus.WARN, str(exc))

    def _tf_missing(self, what: str, exc: Exception) -> None:
        self.tf_problem = f"{what}: {exc}"
        with self._lock:
            self.counts["tf_missing"] = self.counts.get("tf_missing", 0) + 1
        self._log_event(DiagnosticStatus.WARN, "tf", self.tf_problem)

    def _extrinsic(self, camera_frame: str) -> tuple[np.ndarray | None, str]:
        """(T_base_from_camera, where it came from: 'tf' / 'parameter'), or (None, why) when
        ``camera_extrinsic: tf`` and the tree does not have it."""
        p = self.p
        if p["camera_extrinsic"] != "parameter" and camera_frame:
            try:
                return self.tf_tree.lookup(p["base_frame"], camera_frame)[0], "tf"
            except TransformMissing as exc:
                if p["camera_extrinsic"] == "tf":
                    return None, str(exc)
        elif p["camera_extrinsic"] == "tf":
            return None, "the image has no frame_id to look the extrinsic up by"
        return base_from_camera(p), \
            "parameter"

    def _camera_from_cloud(self, camera_frame: str, cloud_frame: str, stamp_ns: int
                           ) -> np.ndarray | None:
        """Fragment mode: T_camera_from_cloud when TF links the cloud's frame to the image's
        (a sensor on the robot through the URDF, or a local map in odom through odometry, no
        dynamic link older than ``max_tf_age``), else None. The registrar then works in the
        camera's frame, the frame of every training cloud: a z-up sensor or odom frame is far
        from anything the model saw."""
        return self.tf_tree.camera_from_cloud(camera_frame, cloud_frame, stamp_ns,
                                              int(self.p["max_tf_age"] * 1e9))

    def _base_pose(self, T_frame_from_cam: np.ndarray, cov: np.ndarray, camera_frame: str):
        """(T_frame_from_base, its covariance), or None (with a diagnostic) without extrinsic."""
        T_base_from_cam, source = self._extrinsic(camera_frame)
        if T_base_from_cam is None:
            self._tf_missing(f"no camera extrinsic {self.p['base_frame']} -> '{camera_frame}'",
                             source)
            return None
        return base_pose.base_pose(T_frame_from_cam, cov, T_base_from_cam)

    def _broadcast(self, T_frame_from_base: np.ndarray, pose_frame: str, stamp_ns: int) -> bool:
        """Broadcast map -> odom (or map -> base) for the base at ``T_frame_from_base`` in
        ``pose_frame`` at ``stamp_ns``; False (with a diagnostic) when a transform is missing."""
        p = self.p
        try:
            T_map_from_frame = self.tf_tree.lookup(p["map_frame"], pose_frame)[0]
            T_map_from_base = T_map_from_frame @ T_frame_from_base
            child, T = p["base_frame"], T_map_from_base
            if p["odom_frame"]:
                T_odom_from_base, _ = self.tf_tree.lookup(
                    p["odom_frame"], p["base_frame"], stamp_ns, int(p["max_tf_age"] * 1e9))
                child, T = p["odom_frame"], base_pose.map_from_odom(T_map_from_base,
                                                                    T_odom_from_base)
        except TransformMissing as exc:
            self._tf_missing(f"{p['map_frame']} -> {p['odom_frame'] or p['base_frame']} not "
                             "broadcast", exc)
            return False
        stamp = ns_to_stamp(stamp_ns + int(round(p["transform_tolerance"] * 1e9)))
        self.pub_tf.publish(TFMessage(transforms=[matrix_to_transform(T, p["map_frame"], child,
                                                                       stamp)]))
        self.tf_problem = ""
        return True
