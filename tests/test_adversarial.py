"""Adversarial inputs (issue 21): each bad input gets a clear message, leaves nothing
half-written and never stops the next good input from being served.

- node (in process, real rclpy and a random-weight Registrar; diagnostics are captured where
  they are published): future, stale and jumped-back stamps on every stream, messages over the
  size limit by their header (never decoded), priors and maps far from any place, degenerate
  images and clouds; after each one a fresh good set still reaches inference;
- Registrar: the guided step is held to ``min_inliers``, degenerate clouds are unregistered
  with their own reason, far outliers are dropped, coordinates beyond float32's reach refused;
- checkpoints: malformed, non-finite, hostile or code-carrying files are a ValueError (exit 2
  from the node and a2si-eval) that never suggests ``weights_only=False``;
- metrics: a NaN oracle pose is "no oracle pose";
- bags and synthetic scenes: a SIGKILLed render or conversion leaves nothing a rerun trusts,
  and the rerun removes what the dead process left.
"""
from __future__ import annotations

import copy
import dataclasses
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from _bags import write_tiny_7scenes
from _ros import REPO, ros, wait_for  # noqa: F401

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticStatus  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField  # noqa: E402

import a2si_core.pose_solver as pose_solver_mod  # noqa: E402
import a2si_core.registrar as registrar_mod  # noqa: E402
import a2si_ros.inputs as node_mod  # noqa: E402  (the input callbacks' module)
from a2si_core import metrics  # noqa: E402
from a2si_core.checkpoint import load_checkpoint, load_model, save_checkpoint  # noqa: E402
from a2si_core.config import make_config  # noqa: E402
from a2si_core.data import synthetic  # noqa: E402
from a2si_core.data.readers import SEVEN_SCENES_K  # noqa: E402
from a2si_core.geometry import make_transform, project, transform_points  # noqa: E402
from a2si_core.model.a2si import Correspondences  # noqa: E402
from a2si_core.model.matching import CoarseMatches  # noqa: E402
from a2si_core.registrar import InputError, Registrar  # noqa: E402
from a2si_ros.conversions import (make_pose_stamped, ns_to_stamp, numpy_to_cloud,  # noqa: E402
                                  numpy_to_image)
from a2si_ros.register_node import Frame, RegisterNode  # noqa: E402
from bags import convert  # noqa: E402
from bags.replay import read_frames  # noqa: E402

H, W = 120, 160
K = np.array([[150.0, 0.0, 79.5], [0.0, 150.0, 59.5], [0.0, 0.0, 1.0]])
WORLD, CAM = "world", "cam"
SECOND = 1_000_000_000


pytestmark = pytest.mark.usefixtures("one_torch_thread")   # tests/conftest.py


