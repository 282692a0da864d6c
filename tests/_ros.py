"""Helpers for the a2si_ros tests: ROS environment per test, the node as a subprocess, an
in-process rclpy client, and a test scene (real 7-Scenes frames when present, else synthetic).

Every test that touches DDS gets a fresh ROS_DOMAIN_ID (10-39, or A2SI_TEST_DOMAINS), discovery
limited to localhost, the project's Fast DDS profile and ROS_LOG_DIR in its tmp folder.
"""
from __future__ import annotations

import itertools
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
FASTDDS_PROFILE = REPO / "config" / "fastdds.xml"
SHIPPED_MODEL = REPO / "a2si_core" / "weights" / "a2si_live.pt"
SHARED_DATA = Path(os.environ.get("A2SI_SHARED_DATA", REPO.parent / "shared" / "data"))
FASTDDS = Path(sys.executable).parent / "fastdds"

# A2SI_TEST_DOMAINS="LO-HI" (inclusive) gives a session its own ids on a shared machine.
# Start where the process id points, so two pytest processes rarely begin on the same id.
_LO, _HI = (int(v) for v in os.environ.get("A2SI_TEST_DOMAINS", "10-39").split("-"))
_DOMAINS = itertools.cycle(range(_LO, _HI + 1))
for _ in range(os.getpid() % (_HI - _LO + 1)):
    next(_DOMAINS)


def next_domain() -> int:
    """A fresh ROS_DOMAIN_ID for one test."""
    return next(_DOMAINS)

# Small and fast: the live preset; random weights unless the shipped model exists.
MODEL_PARAMS = ({"checkpoint": str(SHIPPED_MODEL)} if SHIPPED_MODEL.is_file()
                else {"preset": "live"})


def ros_env(domain: int, log_dir: Path) -> dict[str, str]:
    """The project's ROS settings (a2si_ros.environment, the one helper) for one test, plus
    plain, unbuffered output for reading node logs."""
    from a2si_ros.environment import ros_environment
    return {**ros_environment({}, domain_id=domain, log_dir=log_dir),
            "RCUTILS_COLORIZED_OUTPUT": "0", "PYTHONUNBUFFERED": "1"}


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


