"""``a2si-bag-eval``: evaluate registration on a bag against its ``/ground_truth/pose``.

    a2si-bag-eval BAG [--live] [--rate R] [--checkpoint PATH] --json OUT.json [--out-dir DIR]

- offline (default): reads every synchronised (image, camera_info, cloud) of the bag and runs
  the ``Registrar`` on it directly; no frame is dropped, latency is the Registrar's own time.
- ``--live``: starts ``register_node`` as its own process, replays the bag into live topics
  (serialized messages as recorded, ``--rate`` x real time), records the node's pose and
  ``/diagnostics``, then stops everything. A published image the node answered with no pose
  within the drain time is counted as not registered if the node reported a failure for it,
  and as dropped otherwise.

Both print and write the summary (``--json``), a per-frame CSV, a top-view trajectory plot
(ground truth vs estimate) and an error-over-time plot (``--out-dir``, default: next to the
JSON). Metrics follow a2si_core.metrics: a frame is *registered* when a pose came out, and
*successful* when that pose's RMSE over the frame's cloud is < 10 cm; RR is successful frames
over all frames; RRE/RTE statistics are over successful frames, as the paper reports them.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from a2si_core.geometry import invert_transform
from a2si_core.localization import frustum_mask, global_search, grid_crops, pose_jump
from a2si_core.metrics import RR_THRESHOLD, evaluate_pair, json_safe
from bags.convert import (MAP_FRAME, TOPIC_CAMERA_INFO, TOPIC_IMAGE)
from bags.replay import (BagFrame, BagInfo, Replayer, inspect_bag, read_frames,
                         read_static_transforms)

REPO = Path(__file__).resolve().parents[1]
FASTDDS_PROFILE = REPO / "config" / "fastdds.xml"

# What the node publishes (a2si_ros/register_node.py); the evaluator subscribes to these.
NODE_POSE_TOPIC = "/a2si/pose"   # set on the node through its pose_topic parameter
DIAGNOSTICS_TOPIC = "/diagnostics"
NODE_START_TIMEOUT_S = 120.0      # model loading on a busy 2-core machine
DISCOVERY_SETTLE_S = 1.0         # after the node subscribes: let discovery finish both ways
DRAIN_TIMEOUT_S = 20.0            # after the last image: wait this long for late answers
RMSE_DEPTH_RANGE = (0.1, 6.0)     # map mode: the GT-frustum crop the RMSE is taken over (m)
TRAJECTORY_MARGIN_M = 1.0         # trajectory plot: view = ground-truth extent + this margin


@dataclass
class FrameRecord:
    """One image of the bag and what became of it."""
    frame: int                    # position of the image in the bag
    stamp_ns: int
    t_s: float                    # seconds since the bag's first image
    status: str                   # "registered" | "failed" | "dropped"
    success: bool                 # registered and RMSE < 10 cm
    rmse_m: float
    rre_deg: float
    rte_m: float
    latency_ms: float             # offline: registration wall time; live: publish -> answer
    num_inliers: int              # PnP inliers (live: from the node's report; -1 unknown)
    reason: str
    gt_x: float                   # camera centre in the map frame (ground truth)
    gt_y: float
    gt_z: float
    est_x: float                  # camera centre in the map frame (estimate), NaN if none
    est_y: float
    est_z: float


# ----------------------------------------------------------------------------- ROS environment
def ros_environment(env: dict | None = None, domain_id: int | None = None) -> dict:
    """A copy of ``env`` with the project's mandatory ROS settings filled in where unset:
    loopback-only discovery, a domain id, a temporary log folder, the Fast DDS profile."""
    env = dict(os.environ if env is None else env)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(domain_id)
    else:
        env.setdefault("ROS_DOMAIN_ID", str(40 + os.getpid() % 30))
    if "ROS_LOG_DIR" not in env:
        env["ROS_LOG_DIR"] = tempfile.mkdtemp(prefix="a2si-roslog-")
    if "FASTRTPS_DEFAULT_PROFILES_FILE" not in env and FASTDDS_PROFILE.is_file():
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(FASTDDS_PROFILE)
    return env


# ----------------------------------------------------------------------------- geometry
def map_from_cloud(static: dict, cloud_frame: str) -> np.ndarray:
    """T_map_from_cloud from the bag's /tf_static (identity for the map itself)."""
    if cloud_frame == MAP_FRAME:
        return np.eye(4)
    T = static.get((MAP_FRAME, cloud_frame))
    if T is None:
        warnings.warn(f"/tf_static has no {MAP_FRAME} -> {cloud_frame}; plotted in its own frame")
        return np.eye(4)
    return T


