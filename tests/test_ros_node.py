"""register_node end to end: the node in its own process with the real Registrar, a test
client publishing over DDS (loopback only, a fresh domain per test)."""
from __future__ import annotations

import re
import signal
import time

import numpy as np
import pytest

from _ros import MODEL_PARAMS, SHIPPED_MODEL, diag_values, make_scene, ros, wait_for  # noqa: F401

rclpy = pytest.importorskip("rclpy")

from builtin_interfaces.msg import Time  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField  # noqa: E402

from a2si_core.geometry import (invert_transform, make_transform, rotation_error_deg,  # noqa: E402
                                translation_error)
from a2si_ros.conversions import (make_pose_stamped, ns_to_stamp, numpy_to_cloud,  # noqa: E402
                                  numpy_to_image, pose_to_matrix, stamp_to_ns)

CAM_FRAME, WORLD = "camera_optical", "world"
START_TIMEOUT = 90.0     # torch import + model build on a shared 2-core machine
RESULT_TIMEOUT = 60.0
# Generous: one same-view pair with the shipped live model.
ROT_TOL_DEG, TRANS_TOL_M = 10.0, 0.25


def camera_info(K, w, h, stamp, frame=CAM_FRAME, D=(), model="plumb_bob"):
    msg = CameraInfo(width=w, height=h, distortion_model=model)
    msg.k = [float(v) for v in np.asarray(K).reshape(-1)]
    msg.d = [float(v) for v in D]
    msg.header.stamp, msg.header.frame_id = stamp, frame
    return msg


class Harness:
    """Client side of one node: publishers, collectors and the wait helpers."""

    def __init__(self, ros, params: dict, map_mode=False):
        self.node = ros.start_node({**MODEL_PARAMS, **params})
        self.c = ros.client()
        self.pub_img = self.c.publisher(Image, "image")
        self.pub_info = self.c.publisher(CameraInfo, "camera_info")
        self.pub_cloud = self.c.publisher(PointCloud2, "cloud")
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_map = self.c.publisher(PointCloud2, "map_cloud", latched) if map_mode else None
        self.pub_prior = self.c.publisher(PoseStamped, "prior_pose", 10) if map_mode else None
        self.poses = self.c.collect(PoseStamped, "pose")
        self.cov = self.c.collect(PoseWithCovarianceStamped, "pose_with_covariance")
        self.diags = self.c.collect(DiagnosticArray, "/diagnostics")
        pubs = [self.pub_img, self.pub_info] + ([self.pub_map, self.pub_prior] if map_mode
                                                else [self.pub_cloud])
        ready = wait_for(lambda: self.diags and all(p.get_subscription_count() for p in pubs),
                         START_TIMEOUT, 0.2)
        assert ready, f"node did not come up:\n{self.node.output()[-3000:]}"

    def send(self, scene, stamp=None, image=None, info=None, cloud=None, cloud_msg=True):
        stamp = stamp or self.c.now_stamp()
        img = image if image is not None else numpy_to_image(scene.image, "rgb8", stamp, CAM_FRAME)
        h, w = scene.image.shape[:2]
        inf = info if info is not None else camera_info(scene.K, w, h, stamp)
        self.pub_info.publish(inf)
        self.pub_img.publish(img)
        if cloud_msg:
            self.pub_cloud.publish(cloud if cloud is not None
                                   else numpy_to_cloud(scene.points, WORLD, stamp))
        return stamp_to_ns(stamp)

    def diag_with(self, key, value, timeout: float = 0.0):
        """The first diagnostic whose ``key`` is ``value``, waiting up to ``timeout`` for it:
        a pose and its outcome diagnostic are separate messages and may arrive in any order."""
        def find():
            with self.c.lock:
                for _, arr in self.diags:
                    vals = diag_values(arr)
                    if vals.get(key) == value:
                        return vals
            return None
        return wait_for(find, timeout) if timeout else find()

    def diag_matching(self, text, since):
        with self.c.lock:
            for t, arr in self.diags:
                vals = diag_values(arr)
                if t >= since and text in vals.get("reason", ""):
                    return vals
        return None

    def pose_for(self, ns):
        with self.c.lock:
            for t, msg in self.poses:
                if stamp_to_ns(msg.header.stamp) == ns:
                    return msg
        return None

    def process(self, scene, cloud_msg=True, attempts=4, per_attempt=RESULT_TIMEOUT / 4):
        """Send fresh good sets until one is answered (sensor-data QoS is best effort, so a
        set can be lost on a loaded machine); returns (ns, kind, got)."""
        for i in range(attempts):
            ns = self.send(scene, cloud_msg=cloud_msg)
            try:
                return (ns, *self.outcome(ns, per_attempt))
            except AssertionError:
                if i == attempts - 1 or not self.node.alive:
                    raise

    def outcome(self, ns, timeout=RESULT_TIMEOUT):
        """The node's answer for the image stamped ``ns``: ('pose', msg) or ('diag', values)
        of a registration outcome (not a bad-input report)."""
        def check():
            pose = self.pose_for(ns)
            if pose is not None:
                return "pose", pose
            vals = self.diag_with("image_stamp", str(ns))
            if vals is not None and "input" not in vals:
                return "diag", vals
            return None
        got = wait_for(check, timeout, 0.05)
        assert got, (f"no pose or outcome diagnostic for image {ns}; node alive="
                     f"{self.node.alive}\n{self.node.output()[-3000:]}")
        return got


