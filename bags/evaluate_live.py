"""Live evaluation of ``a2si-bag-eval --live``: ``register_node`` started as its own process,
the bag replayed into live topics (serialized messages as recorded, ``rate`` x real time, the
node on the /clock the replayer publishes), the node's poses and ``/diagnostics`` recorded,
then everything stopped and each image scored.

A published image the node answered with no pose within the drain time is counted as not
registered if the node reported a failure for it, and as dropped when the node said it dropped
it (a newer image replaced it while the node was busy) or said nothing.

``initial_pose`` (map mode): before the replay, the first image's ground-truth camera pose goes
to the node's ``prior_pose`` topic, what RViz's "2D Pose Estimate" does for a robot whose
start is known, so the run measures tracking instead of the first global search. Moved and
turned (``initial_pose_error``), it goes to ``/initialpose`` as RViz sends it: the base's pose
with RViz's covariance, through the extrinsic parameters (``camera_extrinsic:=parameter``).
"""
from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from a2si_core.geometry import invert_transform
from a2si_ros.environment import ros_environment
from a2si_ros.sync import BUSY_DROPS
from bags.convert import TOPIC_CAMERA_INFO, TOPIC_IMAGE
from bags.evaluate_offline import node_parameters
from bags.live_answers import answered, outcomes, registered_reports, reports
from bags.records import LATE, FrameRecord, frame_record, map_from_cloud
from bags.replay import (ROUGH_POSE_COVARIANCE, BagInfo, Replayer, initial_prior, inspect_bag,
                         read_frames, read_static_transforms)

REPO = Path(__file__).resolve().parents[1]

# What the node publishes (a2si_ros/register_node.py); the evaluator subscribes to these.
NODE_POSE_TOPIC = "/a2si/pose"   # set on the node through its pose_topic parameter
DIAGNOSTICS_TOPIC = "/diagnostics"
NODE_START_TIMEOUT_S = 120.0      # model loading on a busy 2-core machine
DISCOVERY_SETTLE_S = 1.0         # after the node subscribes: let discovery finish both ways
DRAIN_TIMEOUT_S = 20.0            # after the last image: wait this long for late answers
# Every image answered: wait at most this long for the reports of the last poses, which the
# node publishes after the pose (their counters are the summary's node_counts)
REPORT_TIMEOUT_S = 2.0
PRIOR_TOPIC = "/prior_pose"       # the node's prior_pose_topic (default), read as a camera pose
PRIOR_ACK_TIMEOUT_S = 10.0        # for the node to log the prior's receipt
PRIOR_RESEND_S = 0.5              # resent at this period until then (a first send may be lost)


def node_command(info: BagInfo, checkpoint: str | None, pose_topic: str,
                 extra_args: list[str] | None = None) -> list[str]:
    """``register_node`` as its own process, wired to the bag's topics.

    The bag's messages keep their recorded stamps, so the node runs with ``use_sim_time``
    on the /clock the replayer publishes: its stale-image check (``max_image_age``) judges
    them against the bag time and stays on. ``extra_args`` (ROS arguments such as
    ``-p min_inliers:=0``) come last and win.
    """
    exe = shutil.which("register_node", path=str(Path(sys.executable).parent))
    cmd = [exe] if exe else [sys.executable, "-m", "a2si_ros.register_node"]
    params = {"image_topic": TOPIC_IMAGE, "camera_info_topic": TOPIC_CAMERA_INFO,
              "pose_topic": pose_topic, "use_sim_time": "true"}
    if info.clouds == "map":
        params.update(mode="map", map_topic=info.cloud_topic)
    else:
        params.update(mode="fragment", cloud_topic=info.cloud_topic)
    if checkpoint:
        params["checkpoint"] = str(checkpoint)
    cmd += ["--ros-args"]
    for key, value in params.items():
        cmd += ["-p", f"{key}:={value}"]
    return cmd + list(extra_args or [])


class _Recorder:
    """Subscriptions of the evaluator: the node's poses and diagnostics, by stamp."""

    def __init__(self, node, pose_topic: str):
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import QoSProfile
        self.lock = threading.Lock()
        self.poses: dict[int, tuple[float, str, np.ndarray]] = {}   # stamp -> (wall, frame, T)
        self.diagnostics: list[tuple[float, dict]] = []
        self.published: dict[int, float] = {}                      # image stamp -> wall time
        node.create_subscription(PoseStamped, pose_topic, self._on_pose, QoSProfile(depth=100))
        node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._on_diag,
                                 QoSProfile(depth=100))

    def _on_pose(self, msg):
        from a2si_ros.conversions import pose_msg_to_matrix, stamp_to_ns
        now = time.time()
        with self.lock:
            self.poses[stamp_to_ns(msg.header.stamp)] = (now, msg.header.frame_id,
                                                         pose_msg_to_matrix(msg))

    def _on_diag(self, msg):
        now = time.time()
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            values["_name"], values["_message"], values["_level"] = (
                status.name, status.message, int.from_bytes(status.level, "little")
                if isinstance(status.level, bytes) else int(status.level))
            with self.lock:
                self.diagnostics.append((now, values))

    def on_publish(self, topic: str, stamp_ns: int, wall: float):
        """The replayer's callback: the wall time each image went out, by stamp."""
        if topic == TOPIC_IMAGE:
            with self.lock:
                self.published[stamp_ns] = wall