def _rmse_points(f: BagFrame) -> np.ndarray:
    """The cloud the RMSE is taken over: a fragment whole; of a map, the part the camera
    sees at its ground-truth pose (a whole map would weigh rooms the camera never saw)."""
    if f.cloud_frame != MAP_FRAME:
        return f.points
    mask = frustum_mask(f.points, f.T_cam_from_cloud_gt, f.K, f.image.shape[:2],
                        RMSE_DEPTH_RANGE[0], RMSE_DEPTH_RANGE[1], 0.0)
    return f.points[mask] if mask.any() else f.points


def _record(i: int, f: BagFrame, t0: int, T_est: np.ndarray | None, status: str,
            latency_ms: float, num_inliers: int, reason: str, T_map_from_cloud: np.ndarray
            ) -> FrameRecord:
    nan = math.nan
    if f.T_cam_from_cloud_gt is None:
        raise ValueError(f"image {i} (stamp {f.stamp_ns}) has no /ground_truth/pose in its "
                         f"cloud frame '{f.cloud_frame}'")
    rec = evaluate_pair("bag", str(i), f.T_cam_from_cloud_gt, _rmse_points(f), T_est=T_est)
    gt_c = (T_map_from_cloud @ invert_transform(f.T_cam_from_cloud_gt))[:3, 3]
    est_c = ((T_map_from_cloud @ invert_transform(T_est))[:3, 3] if T_est is not None
             else np.full(3, nan))
    return FrameRecord(frame=i, stamp_ns=f.stamp_ns, t_s=(f.stamp_ns - t0) / 1e9,
                       status=status, success=bool(rec["RR"] > 0), rmse_m=rec["RMSE"],
                       rre_deg=rec["RRE"], rte_m=rec["RTE"], latency_ms=latency_ms,
                       num_inliers=num_inliers, reason=reason,
                       gt_x=gt_c[0], gt_y=gt_c[1], gt_z=gt_c[2],
                       est_x=est_c[0], est_y=est_c[1], est_z=est_c[2])


# ----------------------------------------------------------------------------- offline
def node_parameters(node_args: list[str] | None) -> dict:
    """The node's parameter defaults with the ``-p name:=value`` pairs of ``node_args``
    applied (values parsed as the node's YAML would), so offline runs use the live settings."""
    import yaml
    from a2si_ros.register_node import PARAMETERS
    params = {k: v[0] for k, v in PARAMETERS.items()}
    args = list(node_args or [])
    for i, arg in enumerate(args):
        if arg in ("-p", "--param") and i + 1 < len(args) and ":=" in args[i + 1]:
            name, value = args[i + 1].split(":=", 1)
            if name not in params:
                raise ValueError(f"--node-arg: register_node has no parameter '{name}'")
            value, (default, _, spec, _) = yaml.safe_load(value), PARAMETERS[name]
            if isinstance(default, bool) != isinstance(value, bool) or not isinstance(
                    value, (type(default), int) if isinstance(default, float) else type(default)):
                raise ValueError(f"--node-arg: {name} must be of type {type(default).__name__}, "
                                 f"got {value!r}")
            if isinstance(spec, tuple) and isinstance(spec[0], str) and value not in spec:
                raise ValueError(f"--node-arg: {name} must be one of {spec}, got {value!r}")
            if (isinstance(spec, tuple) and not isinstance(spec[0], str)
                    and not spec[0] <= value <= spec[1]):
                raise ValueError(f"--node-arg: {name}={value!r} is outside [{spec[0]}, {spec[1]}]")
            params[name] = value
    return params