def _scene(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A textured image and a 2 m x 2 m wall 3 m in front of the camera (camera frame)."""
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 255, (H, W, 3), np.uint8)
    xy = rng.uniform(-1.0, 1.0, (2000, 2))
    cloud = np.column_stack([xy, 3.0 + 0.2 * np.sin(3 * xy[:, 0])]).astype(np.float32)
    return image, cloud


IMAGE, CLOUD = _scene()


# ----------------------------------------------------------------------------- node harness

class InProcessNode:
    """The node built in this process; every diagnostic it publishes is also kept here."""

    def __init__(self, ros, params: dict):
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=ros.domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        overrides = [Parameter("preset", value="live")]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        # inference_thread=False: the tests step inference themselves (node._infer)
        self.node = RegisterNode(inference_thread=False, context=self.ctx,
                                 parameter_overrides=overrides)
        self.statuses: list[DiagnosticStatus] = []
        publish = self.node._publish_status

        def keep(status):
            self.statuses.append(status)
            publish(status)
        self.node._publish_status = keep

    def close(self):
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)

    def now(self) -> int:
        return self.node.get_clock().now().nanoseconds

    def reasons(self, since: int = 0) -> list[str]:
        return [{kv.key: kv.value for kv in s.values}.get("reason", s.message)
                for s in self.statuses[since:]]

    def raw(self, kind: str, msg) -> None:
        """Deliver ``msg`` serialized, as DDS hands it to the raw subscription of ``kind``."""
        _, (_, _, callback, _) = self.node._sized[kind]
        callback(serialize_message(msg))

    def good_set(self, ns: int) -> Frame | None:
        """Image, CameraInfo and cloud stamped ``ns``: the Frame they make, None if dropped."""
        self.node.slot.take()
        stamp = ns_to_stamp(ns)
        self.node._on_info(_info(stamp))
        self.raw("image", numpy_to_image(IMAGE, "rgb8", stamp, CAM))
        if "cloud" in self.node._sized:
            self.raw("cloud", numpy_to_cloud(CLOUD, WORLD, stamp))
        return self.node.slot.take()


def _info(stamp) -> CameraInfo:
    msg = CameraInfo(width=W, height=H, distortion_model="plumb_bob")
    msg.k = [float(v) for v in K.reshape(-1)]
    msg.header.stamp, msg.header.frame_id = stamp, CAM
    return msg


@pytest.fixture
def make_node(ros):
    made = []

    def make(**params) -> InProcessNode:
        n = InProcessNode(ros, params)
        made.append(n)
        return n
    yield make
    for n in made:
        n.close()


def _served_after(n: InProcessNode) -> None:
    """The node still hands a fresh good set to inference."""
    ns = n.now()
    frame = n.good_set(ns)
    assert frame is not None and frame.stamp_ns == ns, n.reasons()[-3:]


# ----------------------------------------------------------------------------- node: stamps

def test_far_future_cloud_is_refused_and_does_not_blind_the_stream(make_node):
    n = make_node()
    far = ns_to_stamp(n.now() + 10**6 * SECOND)
    n.raw("cloud", numpy_to_cloud(CLOUD, WORLD, far))
    assert any("in the future" in r and "max_future_stamp" in r for r in n.reasons()), n.reasons()
    assert n.node.last_received["cloud"] == -1, "a future stamp became the order reference"
    mark = len(n.statuses)
    _served_after(n)
    assert not [r for r in n.reasons(mark) if "out-of-order" in r]


def test_far_future_camera_info_gets_a_diagnostic(make_node):
    n = make_node()
    n.node._on_info(_info(ns_to_stamp(n.now() + 10**6 * SECOND)))
    assert any(r.startswith("stamp") and "future" in r for r in n.reasons()), n.reasons()
    _served_after(n)


def test_image_slightly_in_the_future_does_not_hold_back_the_next(make_node):
    n = make_node()        # max_image_age 1 s: +0.9 s passed the old check and set the order
    n.raw("image", numpy_to_image(IMAGE, "rgb8", ns_to_stamp(n.now() + int(0.9 * SECOND)), CAM))
    assert any(re.match(r"stamp 0\.[5-9]\d s in the future", r) for r in n.reasons()), n.reasons()
    _served_after(n)


def test_stale_cloud_is_refused(make_node):
    n = make_node()
    n.raw("cloud", numpy_to_cloud(CLOUD, WORLD, ns_to_stamp(n.now() - 30 * SECOND)))
    assert any(r.startswith("stale") for r in n.reasons()), n.reasons()
    _served_after(n)


def test_stream_clock_jumping_back_restarts_the_order(make_node):
    """A bag replayed again (max_image_age 0, as a player without /clock needs): the second pass
    is served, with the jump check reset, instead of being 'out-of-order' for ever."""
    n = make_node(max_image_age=0.0)
    first = 1_700_000_100 * SECOND
    assert n.good_set(first) is not None
    n.node.localizer.accepted = (first, np.eye(4), WORLD)
    again = first - 100 * SECOND
    frame = n.good_set(again)
    assert frame is not None and frame.stamp_ns == again, n.reasons()[-3:]
    assert any("jumped back 100.00 s" in r for r in n.reasons())
    assert n.node.localizer.accepted is None and n.node.counts["stream_restarts"] == 1
    # a small reordering is still out-of-order, not a restart
    n.node._on_info(_info(ns_to_stamp(again - SECOND // 2)))
    assert "out-of-order" in n.reasons()[-1]


# ----------------------------------------------------------------------------- node: sizes

def _header_only_cloud(points: int, stamp) -> PointCloud2:
    """A PointCloud2 whose header claims ``points`` points but carries no data: the size check
    must act on the header alone (a real 20 M-point map is 240 MB; benchmarks/measure_map_rss.py
    measures the node's memory with one)."""
    return PointCloud2(height=1, width=points, point_step=12, row_step=12 * points,
                       fields=[PointField(name=c, offset=4 * i, datatype=PointField.FLOAT32,
                                          count=1) for i, c in enumerate("xyz")],
                       header=numpy_to_cloud(CLOUD[:1], WORLD, stamp).header)


def _never_called(*_a, **_k):
    raise AssertionError("an oversized message was decoded")


def test_oversized_map_is_refused_by_its_header_before_decoding(make_node, monkeypatch):
    n = make_node(mode="map")
    monkeypatch.setattr(node_mod, "deserialize_message", _never_called)
    monkeypatch.setattr(node_mod, "cloud_to_numpy", _never_called)
    old_sub = n.node._sized["map"][0]
    n.raw("map", _header_only_cloud(20_000_000, ns_to_stamp(n.now())))
    (reason,) = [r for r in n.reasons() if "too large" in r]
    assert "by its header" in reason and "20000000 points" in reason and "not decoded" in reason
    # the subscription was recreated (DDS frees the buffer it grew) and is no longer latched,
    # so the same oversized map is not handed over again
    new_sub, (_, _, _, qos) = n.node._sized["map"]
    assert new_sub is not old_sub and qos.durability == DurabilityPolicy.VOLATILE
    monkeypatch.undo()
    n.raw("map", numpy_to_cloud(CLOUD, WORLD, ns_to_stamp(n.now())))
    assert n.node.localizer.map_points is not None and len(n.node.localizer.map_points) == len(CLOUD)


def test_oversized_cloud_and_image_are_refused_by_their_header(make_node, monkeypatch):
    n = make_node(max_image_pixels=W * H, max_cloud_points=len(CLOUD))
    monkeypatch.setattr(node_mod, "deserialize_message", _never_called)
    stamp = ns_to_stamp(n.now())
    n.raw("cloud", _header_only_cloud(len(CLOUD) + 1, stamp))
    n.raw("image", Image(header=_info(stamp).header, height=H + 1, width=W, encoding="rgb8"))
    too_large = [r for r in n.reasons() if "too large by its header" in r]
    assert len(too_large) == 2 and f"{W}x{H + 1}" in too_large[1]
    monkeypatch.undo()
    _served_after(n)


def test_prior_far_from_any_place_is_refused(make_node):
    n = make_node(mode="map")
    prior = make_pose_stamped(make_transform(np.eye(3), [1e300, 0.0, 0.0]), WORLD,
                              ns_to_stamp(n.now()))
    n.node._on_prior(prior)
    assert n.node.localizer.prior is None and any("prior position 1e+300 m" in r for r in n.reasons())
    n.node._on_prior(make_pose_stamped(np.eye(4), WORLD, ns_to_stamp(n.now())))
    assert n.node.localizer.prior is not None


def test_map_far_outlier_is_dropped_and_a_far_map_refused(make_node):
    n = make_node(mode="map")
    stray = np.concatenate([CLOUD, np.float32([[1e6, 0.0, 0.0]])])
    n.raw("map", numpy_to_cloud(stray, WORLD, ns_to_stamp(n.now())))
    assert len(n.node.localizer.map_points) == len(CLOUD) and np.abs(n.node.localizer.map_points).max() < 10
    n.raw("map", numpy_to_cloud(CLOUD + np.float32([2e5, 0, 0]), WORLD, ns_to_stamp(n.now())))
    assert any("map coordinates reach" in r and "local frame" in r for r in n.reasons())
    assert len(n.node.localizer.map_points) == len(CLOUD)                 # the good map is kept


def test_map_too_spread_for_a_dense_grid_is_searched_over_its_occupied_cells(make_node):
    """Two halves 90 km apart (neither an outlier): a dense grid of crop centres would have
    1e14 of them; the search visits the occupied cells only, at most global_max_crops
    registrations. A stride too fine for the bounded counter is an outcome naming it."""
    n = make_node(mode="map", global_max_crops=2, network_search=True)
    spread = np.concatenate([CLOUD, CLOUD + np.float32([9e4, 9e4, 9e4])])
    n.raw("map", numpy_to_cloud(spread, WORLD, ns_to_stamp(n.now())))
    assert len(n.node.localizer.map_points) == len(spread)
    mark = len(n.statuses)
    n.node.slot.put(_frame(n, None))
    n.node._infer()
    assert any(re.search(r"global search.* of 2 (map )?crops", r) for r in n.reasons(mark)), \
        n.reasons(mark)
    assert n.node.counts["errors"] == 0

    assert n.node.set_parameters([Parameter("global_stride", value=0.05)])[0].successful
    mark = len(n.statuses)
    n.node.slot.put(_frame(n, None))
    n.node._infer()
    assert any("global search impossible" in r and "stride 0.05" in r
               for r in n.reasons(mark)), n.reasons(mark)
    assert n.node.counts["errors"] == 0


def test_image_below_the_patch_grid_is_refused_on_arrival(make_node):
    n = make_node()
    tiny = np.zeros((8, 8, 3), np.uint8)
    n.raw("image", numpy_to_image(tiny, "rgb8", ns_to_stamp(n.now()), CAM))
    assert any("8x8 is smaller than the model's coarse patch grid" in r for r in n.reasons())
    _served_after(n)


def _frame(n: InProcessNode, cloud: np.ndarray) -> Frame:
    ns = n.now()
    return Frame(ns, ns_to_stamp(ns), IMAGE, CAM, K, np.zeros(0), "plumb_bob", (W, H), CAM,
                 cloud, WORLD)


def test_degenerate_clouds_reach_inference_as_outcomes_not_internal_errors(make_node):
    n = make_node()
    for cloud, expected in ((CLOUD[:1], "not registered: cloud too small for the point backbone"),
                            (CLOUD + np.float32([2e5, 0, 0]), "refused by the registrar: cloud "
                                                              "coordinates reach")):
        mark = len(n.statuses)
        n.node.slot.put(_frame(n, cloud))
        n.node._infer()
        reasons = n.reasons(mark)
        assert any(expected in r for r in reasons), reasons
        assert not any("internal error" in r for r in reasons)
    assert n.node.counts["errors"] == 0
    _served_after(n)


def test_shutdown_under_an_inference_ends_it_quietly(make_node, monkeypatch):
    n = make_node()
    n.node.slot.put(_frame(n, CLOUD))

    def shut_down_then_fail(frame):     # Ctrl-C while the image is in inference
        rclpy.try_shutdown(context=n.ctx)
        raise RuntimeError("Failed to publish: publisher's context is invalid")
    monkeypatch.setattr(n.node, "_process", shut_down_then_fail)
    mark = len(n.statuses)
    n.node._infer()                     # before the fix, its error report raised again here
    assert n.node.counts["errors"] == 0 and n.statuses[mark:] == []


# ----------------------------------------------------------------------------- Registrar

@pytest.fixture(scope="module")
def live():
    return Registrar.from_config(make_config("live", "M8"))


def _oracle(reg: Registrar, T: np.ndarray, K_net: np.ndarray):
    """A stand-in for the model's matcher: the fine points' true projections (PnP registers)."""
    h, w = reg.cfg.image_size

    def match(outputs, cfg=None):
        pts = outputs.pcd_points_f.double().numpy()
        uv, z = project(K_net, transform_points(T, pts))
        ok = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        idx = torch.from_numpy(np.nonzero(ok)[0])
        empty = torch.zeros(0, dtype=torch.long)
        return Correspondences(torch.from_numpy(uv[ok]).float(), outputs.pcd_points_f[idx], idx,
                               idx, torch.ones(len(idx)), torch.zeros(len(idx), dtype=torch.long),
                               CoarseMatches(empty, empty, torch.zeros(0)))
    return match


def test_guided_step_is_held_to_min_inliers(monkeypatch):
    """PnP registers the oracle matches; a guided step that walks the pose 2 m away leaves
    (almost) no inlier: that is not registered, whatever the guided step believed."""
    cfg = make_config("live", "M8")
    cfg = dataclasses.replace(cfg, pnp=dataclasses.replace(cfg.pnp, guided=True))
    reg = Registrar.from_config(cfg)
    h, w = cfg.image_size
    sx, sy = w / W, h / H
    K_net = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]]) @ K
    monkeypatch.setattr(reg.model, "match", _oracle(reg, np.eye(4), K_net))
    monkeypatch.setattr(pose_solver_mod, "refine_pose_guided",
                        lambda T, *a, **k: (make_transform(np.eye(3), [2.0, 0, 0]) @ T, 50))
    res = reg.register(IMAGE, K, CLOUD)
    assert not res.registered and np.array_equal(res.T_cam_from_cloud, np.eye(4))
    assert "after guided re-matching" in res.reason and res.num_inliers < cfg.pnp.min_inliers
    monkeypatch.setattr(pose_solver_mod, "refine_pose_guided", lambda T, *a, **k: (T, 50))
    assert reg.register(IMAGE, K, CLOUD).registered           # the same pose kept: registered