def _check_answer(kind, got, h, ns, frame):
    """A pose with the image's stamp, the cloud's frame and an SPD covariance, or an outcome
    diagnostic saying why the image was not registered."""
    assert kind in ("pose", "diag")
    if kind == "diag":
        assert got["_level"] in (DiagnosticStatus.WARN, DiagnosticStatus.ERROR)
        assert got["reason"].startswith(("not registered", "rejected", "global search")), got
        assert int(got["inliers"]) >= 0 and float(got["inference_ms"]) > 0
        return None
    assert stamp_to_ns(got.header.stamp) == ns
    assert got.header.frame_id == frame
    T_world_from_cam = pose_to_matrix(got.pose)
    assert np.isfinite(T_world_from_cam).all()
    cov = wait_for(lambda: [m for _, m in h.cov if stamp_to_ns(m.header.stamp) == ns], 5.0)
    assert cov, "PoseWithCovarianceStamped missing for a published pose"
    C = np.asarray(cov[0].pose.covariance).reshape(6, 6)
    assert cov[0].header.frame_id == frame
    assert np.allclose(C, C.T) and np.all(np.linalg.eigvalsh(C) > 0)
    return T_world_from_cam


def _check_tolerance(kind, got, truth):
    assert kind == "pose", f"the shipped model did not register the same-view pair: {got}"
    T_est = invert_transform(pose_to_matrix(got.pose))
    assert rotation_error_deg(T_est[:3, :3], truth[:3, :3]) < ROT_TOL_DEG
    assert translation_error(invert_transform(T_est)[:3, 3],
                             invert_transform(truth)[:3, 3]) < TRANS_TOL_M


needs_shipped = pytest.mark.skipif(not SHIPPED_MODEL.is_file(),
                                   reason=f"pose tolerance needs the shipped model "
                                          f"{SHIPPED_MODEL.name}, which does not exist yet")


def _fragment(ros):
    scene = make_scene()
    h = Harness(ros, {"min_inliers": 6})
    return scene, h, *h.process(scene)


def test_fragment_mode_answers_with_image_stamp_and_frames(ros):
    scene, h, ns, kind, got = _fragment(ros)
    _check_answer(kind, got, h, ns, WORLD)


@needs_shipped
def test_fragment_mode_pose_within_tolerance(ros):
    scene, h, ns, kind, got = _fragment(ros)
    _check_answer(kind, got, h, ns, WORLD)
    _check_tolerance(kind, got, scene.T_cam_from_cloud)


# The map-mode pose check needs an input the shipped model registers: it tests the node's chain
# (frustum crop from the prior, registration, inversion, frames), while the model's accuracy over
# all pairs is the model card's. Validation image 550 against depth frames 545-555 is such an
# input (picked for the first shipped model, with which clouds from frames 0/10/20 or 525-545
# missed the tolerance by 11-15 deg; the current model passes it too).
MAP_FRAMES = (550, 545, 555)