def evaluate_live(bag: str | Path, rate: float = 1.0, checkpoint: str | None = None,
                  out_dir: str | Path | None = None, node_args: list[str] | None = None,
                  pose_topic: str = NODE_POSE_TOPIC, domain_id: int | None = None,
                  progress: bool = True, initial_pose: bool = False,
                  initial_pose_error: tuple[float, float] = (0.0, 0.0)
                  ) -> tuple[list[FrameRecord], dict]:
    """Replay ``bag`` through a ``register_node`` process; returns (records, live extras).
    ``initial_pose``: send the first image's ground-truth pose as the node's prior first (map
    bags only; a ValueError otherwise or without ground truth), moved and turned by
    ``initial_pose_error`` (metres, degrees; then on /initialpose: module docstring)."""
    info = inspect_bag(bag)
    prior = None
    if initial_pose:
        rough = any(initial_pose_error)
        prior = (*initial_prior(bag, info, initial_pose_error), rough)
        if rough:     # the base pose is made with the extrinsic parameters: the node's too
            node_args = [*(node_args or []), "-p", "camera_extrinsic:=parameter"]
    static = read_static_transforms(bag)
    env = ros_environment(domain_id=domain_id)
    # This process joins the same (loopback-only) domain as the node it starts.
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID",
                                           "ROS_LOG_DIR", "FASTRTPS_DEFAULT_PROFILES_FILE")
                       if k in env})
    out_dir = Path(out_dir or tempfile.mkdtemp(prefix="a2si-live-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    log_path = out_dir / "register_node.log"
    recorder, replay_s, node_rc = _replay_through_node(bag, info, env, rate, checkpoint,
                                                       node_args, pose_topic, log_path,
                                                       progress, prior)
    with recorder.lock:
        poses, published = dict(recorder.poses), dict(recorder.published)
        diagnostics = list(recorder.diagnostics)
    records = _score_live(bag, info, static, poses, published, diagnostics)
    last_report = next((v for _, v in reversed(diagnostics) if "registered" in v), {})
    node_counts = {k: int(v) for k, v in last_report.items()
                   if (k in ("registered", "rejected", "not_registered", "errors", "caught_up")
                       or k.startswith("dropped.")) and str(v).isdigit()}
    extras = {"node_counts": node_counts, "replay_s": replay_s, "rate": rate,
              "node_log": str(log_path), "node_exit_code": node_rc,
              "images_published": len(published), "diagnostics_received": len(diagnostics),
              "initial_pose": initial_pose_text(initial_pose, initial_pose_error)}
    return records, extras


def initial_pose_text(initial_pose: bool, error: tuple[float, float]) -> str:
    """The summary's words for the initial pose the run was given."""
    if not initial_pose:
        return "none"
    if not any(error):
        return "ground truth of the first image"
    return (f"ground truth of the first image moved {error[0]:g} m sideways and turned "
            f"{error[1]:g} deg")


def _send_prior(node, prior: tuple[str, np.ndarray, bool], params: dict, proc,
                log_path: Path) -> None:
    """Publish the prior (map frame, T_map_from_cam, rough) until the node's log says it was
    received (a ``RuntimeError`` after ``PRIOR_ACK_TIMEOUT_S`` or if the node exits): on
    ``PRIOR_TOPIC``, or a rough one on the node's ``initialpose_topic`` as RViz sends it,
    the base's pose (through the node's extrinsic parameters) with RViz's covariance."""
    from rclpy.qos import QoSProfile
    from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
    from a2si_core.node_params import base_from_camera
    from a2si_ros.conversions import make_pose_stamped, make_pose_with_covariance, ns_to_stamp
    frame, T_map_from_cam, rough = prior
    if rough:
        T_map_from_base = T_map_from_cam @ invert_transform(base_from_camera(params))
        pub = node.create_publisher(PoseWithCovarianceStamped, params["initialpose_topic"],
                                    QoSProfile(depth=1))
        msg = make_pose_with_covariance(T_map_from_base, ROUGH_POSE_COVARIANCE.reshape(6, 6),
                                        frame, ns_to_stamp(0))
    else:
        pub = node.create_publisher(PoseStamped, PRIOR_TOPIC, QoSProfile(depth=1))
        msg = make_pose_stamped(T_map_from_cam, frame, ns_to_stamp(0))
    topic = pub.topic_name
    deadline = time.monotonic() + PRIOR_ACK_TIMEOUT_S
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            pub.publish(msg)
            time.sleep(PRIOR_RESEND_S)
            if "prior pose received" in log_path.read_text(errors="replace"):
                return
    finally:
        node.destroy_publisher(pub)
    raise RuntimeError(f"register_node did not take the initial pose on {topic} within "
                       f"{PRIOR_ACK_TIMEOUT_S:.0f} s; its log: {log_path}\n{_tail(log_path)}")


def _replay_through_node(bag: str | Path, info: BagInfo, env: dict, rate: float,
                         checkpoint: str | None, node_args: list[str] | None, pose_topic: str,
                         log_path: Path, progress: bool,
                         prior: tuple[str, np.ndarray, bool] | None = None
                         ) -> tuple[_Recorder, float, int | None]:
    """Start the node (its output to ``log_path``), replay the bag into it, drain, stop it:
    (what was recorded, seconds from the first image to the end of the drain, node exit
    code). A node that dies is a ``RuntimeError`` with its log's tail."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    context = rclpy.Context()
    rclpy.init(context=context)
    proc = replayer = None
    executor = spin = None
    try:
        node = rclpy.create_node("a2si_bag_eval", context=context)
        recorder = _Recorder(node, pose_topic)
        replayer = Replayer(node, bag, rate=rate)
        for topic in replayer.skipped:
            print(f"[a2si-bag-eval] {topic} ({info.topics[topic]}) is not replayed: its "
                  "message package is not installed for rclpy")
        # one thread: rclpy's MultiThreadedExecutor holds the GIL in its wait loop, which
        # delayed the replay thread's images by seconds behind the 100 Hz /clock (docs/ros.md)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        spin = threading.Thread(target=executor.spin, daemon=True)
        spin.start()
        # The node runs on sim time: /clock flows (at the bag's first stamp) before it starts,
        # and on through the drain until it is stopped.
        replayer.start_clock()

        with open(log_path, "wb") as log:
            proc = subprocess.Popen(node_command(info, checkpoint, pose_topic, node_args),
                                    env=env, stdout=log,
                                    stderr=subprocess.STDOUT, start_new_session=True)
        # Not waited for on /clock: the node's clock subscription is made before its inputs'
        # and /clock flows all along (and `-p use_sim_time:=false` has none).
        # the node's parameters, read for map bags only: a fragment run may pass ROS's own,
        # such as use_sim_time, which the node's table does not hold
        params = node_parameters(node_args) if info.clouds == "map" else None
        # a node given map_file reads its map there and does not subscribe to the bag's
        inputs = [TOPIC_IMAGE, TOPIC_CAMERA_INFO] + \
            ([] if params is not None and params["map_file"] else [info.cloud_topic])
        _wait_for_node(proc, replayer, inputs, log_path)
        if prior is not None:          # a map bag's: initial_prior refuses the others
            _send_prior(node, prior, params, proc, log_path)
        t_start = time.time()
        bar = tqdm(total=info.num_images, desc=f"live x{rate:g}", unit="img",
                   disable=not progress)

        def tick(topic, ns, wall):
            recorder.on_publish(topic, ns, wall)
            if topic == TOPIC_IMAGE:
                bar.update(1)
        replayer.on_publish = tick
        replayer.run()
        bar.close()
        _drain(proc, recorder)
        replay_s = time.time() - t_start
        if proc.poll() is not None:
            raise RuntimeError(f"register_node exited with code {proc.returncode} during the "
                               f"replay; its log: {log_path}\n{_tail(log_path)}")
    finally:
        node_rc = _stop(proc)
        if replayer is not None:
            replayer.stop_clock()
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
        rclpy.try_shutdown(context=context)
        if spin is not None:
            spin.join(timeout=5.0)
    return recorder, replay_s, node_rc


def _drain(proc, recorder: _Recorder) -> None:
    """After the last image: wait while the node is still answering (the last images may be
    in inference), until every published image is answered or counted as dropped by the
    node, or ``DRAIN_TIMEOUT_S`` passes without a new answer, or the node exits."""
    deadline, last_done = time.time() + DRAIN_TIMEOUT_S, 0
    while time.time() < deadline and proc.poll() is None:
        with recorder.lock:
            done = answered(recorder.poses, recorder.diagnostics)
        if done >= len(recorder.published):
            break
        if done != last_done:          # still answering: keep waiting
            last_done, deadline = done, time.time() + DRAIN_TIMEOUT_S
        time.sleep(0.1)
    # a pose goes out before its report: without this wait the last report was sometimes
    # lost, and with it the last registration in node_counts (a fresh clone's suite, 4 of 5)
    deadline = time.time() + REPORT_TIMEOUT_S
    while time.time() < deadline and proc.poll() is None:
        with recorder.lock:
            unreported = set(recorder.poses) - registered_reports(recorder.diagnostics)
        if not unreported:
            break
        time.sleep(0.05)


def _score_live(bag: str | Path, info: BagInfo, static: dict, poses: dict, published: dict,
                diagnostics: list[tuple[float, dict]]) -> list[FrameRecord]:
    """Each image of the bag scored by what the node answered: a pose (registered; late after
    a drop answer), a report without one (failed, or dropped), or nothing (dropped)."""
    failed = outcomes(diagnostics)
    by_stamp = reports(diagnostics)
    # Scored in a second pass over the bag, so a long bag is never held in memory.
    records, t0 = [], None
    for i, f in enumerate(read_frames(bag, info)):
        t0 = f.stamp_ns if t0 is None else t0
        T_map_from_cloud = map_from_cloud(static, f.cloud_frame)
        got = poses.get(f.stamp_ns)
        if got is not None:
            wall, frame_id, T_frame_from_cam = got
            T_est = _to_cam_from_cloud(frame_id, T_frame_from_cam, f.cloud_frame, static)
            latency = (wall - published.get(f.stamp_ns, math.nan)) * 1e3
            inliers = by_stamp.get(f.stamp_ns, {}).get("inliers", "-1")
            status, reason, first_latency = "registered", "", latency
            first = failed.get(f.stamp_ns)
            if first is not None and first[1] in BUSY_DROPS and first[0] < wall:
                status, reason = "late", LATE     # answered as dropped first (publish_caught_up)
                first_latency = (first[0] - published.get(f.stamp_ns, math.nan)) * 1e3
            records.append(frame_record(i, f, t0, T_est, status, first_latency,
                                        int(inliers) if inliers.isdigit() else -1, reason,
                                        T_map_from_cloud, latency))
        elif f.stamp_ns in failed:
            wall, reason = failed[f.stamp_ns]
            latency = (wall - published.get(f.stamp_ns, math.nan)) * 1e3
            inliers = by_stamp.get(f.stamp_ns, {}).get("inliers", "0")
            status = "dropped" if reason in BUSY_DROPS else "failed"  # dropped: said at once
            records.append(frame_record(i, f, t0, None, status, latency,
                                        int(inliers) if inliers.isdigit() else 0, reason,
                                        T_map_from_cloud))
        else:
            records.append(frame_record(i, f, t0, None, "dropped", math.nan, 0,
                                        "no answer from the node", T_map_from_cloud))
    return records


def _to_cam_from_cloud(frame_id: str, T_frame_from_cam: np.ndarray, cloud_frame: str,
                       static: dict) -> np.ndarray:
    """The node's pose (camera in ``frame_id``) as T_cam_from_cloud of the frame's cloud."""
    if frame_id == cloud_frame or not frame_id:
        return invert_transform(T_frame_from_cam)
    # A pose given in the map while the input was a fragment: go through /tf_static.
    T_map_from_frame = map_from_cloud(static, frame_id)
    T_map_from_cloud = map_from_cloud(static, cloud_frame)
    return invert_transform(invert_transform(T_map_from_cloud) @ T_map_from_frame
                            @ T_frame_from_cam)


def _wait_for_node(proc, replayer: Replayer, topics: list[str], log_path: Path) -> None:
    """Until the node subscribes to ``topics`` (a ``RuntimeError`` if it exits first or takes
    longer than ``NODE_START_TIMEOUT_S``)."""
    deadline = time.monotonic() + NODE_START_TIMEOUT_S
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"register_node exited with code {proc.returncode} before "
                               f"subscribing; its log: {log_path}\n{_tail(log_path)}")
        if replayer.wait_for_subscribers(topics, timeout_s=0.5):
            # The replayer sees the node's readers before the node has matched the
            # replayer's writers; a message sent in that gap is lost (seen: frame 0).
            time.sleep(DISCOVERY_SETTLE_S)
            return
    raise RuntimeError(f"register_node did not subscribe to {topics} within "
                       f"{NODE_START_TIMEOUT_S:.0f} s; its log: {log_path}\n{_tail(log_path)}")


def _stop(proc) -> int | None:
    """SIGINT (the node's clean shutdown), then SIGTERM, then SIGKILL of its process group."""
    if proc is None:
        return None
    for sig, wait in ((signal.SIGINT, 15.0), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        if proc.poll() is not None:
            break
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            break
        try:
            proc.wait(timeout=wait)
        except subprocess.TimeoutExpired:
            continue
    return proc.poll()


def _tail(path: Path, lines: int = 30) -> str:
    """The last ``lines`` lines of a log ("" if unreadable)."""
    try:
        return "\n".join(Path(path).read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""