@pytest.mark.parametrize("name,cloud", [
    ("one point", CLOUD[:1]),
    ("one voxel", CLOUD[:1] + np.random.default_rng(1).normal(0, 1e-4, (50, 3)).astype(np.float32)),
], ids=["one-point", "one-voxel"])
def test_degenerate_cloud_is_an_unregistered_result(live, name, cloud):
    res = live.register(IMAGE, K, cloud)
    assert not res.registered and "cloud too small for the point backbone" in res.reason, name
    assert len(res.pixels) == 0 and res.num_inliers == 0 and "total" in res.timings_ms


def test_one_far_point_is_dropped_not_the_cloud(live, monkeypatch):
    seen = []
    real = registrar_mod._timed_pyramid
    monkeypatch.setattr(registrar_mod, "_timed_pyramid",
                        lambda pts, *rest: (seen.append(pts), real(pts, *rest))[1])
    for far in (1e6, 1e30):
        res = live.register(IMAGE, K, np.concatenate([CLOUD, np.float32([[far, 0.0, 0.0]])]))
        assert res.num_outlier_points == 1
        assert len(seen[-1]) == len(CLOUD) and np.abs(seen[-1]).max() < 10


def test_cloud_beyond_float32_reach_and_tiny_image_are_input_errors(live):
    with pytest.raises(InputError, match="coordinates reach 2e\\+05 m.*local frame"):
        live.register(IMAGE, K, CLOUD + np.float32([2e5, 0, 0]))
    with pytest.raises(InputError, match="smaller than the coarse patch grid"):
        live.register(np.zeros((8, 8, 3), np.uint8), K, CLOUD)
    assert issubclass(InputError, ValueError)                   # the documented contract