class MapLocalizer:
    """Map mode offline, the node's way (a2si_ros/register_node.py, its parameters):
    register against the map crop in the frustum of the last accepted estimate; without one
    (or with an empty crop), search grid crops of the map and keep the best registration.
    ``colors`` (N,3) uint8 of the map's points go with every crop, as in the node."""

    def __init__(self, registrar, points: np.ndarray, params: dict,
                 colors: np.ndarray | None = None):
        self.p = params
        self.reg, self.points, self.colors = registrar, points, colors
        self.prior: np.ndarray | None = None
        self.crops: list[np.ndarray] | None = None

    def register(self, image: np.ndarray, K: np.ndarray):
        p, pts, colors = self.p, self.points, self.colors
        res = None
        if self.prior is not None:
            mask = frustum_mask(pts, self.prior, K, image.shape[:2], p["crop_depth_min"],
                                p["crop_depth_max"], p["crop_margin"])
            if mask.sum() >= p["min_cloud_points"]:
                res = self.reg.register(image, K, pts[mask],
                                        None if colors is None else colors[mask])
        if res is None and p["global_search"]:
            if self.crops is None:
                self.crops = grid_crops(pts, p["global_crop_size"], p["global_stride"],
                                        p["min_cloud_points"], p["global_max_crops"])
            # given the identity index array as its points, global_search hands each crop's
            # indices to the callback, which select the colours as well (as the node does)
            res = global_search(
                lambda idx: self.reg.register(image, K, pts[idx],
                                              None if colors is None else colors[idx]),
                self.crops, np.arange(len(pts)), time.monotonic).result
        return res

    def accept(self, T_cam_from_map: np.ndarray) -> None:
        """An accepted estimate becomes the next prior, as the node's last good estimate."""
        self.prior = T_cam_from_map


class AcceptanceGate:
    """The node's acceptance test (``register_node._rejection``, its parameters):
    enough inliers, a high enough inlier ratio, no implausible jump from the last accepted
    pose in the same cloud frame. Offline applies it so both modes count the same frames as
    registered."""

    def __init__(self, params: dict):
        self.p = params
        self.accepted: tuple[int, np.ndarray, str] | None = None

    def rejection(self, stamp_ns: int, res, cloud_frame: str) -> str:
        p = self.p
        if res.num_inliers < p["min_inliers"]:
            return f"{res.num_inliers} inliers < min_inliers {p['min_inliers']}"
        if res.inlier_ratio < p["min_inlier_ratio"]:
            return f"inlier ratio {res.inlier_ratio:.3f} < min_inlier_ratio {p['min_inlier_ratio']}"
        ref = self.accepted
        if (ref is not None and ref[2] == cloud_frame
                and (stamp_ns - ref[0]) * 1e-9 <= p["jump_timeout"]):
            dt, dr = pose_jump(ref[1], res.T_cam_from_cloud)
            if p["max_translation_jump"] > 0 and dt > p["max_translation_jump"]:
                return (f"implausible jump of {dt:.2f} m > max_translation_jump "
                        f"{p['max_translation_jump']}")
            if p["max_rotation_jump"] > 0 and dr > p["max_rotation_jump"]:
                return (f"implausible turn of {dr:.1f} deg > max_rotation_jump "
                        f"{p['max_rotation_jump']}")
        self.accepted = (stamp_ns, res.T_cam_from_cloud, cloud_frame)
        return ""


def evaluate_offline(bag: str | Path, checkpoint: str | None = None, device: str = "cpu",
                     progress: bool = True, node_args: list[str] | None = None
                     ) -> list[FrameRecord]:
    """Run the Registrar on every synchronised input of the bag and accept its results as
    the node would (``AcceptanceGate``) with the node's parameters (``node_args``'
    ``-p name:=value`` pairs over its defaults)."""
    params = node_parameters(node_args)
    from a2si_core.registrar import Registrar
    info = inspect_bag(bag)
    static = read_static_transforms(bag)
    reg = Registrar.from_checkpoint(checkpoint, device=device)
    records, t0, localizer, gate = [], None, None, AcceptanceGate(params)
    frames = read_frames(bag, info)
    for i, f in enumerate(tqdm(frames, total=info.num_images, desc="offline", unit="img",
                               disable=not progress)):
        t0 = f.stamp_ns if t0 is None else t0
        start = time.perf_counter()
        colors = f.colors if params["use_cloud_color"] else None
        if info.clouds == "map":
            localizer = localizer or MapLocalizer(reg, f.points, params, colors)
            res = localizer.register(f.image, f.K)
        else:
            res = reg.register(f.image, f.K, f.points, colors)
        latency = (time.perf_counter() - start) * 1e3
        ok = res is not None and res.registered
        reason = "no map crop registered" if res is None else res.reason
        if ok:
            reject = gate.rejection(f.stamp_ns, res, f.cloud_frame)
            if reject:
                ok, reason = False, f"rejected: {reject}"
            elif localizer is not None:
                localizer.accept(res.T_cam_from_cloud)
        records.append(_record(i, f, t0, res.T_cam_from_cloud if ok else None,
                               "registered" if ok else "failed", latency,
                               int(res.num_inliers) if res is not None else 0, reason,
                               map_from_cloud(static, f.cloud_frame)))
    return records