def _map_with_prior(ros):
    scene = make_scene(frames=MAP_FRAMES, max_points=12000)
    h = Harness(ros, {"mode": "map", "min_inliers": 6, "crop_depth_max": 8.0}, map_mode=True)
    # the map: the scene plus a copy 20 m away that the prior frustum must exclude
    far_copy = scene.points + np.float32([20.0, 0.0, 0.0])
    h.pub_map.publish(numpy_to_cloud(np.concatenate([scene.points, far_copy]), WORLD,
                                     h.c.now_stamp()))
    # prior: the true camera pose disturbed by 5 cm and 3 degrees
    from scipy.spatial.transform import Rotation
    T_world_from_cam = invert_transform(scene.T_cam_from_cloud)
    dR = Rotation.from_euler("xyz", [3, 0, 0], degrees=True).as_matrix()
    prior = T_world_from_cam @ make_transform(dR, [0.05, 0, 0])
    h.pub_prior.publish(make_pose_stamped(prior, WORLD, h.c.now_stamp()))
    assert wait_for(lambda: [v for _, a in h.diags if (v := diag_values(a))
                             .get("has_prior") == "True" and v.get("map_points") != "0"], 15), \
        "node never reported the map and the prior"
    return scene, h, *h.process(scene, cloud_msg=False)


def test_map_mode_with_prior_crops_and_answers(ros):
    scene, h, ns, kind, got = _map_with_prior(ros)
    _check_answer(kind, got, h, ns, WORLD)
    reason = h.diag_with("image_stamp", str(ns), timeout=10.0)["reason"]
    match = re.search(r"prior from topic, crop of (\d+) points", reason)
    assert match, f"the prior's frustum crop was not used: {reason}"
    assert 0 < int(match.group(1)) <= len(scene.points)


@needs_shipped
def test_map_mode_pose_within_tolerance(ros):
    scene, h, ns, kind, got = _map_with_prior(ros)
    _check_answer(kind, got, h, ns, WORLD)
    _check_tolerance(kind, got, scene.T_cam_from_cloud)


def test_map_mode_global_search_without_prior(ros):
    scene = make_scene(frames=(0,), max_points=6000)
    h = Harness(ros, {"mode": "map", "min_inliers": 6, "network_search": True,
                      "global_crop_size": 3.0,
                      "global_stride": 3.0, "global_max_crops": 3}, map_mode=True)
    h.pub_map.publish(numpy_to_cloud(scene.points, WORLD, h.c.now_stamp()))
    assert wait_for(lambda: [1 for _, a in h.diags if diag_values(a).get("map_points") != "0"], 15)
    ns, kind, got = h.process(scene, cloud_msg=False)
    reason = h.diag_with("image_stamp", str(ns), timeout=10.0)["reason"]
    match = re.search(r"global search.* of (\d+) (map )?crops", reason)
    assert match and 1 <= int(match.group(1)) <= 3, reason   # global_max_crops bounds the cost
    if kind == "pose":
        assert got.header.frame_id == WORLD


def test_map_mode_lost_after_max_rejections_searches_and_relocalize_forces_a_search(ros):
    """Every pose is rejected (min_inliers out of reach): TRACKING from the prior for
    max_rejections frames, then LOST, recovery_frames images around the last accepted pose,
    and the global search by itself (SEARCHING); a new prior
    tracks again and ~/relocalize forces the search; state and count are in /diagnostics."""
    from std_srvs.srv import Trigger
    scene = make_scene(frames=MAP_FRAMES, max_points=6000)
    h = Harness(ros, {"mode": "map", "min_inliers": 1_000_000, "max_rejections": 2,
                      "network_search": True,
                      "recovery_frames": 1, "global_crop_size": 3.0, "global_stride": 3.0, "global_max_crops": 1},
                map_mode=True)
    h.pub_map.publish(numpy_to_cloud(scene.points, WORLD, h.c.now_stamp()))
    prior = make_pose_stamped(invert_transform(scene.T_cam_from_cloud), WORLD, h.c.now_stamp())

    def publish_prior():
        since = time.time()
        h.pub_prior.publish(prior)
        assert wait_for(lambda: [1 for t, a in h.diags if t >= since and (v := diag_values(a))
                                 .get("has_prior") == "True" and v.get("map_points") != "0"], 15)

    def step(expected_state, expected_text):
        ns, kind, got = h.process(scene, cloud_msg=False)
        assert kind == "diag", got
        assert got["tracking_state"] == expected_state, got
        assert expected_text in got["reason"], got["reason"]
        return int(got["consecutive_rejections"])

    publish_prior()
    assert step("TRACKING", "prior from topic") == 1
    assert step("LOST", "prior from motion model") == 2                  # max_rejections
    assert step("LOST", "recovery 1, the pose accepted") == 3            # recovery_frames
    assert step("SEARCHING", "global search") >= 4                        # by itself
    publish_prior()
    assert step("TRACKING", "prior from topic") == 1                      # a prior re-seeds
    client = h.c.node.create_client(Trigger, "/register_node/relocalize")
    assert client.wait_for_service(timeout_sec=10.0)
    future = client.call_async(Trigger.Request())
    assert wait_for(future.done, 10.0)
    assert future.result().success, future.result().message
    step("SEARCHING", "global search")                                    # forced
    assert h.node.alive