class NodeProcess:
    """The node in its own process; ``stop`` is SIGINT, then SIGKILL + shm clean."""

    def __init__(self, env: dict[str, str], log_dir: Path, params: dict, command=None):
        args = []
        for k, v in params.items():
            v = str(v).lower() if isinstance(v, bool) else v
            args += ["-p", f"{k}:={v}"]
        cmd = list(command or [sys.executable, "-m", "a2si_ros.register_node"])
        self.log_path = log_dir / f"node-{time.monotonic_ns()}.log"
        self._log = open(self.log_path, "wb")
        full_env = {**os.environ, **env}
        self.proc = subprocess.Popen(cmd + ["--ros-args", *args], env=full_env, cwd=str(REPO),
                                     stdout=self._log, stderr=subprocess.STDOUT)
        self.killed = False

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def output(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def wait(self, timeout: float) -> int:
        return self.proc.wait(timeout=timeout)

    def stop(self, sig=signal.SIGINT, timeout: float = 15.0) -> int:
        if self.alive:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                self.killed = True
        self._log.close()
        if self.killed:
            subprocess.run([str(FASTDDS), "shm", "clean"], capture_output=True, timeout=30)
        return self.proc.returncode


class RosClient:
    """An rclpy context + node spun in a background thread, for publishing and collecting."""

    def __init__(self, domain: int):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node("a2si_test_client", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.lock = threading.Lock()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        from rclpy.executors import ExternalShutdownException
        try:
            while self.ctx.ok():
                self.executor.spin_once(timeout_sec=0.05)
        except (ExternalShutdownException, RuntimeError):
            pass

    def publisher(self, msg_type, topic, qos=None):
        from rclpy.qos import qos_profile_sensor_data
        return self.node.create_publisher(msg_type, topic, qos or qos_profile_sensor_data)

    def collect(self, msg_type, topic, qos=10) -> list:
        """Subscribe; received messages are appended (with their arrival time) to the list."""
        out = []

        def cb(msg):
            with self.lock:
                out.append((time.time(), msg))
        self.node.create_subscription(msg_type, topic, cb, qos)
        return out

    def now_stamp(self):
        from a2si_ros.conversions import ns_to_stamp
        return ns_to_stamp(time.time_ns())

    def close(self):
        import rclpy
        self.executor.shutdown(timeout_sec=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
        self._thread.join(timeout=5)


def wait_for(predicate, timeout: float, interval: float = 0.05):
    """Poll ``predicate`` until it returns something truthy (returned) or ``timeout``."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    return predicate()


def diag_values(arr) -> dict[str, str]:
    st = arr.status[0]
    vals = {kv.key: kv.value for kv in st.values}
    vals["_level"] = st.level
    vals["_message"] = st.message
    return vals


@dataclass
class RosSession:
    domain: int
    env: dict[str, str]
    tmp: Path
    nodes: list
    clients: list

    def start_node(self, params: dict, command=None) -> NodeProcess:
        node = NodeProcess(self.env, self.tmp, params, command)
        self.nodes.append(node)
        return node

    def client(self) -> RosClient:
        c = RosClient(self.domain)
        self.clients.append(c)
        return c


@pytest.fixture
def ros(tmp_path, monkeypatch):
    """A fresh domain and environment; every node started through it is stopped (killed if
    it will not stop) at teardown and every client context shut down."""
    domain = next_domain()
    log_dir = tmp_path / "roslog"
    log_dir.mkdir()
    env = ros_env(domain, log_dir)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    session = RosSession(domain, env, tmp_path, [], [])
    yield session
    for c in session.clients:
        c.close()
    for n in session.nodes:
        n.stop()


# ----------------------------------------------------------------------------- scenes

@dataclass
class Scene:
    image: np.ndarray          # HxWx3 uint8 RGB
    K: np.ndarray              # (3,3)
    points: np.ndarray         # (N,3) float32, cloud/map frame
    T_cam_from_cloud: np.ndarray
    source: str


def _kitchen_frame(i: int):
    """Frame i through the 7-Scenes reader (colour camera: registered depth, colour K/pose)."""
    from a2si_core.data.readers import open_reader
    from a2si_core.geometry import backproject_depth, transform_points
    seq = next(open_reader("7scenes", SHARED_DATA / "7scenes" / "redkitchen",
                           frames=[i]).sequences())
    f = seq.frames[0]
    pts_cam, _ = backproject_depth(f.load_depth(), f.K, stride=4)
    return (f.load_color(), f.K, transform_points(f.T_world_from_cam, pts_cam).astype(np.float32),
            f.T_world_from_cam)


def make_scene(frames=(0,), max_points: int = 6000, seed: int = 0) -> Scene:
    """The image of ``frames[0]`` and a cloud fused from ``frames`` (world frame, thinned to
    ``max_points``). Real redkitchen frames when ../shared/data is present, else a synthetic
    textured room rendered by point splatting."""
    rng = np.random.default_rng(seed)
    if (SHARED_DATA / "7scenes" / "redkitchen" / "seq-01").is_dir():
        parts = [_kitchen_frame(i) for i in frames]
        rgb, K, _, T_world_from_cam = parts[0]
        pts = np.concatenate([p[2] for p in parts])
        source = "7scenes"
    else:
        rgb, K, pts, T_world_from_cam = _synthetic(rng)
        source = "synthetic"
    if len(pts) > max_points:
        pts = pts[rng.choice(len(pts), max_points, replace=False)]
    from a2si_core.geometry import invert_transform
    return Scene(rgb, K, pts.astype(np.float32), invert_transform(T_world_from_cam), source)


def _synthetic(rng):
    """A 4 m box room with smooth random colours, seen from its centre."""
    from a2si_core.geometry import make_transform, project, transform_points
    h, w = 240, 320
    K = np.array([[250.0, 0, w / 2], [0, 250.0, h / 2], [0, 0, 1]])
    n = 60000
    u, v = rng.uniform(-2, 2, n), rng.uniform(-2, 2, n)
    walls = [np.stack([u, v, np.full(n, 2.0)], 1), np.stack([np.full(n, 2.0), u, v], 1),
             np.stack([np.full(n, -2.0), u, v], 1), np.stack([u, np.full(n, 1.5), v], 1)]
    pts = np.concatenate(walls)
    freq = rng.uniform(1, 4, (3, 3))
    colour = (127 + 120 * np.sin(pts @ freq)).astype(np.uint8)
    T_world_from_cam = make_transform(np.eye(3), [0.1, 0.0, -0.2])
    uv, z = project(K, transform_points(np.linalg.inv(T_world_from_cam), pts))
    ok = np.isfinite(uv).all(1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    img = np.zeros((h, w, 3), np.uint8)
    order = np.argsort(-z[ok])  # far first, near points overwrite
    px = uv[ok][order].astype(int)
    img[px[:, 1], px[:, 0]] = colour[ok][order]
    visible = pts[ok]
    return img, K, visible.astype(np.float32), T_world_from_cam