# ----------------------------------------------------------------------------- live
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
        if topic == TOPIC_IMAGE:
            with self.lock:
                self.published[stamp_ns] = wall


def _reports(diagnostics: list[tuple[float, dict]]) -> dict[int, dict]:
    """The node's first per-image report for each image stamp (``image_stamp`` key)."""
    out = {}
    for _, v in diagnostics:
        stamp = v.get("image_stamp")
        if stamp and stamp.isdigit():
            out.setdefault(int(stamp), v)
    return out


def _outcomes(diagnostics: list[tuple[float, dict]]) -> dict[int, tuple[float, str]]:
    """Image stamps the node reported on without a pose (not registered, rejected, bad
    input): {stamp: (wall time of the report, the node's reason)}; the node's per-image
    reports carry ``image_stamp``."""
    out = {}
    for wall, v in diagnostics:
        stamp = v.get("image_stamp")
        if not stamp or v.get("_message", "").startswith("registered"):
            continue
        try:
            out.setdefault(int(stamp), (wall, v.get("_message", "")))
        except ValueError:
            continue
    return out


def _image_drops(diagnostics: list[tuple[float, dict]]) -> int:
    """Images the node discarded unprocessed (busy or unsynchronised), from its last report."""
    for _, v in reversed(diagnostics):
        if "dropped.busy" in v:
            return sum(int(n) for k, n in v.items()
                       if (k == "dropped.busy" or k.startswith("dropped.image.")) and
                       str(n).isdigit())
    return 0


