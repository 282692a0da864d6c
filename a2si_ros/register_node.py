"""register_node: live image-to-point-cloud registration (A2SI) as a ROS 2 localization node.

The node is four modules: this one (parameters, subscriptions, inference callback,
publishing, ``main``), a2si_ros.inputs (the input callbacks and their policy),
a2si_ros.diagnostics (/diagnostics and the terminal), and the ROS-free per-image policy in
a2si_core.localizer (map, prior, tracker, acceptance gate); the parameter table is
a2si_core.node_params.

Fragment mode: Image + CameraInfo + a local PointCloud2, paired by approximate time.
Map mode: a latched map PointCloud2 plus a prior pose (topic or the last good estimate);
the map is cropped to the prior frustum, or searched coarsely when no prior exists.

Threading: a single-threaded executor runs the subscriptions, services and the diagnostics
timer, which only convert, validate and hand off; inference runs on its own thread
(a2si_ros.inference_worker, woken per synchronised set), which always takes the newest input
from a single-slot mailbox. No subscription ever waits for inference, memory is bounded by the
sync queues plus one slot, and a fast /clock under ``use_sim_time`` cannot starve inference
(it did with inference as a MultiThreadedExecutor callback). Topics, parameters, frames and
the covariance are documented in docs/ros.md.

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
import sys
import threading
import traceback
from pathlib import Path

# Before numpy (which cv2 and rclpy import too): a2si_core caps numpy's OpenBLAS pool at one
# thread and sets OpenMP's passive wait, settings that only take effect before the first import.
import a2si_core  # noqa: F401  isort: skip
import cv2
import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticStatus
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType, SetParametersResult)
from rclpy.exceptions import InvalidParameterValueException, ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn
from sensor_msgs.msg import Image

from a2si_core import localization
from a2si_core.geometry import invert_transform
from a2si_core.localizer import REGISTERED, REJECTED
from a2si_core.node_params import (PARAMETERS, SWITCH, check_value, cross_check, normalize_value,
                                    pnp_overrides)
from a2si_ros.conversions import (ConversionError, make_pose_stamped,
                                  make_pose_with_covariance, numpy_to_image, to_model_image)
from a2si_ros.diagnostics import DiagnosticsMixin
from a2si_ros.inputs import T_OPTICAL_FROM_BODY, Frame, InputsMixin
from a2si_ros.lifecycle import LifecycleMixin
from a2si_ros.map_io import MapIOMixin
from a2si_ros.sync import LATE_POSE
from a2si_ros.tf import TfMixin

__all__ = ["PARAMETERS", "T_OPTICAL_FROM_BODY", "Frame", "RegisterNode", "main"]

_F, _I, _S, _B = (ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_INTEGER,
                  ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_BOOL)


def _descriptor(name, default, text, spec, read_only) -> ParameterDescriptor:
    """The ROS descriptor of one a2si_core.node_params entry (type, range or choices)."""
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
    if spec == SWITCH:
        # on/off arrive as booleans (YAML): the node takes either type and normalises it
        d.type, d.dynamic_typing = ParameterType.PARAMETER_NOT_SET, True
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


class RegisterNode(LifecycleMixin, InputsMixin, DiagnosticsMixin, TfMixin, MapIOMixin,
                   LifecycleNode):
    """The ``register_node`` node; docs/ros.md has its topics, parameters and frames.

    A managed (lifecycle) node, nav2's way: ``configure`` loads the model, creates the
    publishers and subscribes to the latched map (so the map's index is built before
    activation); ``activate`` subscribes to the camera, clouds and priors; ``deactivate``
    unsubscribes; ``cleanup`` drops the model and the map. With ``autostart`` (default) the
    node configures and activates itself at start-up; ``autostart: false`` leaves it
    unconfigured for a lifecycle manager.

    ``inference_thread=False`` leaves inference to whoever built the node (it calls
    ``_infer``): tests step it so; the executable always runs it on its own thread.
    """

    def __init__(self, inference_thread: bool = True, **kwargs):
        super().__init__("register_node", **kwargs)
        self._inference_thread = inference_thread
        for name, (default, text, spec, ro) in PARAMETERS.items():
            self.declare_parameter(name, default, _descriptor(name, default, text, spec, ro))
        self.p = {name: normalize_value(name, self.get_parameter(name).value)
                  for name in PARAMETERS}
        for name, value in self.p.items():
            problem = check_value(name, value)
            if problem:
                raise InvalidParameterValueException(name, value, problem)
        name, problem = cross_check(self.p)
        if problem:
            raise InvalidParameterValueException(name, self.p[name], problem)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.map_mode = self.p["mode"] == "map"
        self._lock = threading.Lock()
        self.registrar = self.localizer = None
        self.lifecycle_state = "unconfigured"
        self._configure_error: BaseException | None = None
        if not self.p["autostart"]:
            self.get_logger().info("unconfigured (autostart: false): waiting for a lifecycle "
                                   "manager to configure and activate")
            return
        if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            raise self._configure_error or RuntimeError("configure failed")
        self.trigger_activate()

    # ------------------------------------------------------------------ parameters
    def _on_set_parameters(self, params) -> SetParametersResult:
        """Run-time changes: the same checks as at start-up, all or nothing."""
        new = dict(self.p)
        for prm in params:
            if prm.name in PARAMETERS:
                value = normalize_value(prm.name, prm.value)
                problem = check_value(prm.name, value)
                if problem:
                    return SetParametersResult(successful=False, reason=problem)
                new[prm.name] = value
        _, problem = cross_check(new)
        if problem:
            return SetParametersResult(successful=False, reason=problem)
        self.p = new
        if self.localizer is not None:        # configured
            self.sync.slop_ns = int(round(new["sync_slop"] * 1e9))
            if self.map_mode:
                self.dropped_frames.capacity = new["catch_up_images"]
            self._watch_busy_wait()
            self.localizer.set_params(new)
        return SetParametersResult(successful=True)

    def _build_registrar(self):
        from a2si_core.config import make_config
        from a2si_core.registrar import Registrar
        p = self.p
        pnp = pnp_overrides(p)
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


    # ------------------------------------------------------------------ inference
    def _infer(self) -> None:
        """The inference callback: the newest set in the slot, never an escaping exception."""
        # imported with the model in _build_registrar, not with this module (torch is heavy)
        from a2si_core.registrar import InputError
        # a cleanup (lifecycle) may release the localizer and publishers meanwhile: this
        # inference finishes on what it started with, and publishes nothing after it
        localizer = self.localizer
        frame = self.slot.take() if localizer is not None else None
        if frame is None:
            return
        try:
            self.busy = True
            self._process(frame)
        except InputError as exc:     # the pair's data, named by the Registrar: not a fault here
            localizer.on_failure()    # a prior that keeps failing must still end in LOST
            self._bad_input("pair", DiagnosticStatus.ERROR, f"refused by the registrar: {exc}",
                            frame.stamp_ns)
        except Exception as exc:  # the node must outlive any single bad frame
            if not self.context.ok():
                # shut down under this inference (Ctrl-C): its publish failed, and nothing
                # can be answered or is wrong with the image
                return
            localizer.on_failure()
            self.counts["errors"] += 1
            self.get_logger().error(f"registration failed: {exc}\n{traceback.format_exc()}")
            self._outcome(frame, DiagnosticStatus.ERROR, f"internal error: {exc}")
        finally:
            self.busy = False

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
            return self._undistorted(frame)
        except ConversionError as exc:
            self._bad_input("camera_info", DiagnosticStatus.ERROR, str(exc), frame.stamp_ns)
            return None


    def _process(self, frame: Frame) -> None:
        """One synchronised set: checked, undistorted, localized (a2si_core.localizer), then
        published or reported."""
        image = self._prepare(frame)
        if image is None:
            return
        prior = (None if self.map_mode else
                 self._camera_from_cloud(frame.image_frame, frame.cloud_frame, frame.stamp_ns))
        dropped = self.dropped_frames.drain()
        if self.localizer.slow_registration:
            self._catch_up([f for f in dropped if f.stamp_ns < frame.stamp_ns])
        out = self.localizer.localize(image, frame.K, frame.stamp_ns, frame.cloud,
                                      frame.cloud_frame, frame.cloud_colors, prior)
        if out.status == REGISTERED:
            self.counts["registered"] += 1      # first: the outcome diagnostic carries it
            self._answer_pose(frame, image, out, out.message)
            return
        self.counts["rejected" if out.status == REJECTED else "not_registered"] += 1
        self._outcome(frame, DiagnosticStatus.WARN, out.message, out.res, out.seconds)

    def _undistorted(self, frame: Frame) -> np.ndarray:
        """The frame's image as the model takes it, undistorted (raises ConversionError)."""
        return self.undistort(to_model_image(frame.image), frame.K, frame.D,
                              frame.distortion_model)

    def _catch_up(self, frames: list[Frame]) -> None:
        """After a slow registration, the flow follows the images dropped meanwhile, oldest
        first (``Localizer.catch_up``), until one cannot be followed. They were answered as
        dropped; with ``publish_caught_up`` their poses are published now, late."""
        for f in frames:
            try:
                image = self._undistorted(f)
                out = self.localizer.catch_up(image, f.K, f.stamp_ns)
                if out is None:
                    return
                self.counts["caught_up"] += 1   # first: a late outcome diagnostic carries it
                if self.p["publish_caught_up"]:
                    self._answer_pose(f, image, out, f"{LATE_POSE}: {out.message}")
            except Exception as exc:  # a dropped image must not cost the newest one
                self.get_logger().warn(f"catching up through a dropped image failed: {exc}")
                return

    # ------------------------------------------------------------------ publishing
    def _answer_pose(self, frame: Frame, image: np.ndarray, out, message: str) -> None:
        """An accepted ``out`` (a2si_core.localizer.Outcome) of ``frame``: its pose published,
        the pose rate ticked, its outcome diagnostic (OK, ``message``)."""
        self._publish_pose(frame, image, out.res, out.T_cam_from_cloud, out.cloud_frame)
        self.rates["pose"].tick()
        self._outcome(frame, DiagnosticStatus.OK, message, out.res, out.seconds)

    def _publish_pose(self, frame: Frame, image: np.ndarray, res, T_cam_from_cloud: np.ndarray,
                      cloud_frame: str) -> None:
        """The accepted pose ``T_cam_from_cloud`` (the localizer's: smoothed or as ``res``
        registered it), with the covariance of ``res``'s inliers at it: the camera's (or with
        ``pose_of: base`` the base's) in the cloud's frame; with ``publish_tf`` the transform
        on /tf."""
        p = self.p
        if self.pub_pose is None:          # released by a lifecycle cleanup meanwhile
            return
        frame_id = p["frame_id"] or cloud_frame
        T_cloud_from_cam = invert_transform(T_cam_from_cloud)
        inl = np.asarray(res.inliers, bool)
        try:
            cov = localization.pnp_pose_covariance(T_cam_from_cloud, frame.K,
                                                   res.pixels[inl], res.points[inl],
                                                   p["covariance_min_pixel_sigma"])
        except ValueError:
            cov = np.eye(6) * 1e6  # too few inliers to say anything: "unknown"
        base = None
        if p["pose_of"] == "base" or self.pub_tf is not None:
            base = self._base_pose(T_cloud_from_cam, cov, frame.image_frame)
        if p["pose_of"] == "base":
            pose = base            # None: no extrinsic, reported; no pose of a guessed base
        elif p["pose_convention"] == "body":
            pose = T_cloud_from_cam @ T_OPTICAL_FROM_BODY, cov
        else:
            pose = T_cloud_from_cam, cov
        if pose is not None:
            self.pub_pose.publish(make_pose_stamped(pose[0], frame_id, frame.header_stamp))
            self.pub_cov.publish(make_pose_with_covariance(pose[0], pose[1], frame_id,
                                                           frame.header_stamp))
        if self.pub_tf is not None and base is not None:
            self._broadcast(base[0], frame_id, frame.stamp_ns)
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
    """Entry point of the ``register_node`` executable: build the node and spin it on a
    single-threaded executor (inference has its own thread) until shutdown. Returns the exit status: 0 (also for Ctrl-C
    during start-up), 2 for invalid parameters."""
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
        executor = SingleThreadedExecutor()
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
            node.destroy_node()       # stops the inference thread first
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