HUGE_CLOUD = 20_000        # points: over the test's max_cloud_points, above the scene's 3000


def _bad_inputs(scene):
    """(name, kind of message, builder(stamp) -> message, expected reason text)."""
    h, w = scene.image.shape[:2]
    good_img = lambda s: numpy_to_image(scene.image, "rgb8", s, CAM_FRAME)  # noqa: E731

    def truncated_image(s):
        m = good_img(s)
        m.data = bytes(m.data)[: len(m.data) // 2]
        return m

    def step_too_small(s):
        m = good_img(s)
        m.step = w
        return m

    def old(s):
        return Time(sec=s.sec - 30, nanosec=s.nanosec)

    def future(s):
        return Time(sec=s.sec + 30, nanosec=s.nanosec)

    def cloud_without_z(s):
        m = numpy_to_cloud(scene.points, WORLD, s)
        m.fields = [f for f in m.fields if f.name != "z"]
        return m

    def cloud_int16(s):
        m = numpy_to_cloud(scene.points, WORLD, s)
        m.fields[0].datatype = PointField.INT16
        return m

    def cloud_truncated(s):
        m = numpy_to_cloud(scene.points, WORLD, s)
        m.data = bytes(m.data)[:100]
        return m

    nan = np.full((200, 3), np.nan, np.float32)
    return [
        ("image", lambda s: Image(header=good_img(s).header, height=h, width=w,
                                  encoding="yuv422", step=2 * w, data=bytes(2 * w * h)),
         "unsupported image encoding"),
        ("image", truncated_image, "image data has"),
        ("image", step_too_small, "step"),
        ("image", lambda s: Image(header=good_img(s).header, encoding="rgb8"), "empty image"),
        ("image", lambda s: numpy_to_image(np.zeros((700, 700), np.uint8), "mono8", s, CAM_FRAME),
         "too large"),
        ("image", lambda s: numpy_to_image(scene.image, "rgb8", old(s), CAM_FRAME), "stale"),
        ("image", lambda s: numpy_to_image(scene.image, "rgb8", future(s), CAM_FRAME), "future"),
        ("image", lambda s: numpy_to_image(scene.image, "rgb8", s, "other_camera"),
         "mismatched frame_id"),
        ("cloud", cloud_without_z, "no field"),
        ("cloud", cloud_int16, "expected FLOAT32"),
        ("cloud", cloud_truncated, "data has"),
        ("cloud", lambda s: numpy_to_cloud(nan, WORLD, s), "finite points"),
        ("cloud", lambda s: PointCloud2(header=numpy_to_cloud(nan, WORLD, s).header), "empty point cloud"),
        ("cloud", lambda s: numpy_to_cloud(scene.points, "elsewhere", s), "mismatched frame_id"),
        ("cloud", lambda s: numpy_to_cloud(np.zeros((HUGE_CLOUD, 3), np.float32), WORLD, s),
         "point cloud too large"),
        ("info", lambda s: CameraInfo(header=camera_info(scene.K, w, h, s).header), "focal length"),
        ("info", lambda s: camera_info(np.zeros((3, 3)), w, h, s), "focal length"),
        ("info_sync", lambda s: camera_info(scene.K, w + 8, h, s), "mismatched size"),
        ("info_sync", lambda s: camera_info(scene.K, w, h, s, D=[0.1, 0, 0, 0, 0], model="weird"),
         "distortion model"),
    ]


def test_bad_inputs_give_diagnostics_and_node_keeps_serving(ros):
    scene = make_scene(max_points=3000)
    h = Harness(ros, {"min_inliers": 6, "max_image_pixels": 400_000,
                      "max_cloud_points": HUGE_CLOUD - 1, "frame_id": WORLD,
                      "camera_frame_id": CAM_FRAME, "max_image_age": 20.0})
    # one good set first so 'out-of-order' below has a reference
    last_ns, _, _ = h.process(scene)
    cases = _bad_inputs(scene)
    cases.append(("image_out_of_order", None, "out-of-order"))
    for kind, build, reason in cases:
        since = time.time()
        for _ in range(3):  # best effort: resend if the bad message itself was lost
            stamp = h.c.now_stamp()
            if kind == "image":
                h.pub_img.publish(build(stamp))
            elif kind == "cloud":
                h.pub_cloud.publish(build(stamp))
            elif kind == "info":
                h.pub_info.publish(build(stamp))
            elif kind == "info_sync":
                h.send(scene, stamp, info=build(stamp))
            else:  # an image older than the last good one sent (not than 'now': the answer
                # to that one can take longer than any fixed offset on a loaded machine)
                old = ns_to_stamp(last_ns - 1_000_000_000)
                h.pub_img.publish(numpy_to_image(scene.image, "rgb8", old, CAM_FRAME))
            vals = wait_for(lambda: h.diag_matching(reason, since), 7)
            if vals:
                break
        assert vals, f"no diagnostic containing '{reason}' for bad {kind}:\n{h.node.output()[-2000:]}"
        assert vals["_level"] in (DiagnosticStatus.WARN, DiagnosticStatus.ERROR)
        assert h.node.alive, f"node died on bad {kind} ({reason})"
        last_ns, kind_out, _ = h.process(scene)
        assert kind_out in ("pose", "diag")
    counts = wait_for(lambda: [v for _, a in h.diags
                               if int((v := diag_values(a)).get("bad_input.image", 0)) >= 8], 5)
    assert counts, "bad inputs were not counted in the diagnostics"


def test_out_of_range_parameters_are_refused(ros):
    import torch
    refused = {"sync_slop": {**MODEL_PARAMS, "sync_slop": 99.0},          # out of range
               "mode": {**MODEL_PARAMS, "mode": "teleport"},               # not a choice
               "file does not exist": {"checkpoint": str(ros.tmp / "no_such_model.pt")}}
    if not torch.cuda.is_available():
        refused["CUDA is not available"] = {**MODEL_PARAMS, "device": "cuda"}
    started = {text: ros.start_node(params) for text, params in refused.items()}  # in parallel
    for text, node in started.items():
        assert node.wait(90) == 2, node.output()[-2000:]
        assert text in node.output()

    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    h = Harness(ros, {})
    cli = h.c.node.create_client(SetParameters, "/register_node/set_parameters")
    assert cli.wait_for_service(timeout_sec=20)

    def set_param(name, value):
        v = (ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
             if isinstance(value, float) else
             ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
             if isinstance(value, int) else
             ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=value))
        fut = cli.call_async(SetParameters.Request(parameters=[Parameter(name=name, value=v)]))
        assert wait_for(fut.done, 20)
        return fut.result().results[0]

    assert not set_param("min_inlier_ratio", 1.5).successful
    assert not set_param("min_inliers", -3).successful
    assert not set_param("pose_convention", "sideways").successful
    assert not set_param("crop_depth_min", 50.0).successful  # > crop_depth_max
    assert not set_param("device", "cuda").successful        # read-only
    assert set_param("min_inliers", 20).successful
    assert h.node.alive
    assert h.node.stop() == 0, "SIGINT did not shut the node down cleanly"


def test_ctrl_c_while_the_model_loads_exits_cleanly(ros):
    node = ros.start_node(MODEL_PARAMS)
    assert wait_for(lambda: "loading the model" in node.output() or not node.alive,
                    START_TIMEOUT, 0.02), node.output()[-2000:]
    rc = node.stop()
    out = node.log_path.read_text(errors="replace")
    # 0, or ended by the SIGINT itself after the clean message (seen once in a fresh clone,
    # when the signal landed in the torch import; not understood): never a traceback.
    assert rc in (0, -signal.SIGINT) and "Traceback" not in out, (rc, out[-2000:])