def evaluate_live(bag: str | Path, rate: float = 1.0, checkpoint: str | None = None,
                  out_dir: str | Path | None = None, node_args: list[str] | None = None,
                  pose_topic: str = NODE_POSE_TOPIC, domain_id: int | None = None,
                  progress: bool = True) -> tuple[list[FrameRecord], dict]:
    """Replay ``bag`` through a ``register_node`` process; returns (records, live extras)."""
    info = inspect_bag(bag)
    static = read_static_transforms(bag)
    env = ros_environment(domain_id=domain_id)
    # This process joins the same (loopback-only) domain as the node it starts.
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID",
                                           "ROS_LOG_DIR", "FASTRTPS_DEFAULT_PROFILES_FILE")
                       if k in env})
    out_dir = Path(out_dir or tempfile.mkdtemp(prefix="a2si-live-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    log_path = out_dir / "register_node.log"
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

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
                  "message package is not installed for rclpy (the node does not use it)")
        executor = MultiThreadedExecutor(num_threads=2, context=context)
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
        _wait_for_node(proc, replayer, [TOPIC_IMAGE, TOPIC_CAMERA_INFO, info.cloud_topic],
                       log_path)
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
        # Drain: the last images may still be in inference.
        # Done when every published image is answered or counted as dropped by the node.
        deadline, last_done = time.time() + DRAIN_TIMEOUT_S, 0
        while time.time() < deadline and proc.poll() is None:
            with recorder.lock:
                done = (len(set(recorder.poses) | set(_outcomes(recorder.diagnostics)))
                        + _image_drops(recorder.diagnostics))
            if done >= len(recorder.published):
                break
            if done != last_done:          # still answering: keep waiting
                last_done, deadline = done, time.time() + DRAIN_TIMEOUT_S
            time.sleep(0.1)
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

    with recorder.lock:
        poses, published = dict(recorder.poses), dict(recorder.published)
        diagnostics = list(recorder.diagnostics)
    failed = _outcomes(diagnostics)
    reports = _reports(diagnostics)
    # Scored in a second pass over the bag, so a long bag is never held in memory.
    records, t0 = [], None
    for i, f in enumerate(read_frames(bag, info)):
        t0 = f.stamp_ns if t0 is None else t0
        T_map_from_cloud = map_from_cloud(static, f.cloud_frame)
        got = poses.get(f.stamp_ns)
        if got is not None:
            wall, frame_id, T_frame_from_cam = got
            T_est = _to_cam_from_cloud(frame_id, T_frame_from_cam, f.cloud_frame, static)
            latency = (wall - published[f.stamp_ns]) * 1e3 if f.stamp_ns in published else math.nan
            inliers = reports.get(f.stamp_ns, {}).get("inliers", "-1")
            records.append(_record(i, f, t0, T_est, "registered", latency,
                                   int(inliers) if inliers.isdigit() else -1, "",
                                   T_map_from_cloud))
        elif f.stamp_ns in failed:
            wall, reason = failed[f.stamp_ns]
            latency = (wall - published[f.stamp_ns]) * 1e3 if f.stamp_ns in published else math.nan
            inliers = reports.get(f.stamp_ns, {}).get("inliers", "0")
            records.append(_record(i, f, t0, None, "failed", latency,
                                   int(inliers) if inliers.isdigit() else 0, reason,
                                   T_map_from_cloud))
        else:
            records.append(_record(i, f, t0, None, "dropped", math.nan, 0,
                                   "no answer from the node", T_map_from_cloud))
    last_report = next((v for _, v in reversed(diagnostics) if "registered" in v), {})
    node_counts = {k: int(v) for k, v in last_report.items()
                   if (k in ("registered", "rejected", "not_registered", "errors")
                       or k.startswith("dropped.")) and str(v).isdigit()}
    extras = {"node_counts": node_counts, "replay_s": replay_s, "rate": rate, "node_log": str(log_path),
              "node_exit_code": node_rc, "images_published": len(published),
              "diagnostics_received": len(diagnostics)}
    return records, extras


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
    try:
        return "\n".join(Path(path).read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


# ----------------------------------------------------------------------------- reporting
def _stats(values) -> tuple[float, float]:
    v = np.asarray([x for x in values if not math.isnan(x)], dtype=np.float64)
    return (float(v.mean()), float(np.median(v))) if len(v) else (math.nan, math.nan)


def summarize(records: list[FrameRecord], live: bool, extras: dict | None = None) -> dict:
    n = len(records)
    ok = [r for r in records if r.success]
    registered = sum(r.status == "registered" for r in records)
    rre_mean, rre_median = _stats(r.rre_deg for r in ok)
    rte_mean, rte_median = _stats(r.rte_m for r in ok)
    lats = [r.latency_ms for r in records if not math.isnan(r.latency_ms)]
    lat_mean, lat_median = _stats(lats)
    out = {
        "mode": "live" if live else "offline",
        "frames": n,
        "registered": registered,
        "successful": len(ok),
        "pose_fraction": registered / n if n else math.nan,
        "RR": len(ok) / n if n else math.nan,
        "RR_threshold_m": RR_THRESHOLD,
        "RRE_mean": rre_mean, "RRE_median": rre_median,
        "RTE_mean": rte_mean, "RTE_median": rte_median,
        "failed": sum(r.status == "failed" for r in records),
        "dropped": sum(r.status == "dropped" for r in records),
        "latency_ms_mean": lat_mean, "latency_ms_median": lat_median,
        "latency_ms_p90": float(np.percentile(lats, 90)) if lats else math.nan,
    }
    out.update(extras or {})
    return out


def write_csv(records: list[FrameRecord], path: Path) -> None:
    names = list(FrameRecord.__dataclass_fields__)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=names)
        w.writeheader()
        for r in records:
            w.writerow(asdict(r))


def _top_view_axes(records: list[FrameRecord]) -> tuple[np.ndarray, list[str]]:
    """Two axes of the map spanning the plane of largest GT motion (a hand-held or robot
    trajectory is mostly horizontal), as a (3,2) basis with labels."""
    gt = np.array([[r.gt_x, r.gt_y, r.gt_z] for r in records])
    if len(gt) < 3:
        return np.eye(3)[:, :2], ["x (m)", "y (m)"]
    _, _, Vt = np.linalg.svd(gt - gt.mean(0), full_matrices=False)
    return Vt[:2].T, ["trajectory axis 1 (m)", "trajectory axis 2 (m)"]


def trajectory_view(gt: np.ndarray, est: np.ndarray):
    """The top view's box and where to draw each estimate: (lo (2,), hi (2,), shown (N,2),
    outside (N,) bool). The box follows the ground truth (plus a margin), so one estimate
    tens of metres off does not shrink the true path to a dot; an estimate outside it is
    drawn where the segment ground truth -> estimate leaves the box (direction kept).
    ``est`` rows of NaN (no pose) stay NaN."""
    centre = (gt.min(0) + gt.max(0)) / 2
    half = float(np.max(gt.max(0) - gt.min(0))) / 2 + TRAJECTORY_MARGIN_M
    lo, hi = centre - half, centre + half
    with np.errstate(invalid="ignore"):
        outside = np.any((est < lo) | (est > hi), axis=1)
    shown = est.copy()
    for i in np.flatnonzero(outside):
        d = est[i] - gt[i]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(d > 0, (hi - gt[i]) / d, np.where(d < 0, (lo - gt[i]) / d, np.inf))
        shown[i] = gt[i] + min(float(t.min()), 1.0) * d
    return lo, hi, shown, outside


def write_plots(records: list[FrameRecord], out_dir: Path, title: str) -> tuple[Path, Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    basis, labels = _top_view_axes(records)
    gt = np.array([[r.gt_x, r.gt_y, r.gt_z] for r in records]) @ basis
    est = np.array([[r.est_x, r.est_y, r.est_z] for r in records]) @ basis
    ok = np.array([r.success for r in records])
    has = np.array([r.status == "registered" for r in records])

    lo, hi, shown, outside = trajectory_view(gt, np.where(has[:, None], est, np.nan))

    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(gt[:, 0], gt[:, 1], "-", color="0.3", lw=1.5, label="ground truth")
    ax.scatter(gt[:, 0], gt[:, 1], s=8, color="0.3")
    for i in np.flatnonzero(has):
        ax.plot([gt[i, 0], shown[i, 0]], [gt[i, 1], shown[i, 1]], "-", color="0.75", lw=0.6)
    ax.scatter(shown[ok, 0], shown[ok, 1], s=18, color="tab:green",
               label="estimate (RMSE < 10 cm)")
    ax.scatter(shown[has & ~ok & ~outside, 0], shown[has & ~ok & ~outside, 1], s=18,
               color="tab:red", marker="x", label="estimate (wrong)")
    if outside.any():
        ax.scatter(shown[outside, 0], shown[outside, 1], s=30, color="tab:red", marker="D",
                   facecolors="none", clip_on=False, zorder=3,
                   label=f"estimate off the view ({int(outside.sum())}), on the border")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_xlabel(labels[0])
    ax.set_ylabel(labels[1])
    ax.set_aspect("equal")
    ax.set_title(f"{title}: top view")
    ax.legend(loc="best", fontsize=8)
    traj = out_dir / "trajectory.png"
    fig.tight_layout()
    fig.savefig(traj, dpi=120)
    plt.close(fig)

    t = np.array([r.t_s for r in records])
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
    rre = np.array([r.rre_deg for r in records])
    rte = np.array([r.rte_m for r in records])
    a1.plot(t, rre, ".-", color="tab:blue")
    a1.set_ylabel("RRE (deg)")
    a2.plot(t, rte, ".-", color="tab:orange")
    a2.set_ylabel("RTE (m)")
    a2.set_xlabel("bag time (s)")
    for ax_ in (a1, a2):
        for r in records:
            if r.status != "registered":
                ax_.axvline(r.t_s, color="tab:red" if r.status == "failed" else "0.7",
                            lw=0.8, alpha=0.6)
        ax_.set_ylim(bottom=0)
    a1.set_title(f"{title}: error over time (vertical lines: no pose; red = failed, "
                 "grey = dropped)", fontsize=9)
    errors = out_dir / "errors.png"
    fig.tight_layout()
    fig.savefig(errors, dpi=120)
    plt.close(fig)
    return traj, errors


def _fmt(v, spec):
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def print_summary(s: dict) -> None:
    print(f"[a2si-bag-eval] {s['mode']}: {s['frames']} frames, {s['registered']} with a pose "
          f"({_fmt(100 * s['pose_fraction'], '.1f')} %), {s['successful']} within "
          f"{100 * s['RR_threshold_m']:.0f} cm")
    print(f"  RR {_fmt(100 * s['RR'], '.1f')} %   RRE mean/median {_fmt(s['RRE_mean'], '.2f')} / "
          f"{_fmt(s['RRE_median'], '.2f')} deg   RTE mean/median {_fmt(s['RTE_mean'], '.3f')} / "
          f"{_fmt(s['RTE_median'], '.3f')} m")
    print(f"  latency median {_fmt(s['latency_ms_median'], '.0f')} ms (p90 "
          f"{_fmt(s['latency_ms_p90'], '.0f')} ms)   failed {s['failed']}   dropped "
          f"{s['dropped']}")


def run_evaluation(bag: str | Path, json_path: str | Path, live: bool = False,
                   rate: float = 1.0, checkpoint: str | None = None,
                   out_dir: str | Path | None = None, node_args: list[str] | None = None,
                   domain_id: int | None = None, progress: bool = True) -> dict:
    """Evaluate, print, and write JSON + CSV + plots; returns the summary dict."""
    json_path = Path(json_path)
    out_dir = Path(out_dir) if out_dir else json_path.parent
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    if live:
        records, extras = evaluate_live(bag, rate=rate, checkpoint=checkpoint, out_dir=out_dir,
                                        node_args=node_args, domain_id=domain_id,
                                        progress=progress)
    else:
        records = evaluate_offline(bag, checkpoint=checkpoint, progress=progress,
                                   node_args=node_args)
        extras = {}
    if not records:
        raise ValueError(f"bag '{bag}' has no image with camera_info and a cloud before it")
    summary = summarize(records, live, extras)
    stem = json_path.stem
    csv_path = out_dir / f"{stem}_frames.csv"
    write_csv(records, csv_path)
    traj, errors = write_plots(records, out_dir, Path(bag).name)
    if checkpoint is None:
        from a2si_core.registrar import DEFAULT_CHECKPOINT
        checkpoint = (f"shipped default ({DEFAULT_CHECKPOINT})" if DEFAULT_CHECKPOINT.is_file()
                      else "none: random weights (no shipped checkpoint)")
    summary.update(bag=str(bag), checkpoint=str(checkpoint), csv=str(csv_path),
                   trajectory_plot=str(traj), error_plot=str(errors))
    json_path.write_text(json.dumps(json_safe(summary), indent=2) + "\n")
    print_summary(summary)
    print(f"  per-frame CSV {csv_path}\n  plots {traj} {errors}\n  summary {json_path}")
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="a2si-bag-eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", help="rosbag2 folder (or .mcap / .db3 file) from a2si-bag-convert")
    p.add_argument("--live", action="store_true",
                   help="replay through a register_node process instead of calling the Registrar")
    p.add_argument("--rate", type=float, default=1.0, help="live replay speed factor (1 = real time)")
    p.add_argument("--checkpoint", default=None,
                   help="model checkpoint (default: the shipped a2si_core/weights model)")
    p.add_argument("--json", required=True, help="summary JSON to write")
    p.add_argument("--out-dir", default=None, help="CSV and plots (default: the JSON's folder)")
    p.add_argument("--node-arg", action="append", default=[],
                   help="extra ROS argument for the node, e.g. --node-arg=-p --node-arg=preset:=live")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    try:
        run_evaluation(a.bag, a.json, live=a.live, rate=a.rate, checkpoint=a.checkpoint,
                       out_dir=a.out_dir, node_args=a.node_arg, progress=not a.no_progress)
    except (ValueError, RuntimeError) as exc:
        print(f"a2si-bag-eval: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
