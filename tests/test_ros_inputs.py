"""register_node inputs users have (issue 20, item 7) and what the node says (item 8), and
point colour through the node (issue 18): in process, real rclpy, a random-weight Registrar
whose ``register`` is replaced by a spy, so each test checks what reaches the model.

- colour: a cloud's / the map's ``rgb`` reaches ``Registrar.register`` row-aligned with the
  points, through the fragment, the prior-crop and the global-search paths; off with
  ``use_cloud_color: false``;
- CompressedImage on ``<image_topic>/compressed`` (``image_transport: compressed``), decoded,
  and a corrupt one refused without blinding the stream;
- ``image_rect``: K from P, no second undistortion;
- terminal: one throttled line per kind of bad input and rejection, the count of the held-back
  ones in the next, and the periodic status line.
"""
from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import pytest

from _ros import ros  # noqa: F401

rclpy = pytest.importorskip("rclpy")

from rclpy.parameter import Parameter  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from sensor_msgs.msg import CameraInfo, CompressedImage  # noqa: E402

from a2si_core.geometry import make_transform  # noqa: E402
from a2si_ros.conversions import (make_pose_stamped, ns_to_stamp, numpy_to_cloud,  # noqa: E402
                                  numpy_to_compressed_image, numpy_to_image)
from a2si_ros.register_node import RegisterNode  # noqa: E402
from a2si_ros.sync import WAIT_DROP  # noqa: E402

H, W = 120, 160
K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])
WORLD, CAM = "world", "cam"


def _scene(seed: int = 0):
    """A smooth image, a wall 3 m ahead (camera = world frame) and a colour that is a
    function of each point's position, so alignment can be checked on any subset."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W]
    image = np.stack([u * 255 // W, v * 255 // H, (u + v) % 256], 2).astype(np.uint8)
    xy = rng.uniform(-1.0, 1.0, (2000, 2))
    cloud = np.column_stack([xy, 3.0 + 0.2 * np.sin(3 * xy[:, 0])]).astype(np.float32)
    return image, cloud


IMAGE, CLOUD = _scene()


def colour_of(points: np.ndarray) -> np.ndarray:
    return (np.floor(np.abs(points) * 97.0) % 256).astype(np.uint8)


def _info(stamp, D=(), P=None) -> CameraInfo:
    msg = CameraInfo(width=W, height=H, distortion_model="plumb_bob")
    msg.k = [float(v) for v in K.reshape(-1)]
    msg.d = [float(v) for v in D]
    if P is not None:
        msg.p = [float(v) for v in np.asarray(P).reshape(-1)]
    msg.header.stamp, msg.header.frame_id = stamp, CAM
    return msg


class Node:
    """The node in this process; ``register`` records its arguments and says "not
    registered", so no inference runs."""

    def __init__(self, ros, params: dict):
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=ros.domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        overrides = [Parameter("preset", value="live")]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        # inference_thread=False: the tests read the hand-off slot themselves
        self.node = RegisterNode(inference_thread=False, context=self.ctx,
                                 parameter_overrides=overrides)
        self.calls: list[tuple[np.ndarray, np.ndarray | None]] = []

        def spy(image, K_, points, colors=None, **_):
            self.calls.append((np.asarray(points), colors))
            return SimpleNamespace(registered=False, reason="spy", num_inliers=0,
                                   inlier_ratio=0.0, timings_ms={}, pnp_iterations=0,
                                   pnp_seeding="spy")
        self.node.registrar.register = spy

    def close(self):
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)

    def now(self) -> int:
        return self.node.get_clock().now().nanoseconds

    def raw(self, kind: str, msg) -> None:
        _, (_, _, callback, _) = self.node._sized[kind]
        callback(serialize_message(msg))

    def subscription(self, msg_type):
        (sub,) = [s for s in self.node.subscriptions if s.msg_type is msg_type]
        return sub

    def frame(self, ns: int, cloud_colors=None, image_msg=None, info=None):
        """Deliver one set stamped ``ns``; the Frame handed to inference (None if dropped)."""
        self.node.slot.take()
        stamp = ns_to_stamp(ns)
        self.node._on_info(info or _info(stamp))
        if image_msg is None:
            self.raw("image", numpy_to_image(IMAGE, "rgb8", stamp, CAM))
        else:
            image_msg.header.stamp, image_msg.header.frame_id = stamp, CAM
            self.subscription(CompressedImage).callback(image_msg)
        if "cloud" in self.node._sized:
            self.raw("cloud", numpy_to_cloud(CLOUD, WORLD, stamp, colors=cloud_colors))
        return self.node.slot.take()