# ----------------------------------------------------------------------------- checkpoints

@pytest.fixture(scope="module")
def good_checkpoint(tmp_path_factory) -> Path:
    cfg = make_config("live", "M8")
    return save_checkpoint(tmp_path_factory.mktemp("ckpt") / "good.pt",
                           Registrar.from_config(cfg).model, cfg)


def _variant(src: Path, dst: Path, change) -> Path:
    payload = copy.deepcopy(torch.load(src, weights_only=True))
    change(payload)
    torch.save(payload, dst)
    return dst


def _first_float(state: dict) -> str:
    return next(k for k, v in state.items() if v.is_floating_point())


class _RunsCode:
    """Unpickling this runs os.system: what a hostile checkpoint would carry."""

    def __reduce__(self):
        return os.system, ("echo this-must-never-run",)


MALFORMED = {
    "no config": (lambda p: p.pop("config"), "has no 'config' entry"),
    "config a string": (lambda p: p.__setitem__("config", "live"), "'config' is a str"),
    "state_dict a list": (lambda p: p.__setitem__("state_dict", list(p["state_dict"].values())),
                          "'state_dict' is a list"),
    "config with an unknown key": (lambda p: p["config"].__setitem__("colour", 3),
                                   "unknown config key 'colour'"),
    "config of the wrong type": (lambda p: p["config"]["interaction"].__setitem__("d_model", "x"),
                                 "does not build a model"),
    "a weight of the wrong shape": (
        lambda p: p["state_dict"].__setitem__(_first_float(p["state_dict"]), torch.zeros(3)),
        "do not have the shape"),
    # asks for a 131072-wide interaction (tens of GB): refused on the meta build, unallocated
    "hostile config": (lambda p: p["config"]["interaction"].__setitem__("d_model", 1 << 17),
                       "do not have the shape"),
    "NaN weights": (lambda p: p["state_dict"][_first_float(p["state_dict"])].view(-1)
                    .__setitem__(0, float("nan")), "not finite"),
    "a tensor that is not a tensor": (
        lambda p: p["state_dict"].__setitem__(_first_float(p["state_dict"]), [1.0, 2.0]),
        "not named dense tensors"),
    "code in the pickle": (lambda p: p.__setitem__("metadata", {"x": _RunsCode()}),
                           "pickled 'posix.system'"),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_checkpoint_is_a_value_error_without_unsafe_advice(good_checkpoint, tmp_path,
                                                                     name):
    change, message = MALFORMED[name]
    path = _variant(good_checkpoint, tmp_path / "bad.pt", change)
    t0 = time.monotonic()
    with pytest.raises(ValueError) as err:
        Registrar.from_checkpoint(path)
    text = str(err.value)
    assert message in text and str(path) in text, text
    assert "weights_only" not in text and "add_safe_globals" not in text
    assert err.value.__cause__ is None or "weights_only" not in str(err.value.__cause__)
    assert time.monotonic() - t0 < 30            # nothing of the hostile size was allocated


def test_checkpoint_errors_exit_2_from_the_cli_tools(good_checkpoint, tmp_path, capsys, ros):
    from a2si_core.train.evaluate import main as eval_main
    nan = _variant(good_checkpoint, tmp_path / "nan.pt", MALFORMED["NaN weights"][0])
    assert eval_main(["--dataset", "7scenes", "--root", str(tmp_path), "--checkpoint",
                      str(nan), "--json", str(tmp_path / "out.json"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "not finite" in err and "Traceback" not in err
    evil = _variant(good_checkpoint, tmp_path / "evil.pt", MALFORMED["code in the pickle"][0])
    node = ros.start_node({"checkpoint": str(evil)})
    assert node.wait(120) == 2, node.output()[-2000:]
    out = node.output()
    assert "posix.system" in out and "weights_only" not in out and "Traceback" not in out
    assert "this-must-never-run" not in out


def test_a_good_checkpoint_still_loads(good_checkpoint):
    model, ckpt = load_model(good_checkpoint)
    assert ckpt.config == make_config("live", "M8") and not model.training
    assert load_checkpoint(good_checkpoint).metadata["dtype"] == "float32"


# ----------------------------------------------------------------------------- metrics

def test_nan_oracle_pose_is_no_oracle_pose(monkeypatch):
    rng = np.random.default_rng(0)
    T_gt = make_transform(np.eye(3), [0.0, 0.0, 0.0])
    depth = np.full((H, W), 3.0)
    vs, us = rng.uniform(0, H - 1, 200), rng.uniform(0, W - 1, 200)
    pix = np.stack([us, vs], 1)
    pts = np.stack([(us - K[0, 2]) * 3.0 / K[0, 0], (vs - K[1, 2]) * 3.0 / K[1, 1],
                    np.full(200, 3.0)], 1)
    nan = (np.full((3, 1), np.nan), np.full((3, 1), np.nan))
    monkeypatch.setattr(metrics.cv2, "solvePnPRefineLM", lambda *a, **k: nan)
    rec = metrics.evaluate_pair("s", "p", T_gt, pts, T_est=T_gt, pixels=pix, corr_points=pts,
                                depth=depth, K=K)
    assert rec["ORR"] == 0.0 and np.isinf(rec["oracle_RMSE"]) and rec["RR"] == 1.0


# ----------------------------------------------------------------------------- bags, synthetic

def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def test_killed_synthetic_render_leaves_nothing_a_rerun_trusts(tmp_path):
    root, bag = tmp_path / "room", tmp_path / "bag"
    cmd = [sys.executable, "-m", "bags.convert", "--dataset", "synthetic", "--root", str(root),
           "--out", str(bag), "--clouds", "map", "--stride", "1", "--synth-frames", "60",
           "--no-progress"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        rendered = wait_for(lambda: list(tmp_path.glob(".room.partial-*/synth/"
                                                       ".seq-01.partial-*/frame-000001.pose.txt")),
                            120, 0.05)
        assert rendered, proc.stderr.read().decode() if proc.poll() is not None else "no frame"
    finally:
        proc.send_signal(signal.SIGKILL)                  # no cleanup runs, as with `kill -9`
        proc.wait()
    assert not root.exists() and not bag.exists()         # nothing under a final name
    assert list(tmp_path.glob(".room.partial-*"))
    # the same command again (fewer frames, for time) renders afresh, removes the dead partial
    convert.convert("synthetic", root, bag, clouds="map", stride=1, synth_frames=2,
                    progress=False)
    frames = list(read_frames(bag))
    assert len(frames) == 2
    np.testing.assert_array_equal(frames[0].K, SEVEN_SCENES_K)   # not the 7-Scenes colour default
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag", "room"]
    assert synthetic.incomplete_sequences(root) == []


def test_synthetic_root_without_completion_marker_is_refused(tmp_path):
    root = tmp_path / "room"
    synthetic.make_scene(root, frames=1)
    seq = root / "synth" / "seq-01"
    assert (seq / synthetic.COMPLETE_MARKER).is_file()
    (seq / synthetic.COMPLETE_MARKER).unlink()       # as an interrupted or pre-marker render
    with pytest.raises(ValueError, match="without a completion marker.*synth/seq-01"):
        convert.convert("synthetic", root, tmp_path / "bag", clouds="map", stride=1,
                        progress=False)
    r = subprocess.run([sys.executable, "-m", "bags.convert", "--dataset", "synthetic", "--root",
                        str(root), "--out", str(tmp_path / "bag"), "--clouds", "map",
                        "--no-progress"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "completion marker" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "bag").exists()


def test_stale_bag_partials_are_removed_live_ones_kept(tmp_path):
    data = tmp_path / "data"
    write_tiny_7scenes(data, num_frames=26)
    out = tmp_path / "bag"
    dead = tmp_path / f".bag.partial-{_dead_pid()}-x1"
    old_style = tmp_path / ".bag.partial-ab12cd34"          # before partials named their pid
    live = tmp_path / f".bag.partial-{os.getppid()}-x2"
    for d in (dead, old_style, live):
        (d / "bag").mkdir(parents=True)
    convert.convert("7scenes", data, out, stride=5, progress=False)
    assert out.is_dir() and live.is_dir() and not dead.exists() and not old_style.exists()