@pytest.fixture
def make_node(ros):
    made = []

    def make(**params) -> Node:
        n = Node(ros, params)
        made.append(n)
        return n
    yield make
    for n in made:
        n.close()


# ----------------------------------------------------------------------------- hand-off

def test_an_image_replaced_in_the_slot_is_answered_as_dropped_at_once(make_node):
    """Keep-latest drops an image a newer one replaces before inference takes it; the node
    says so for that image at once (issue 19: every image a pose or an explicit answer)."""
    n = make_node()
    sent = []
    real = n.node._publish_status
    n.node._publish_status = lambda status: sent.append(status) or real(status)
    n.node.slot.take()
    first, second = n.now(), n.now() + 1_000_000
    for ns in (first, second):
        stamp = ns_to_stamp(ns)
        n.node._on_info(_info(stamp))
        n.raw("image", numpy_to_image(IMAGE, "rgb8", stamp, CAM))
        n.raw("cloud", numpy_to_cloud(CLOUD, WORLD, stamp))
    values = [{kv.key: kv.value for kv in s.values} for s in sent]
    dropped = [v for v in values if v.get("reason", "").startswith("dropped")]
    assert [v["image_stamp"] for v in dropped] == [str(first)], values
    assert "newer image" in dropped[0]["reason"] and "inference_ms" not in dropped[0]
    assert n.node.slot.take().stamp_ns == second and n.node.slot.busy_drops == 1


def test_an_image_waiting_past_max_busy_wait_is_answered_then(make_node):
    """A camera slower than 1 / max_busy_wait: the image waiting for a busy inference gets its
    answer from the timer, not only when its successor comes; never while inference is idle
    (it is about to take it) or with max_busy_wait 0."""
    off = make_node()
    assert off.node._busy_timer is None                # off by default: no timer runs
    off.node.set_parameters([Parameter("max_busy_wait", value=0.1)])
    assert off.node._busy_timer is not None            # made when it is turned on
    n = make_node(max_busy_wait=0.1)
    sent = []
    real = n.node._publish_status
    n.node._publish_status = lambda status: sent.append(status) or real(status)
    n.node.slot.take()
    stamp_ns = n.now() - 200_000_000                  # 0.2 s old: past 0.1 s
    stamp = ns_to_stamp(stamp_ns)
    n.node._on_info(_info(stamp))
    n.raw("image", numpy_to_image(IMAGE, "rgb8", stamp, CAM))
    n.raw("cloud", numpy_to_cloud(CLOUD, WORLD, stamp))
    n.node.busy = False
    n.node._answer_waiting()                          # idle: inference takes it next
    n.node.busy = True
    n.node.set_parameters([Parameter("max_busy_wait", value=0.0)])
    n.node._answer_waiting()                          # off
    assert not sent and n.node.slot.busy_drops == 0
    n.node.set_parameters([Parameter("max_busy_wait", value=5.0)])
    n.node._answer_waiting()                          # not yet 5 s old
    assert not sent
    n.node.set_parameters([Parameter("max_busy_wait", value=0.1)])
    n.node._answer_waiting()
    values = [{kv.key: kv.value for kv in s.values} for s in sent]
    assert [v["image_stamp"] for v in values] == [str(stamp_ns)], values
    assert values[0]["reason"] == WAIT_DROP and n.node.slot.busy_drops == 1
    assert n.node.slot.take() is None


# ----------------------------------------------------------------------------- colour

def test_fragment_cloud_colour_reaches_the_model(make_node):
    n = make_node()
    frame = n.frame(n.now(), cloud_colors=colour_of(CLOUD))
    assert np.array_equal(frame.cloud_colors, colour_of(frame.cloud))
    n.node._process(frame)
    (points, colors), = n.calls
    assert np.array_equal(colors, colour_of(points)) and len(points) == len(CLOUD)
    colourless = n.frame(n.now())                  # a cloud without rgb: no colours, no error
    assert colourless is not None and colourless.cloud_colors is None


def test_use_cloud_color_false_ignores_the_colour(make_node):
    n = make_node(use_cloud_color=False)
    frame = n.frame(n.now(), cloud_colors=colour_of(CLOUD))
    n.node._process(frame)
    assert frame.cloud_colors is None and n.calls[0][1] is None


def test_map_colour_follows_the_crop_and_the_global_search(make_node):
    n = make_node(mode="map", global_crop_size=1.0, global_stride=0.5, global_max_crops=4,
                  network_search=True)
    far = np.array([[500.0, 0.0, 3.0]], np.float32)     # a far outlier, dropped with its colour
    pts = np.concatenate([CLOUD, far])
    n.raw("map", numpy_to_cloud(pts, WORLD, ns_to_stamp(n.now()), colors=colour_of(pts)))
    assert len(n.node.localizer.map_points) == len(CLOUD)
    assert np.array_equal(n.node.localizer.map_colors, colour_of(n.node.localizer.map_points))
    n.node._process(n.frame(n.now()))              # no prior: global search over crops
    assert len(n.calls) == 4
    for points, colors in n.calls:
        assert np.array_equal(colors, colour_of(points)) and len(points) < len(CLOUD)
    n.calls.clear()
    # a prior looking at the wall from 1 m further back: the frustum crop
    n.node._on_prior(make_pose_stamped(make_transform(np.eye(3), [0.0, 0.0, -1.0]), WORLD,
                                       ns_to_stamp(n.now())))
    n.node._process(n.frame(n.now()))
    (points, colors), = n.calls
    assert 50 <= len(points) <= len(CLOUD) and np.array_equal(colors, colour_of(points))


# ----------------------------------------------------------------------------- inputs

def test_compressed_image_transport(make_node):
    n = make_node(image_transport="compressed")
    sub = n.subscription(CompressedImage)
    assert sub.topic_name.endswith("/image/compressed") and "image" not in n.node._sized
    frame = n.frame(n.now(), image_msg=numpy_to_compressed_image(IMAGE, "png"))
    assert frame is not None and np.array_equal(frame.image, IMAGE)
    jpeg = n.frame(n.now(), image_msg=numpy_to_compressed_image(IMAGE, "jpeg", quality=98))
    assert np.abs(jpeg.image.astype(int) - IMAGE).mean() < 3
    broken = numpy_to_compressed_image(IMAGE, "jpeg")
    broken.data = bytes(broken.data)[:40]
    assert n.frame(n.now(), image_msg=broken) is None
    assert n.node.bad_inputs.get("image") == 1
    assert n.frame(n.now(), image_msg=numpy_to_compressed_image(IMAGE, "png")) is not None


def test_image_rect_uses_P_and_is_not_undistorted_again(make_node):
    P = np.array([[140.0, 0.0, 80.0, 0.0], [0.0, 141.0, 60.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    D = (-0.3, 0.05, 0.0, 0.0, 0.0)
    rect = make_node(image_rect=True)
    frame = rect.frame(rect.now(), info=_info(ns_to_stamp(rect.now()), D, P))
    assert np.array_equal(frame.K, P[:, :3]) and len(frame.D) == 0
    assert np.array_equal(rect.node._prepare(frame), IMAGE)
    raw = make_node()                               # the raw image is undistorted with K, D
    frame = raw.frame(raw.now(), info=_info(ns_to_stamp(raw.now()), D, P))
    assert np.array_equal(frame.K, K) and not np.array_equal(raw.node._prepare(frame), IMAGE)


# ----------------------------------------------------------------------------- terminal

def _lines(capfd, needle: str) -> list[str]:
    time.sleep(0.05)                    # rcutils writes to fd 2 from C
    return [line for line in capfd.readouterr().err.splitlines() if needle in line]


def test_bad_input_is_logged_once_per_window(make_node, capfd):
    n = make_node(log_throttle=60.0)
    capfd.readouterr()
    stamp = ns_to_stamp(n.now())
    bad = numpy_to_image(IMAGE, "rgb8", stamp, CAM)
    bad.encoding = "yuv422"
    for _ in range(3):
        n.raw("image", bad)
    (line,) = _lines(capfd, "unsupported image encoding")
    assert "image:" in line and ("WARN" in line or "ERROR" in line)
    n.raw("cloud", numpy_to_cloud(CLOUD[:3], WORLD, stamp))     # another kind: its own line
    assert len(_lines(capfd, "cloud: 3 finite points < min_cloud_points")) == 1
    n.node.set_parameters([Parameter("log_throttle", value=0.0)])
    n.raw("image", bad)
    (line,) = _lines(capfd, "unsupported image encoding")
    assert "[+2 more like it" in line


def test_rejections_are_logged_by_reason_and_status_is_reported(make_node, capfd):
    n = make_node(log_throttle=60.0, status_log_period=0.2)
    capfd.readouterr()
    for _ in range(3):                    # "not registered: spy" three times: one line
        n.node._process(n.frame(n.now()))
    assert len(_lines(capfd, "registration: not registered: spy")) == 1
    from rclpy.executors import SingleThreadedExecutor
    ex = SingleThreadedExecutor(context=n.ctx)
    ex.add_node(n.node)
    end = time.monotonic() + 0.7          # a few status periods
    try:
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
    finally:
        ex.remove_node(n.node)
        ex.shutdown()
    lines = _lines(capfd, "status: rates (Hz)")
    assert lines and "not registered 3" in lines[-1] and "last: not registered: spy" in lines[-1]
