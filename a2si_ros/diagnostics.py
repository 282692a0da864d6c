"""register_node's diagnostics: /diagnostics statuses, bad-input counts and the terminal.

``DiagnosticsMixin`` is one part of ``RegisterNode`` (a2si_ros.register_node), kept apart
because it is one concept: what the node says about itself. It reads the node's rates,
synchroniser, slot, counts and localizer, and publishes on ``self.pub_diag``; the keys are
documented in docs/ros.md#diagnostics.
"""
from __future__ import annotations

import re
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from a2si_core import acceptance


class DiagnosticsMixin:
    """Statuses on /diagnostics (every event at once, and periodically) and throttled
    terminal lines, for ``RegisterNode``."""

    def _status(self, level, message: str, extra: dict | None = None) -> DiagnosticStatus:
        """One DiagnosticStatus: ``extra`` plus the rates, drops, counts and tracking state."""
        values = {"mode": self.p["mode"], "event": message}
        values.update(extra or {})
        values.update({f"rate_{k}_hz": f"{m.rate():.2f}" for k, m in self.rates.items()})
        values.update({f"dropped.{k}": str(v) for k, v in self.sync.drop_counts().items()})
        values["dropped.busy"] = str(self.slot.busy_drops)
        values["sync_pending"] = str(self.sync.pending())
        values["tf"] = self.tf_problem or "ok"
        values["lifecycle_state"] = self.lifecycle_state
        if self.map_mode:
            tracker = self.localizer.tracker
            values["tracking_state"] = tracker.state.value
            values["consecutive_rejections"] = str(tracker.consecutive_rejections)
        with self._lock:
            values.update({f"bad_input.{k}": str(v) for k, v in sorted(self.bad_inputs.items())})
            values.update({k: str(v) for k, v in self.counts.items()})
        # diagnostic_updater's "<node>: <task>" naming, with the namespace, so two nodes
        # (cam0/register_node, cam1/register_node) never share a status name
        name = f"{self.get_fully_qualified_name().lstrip('/')}: localization"
        return DiagnosticStatus(level=level, name=name, message=message,
                                hardware_id=self.get_fully_qualified_name(),
                                values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])

    def _publish_status(self, status: DiagnosticStatus) -> None:
        """Publish one status on /diagnostics, stamped with the node clock (nothing once a
        lifecycle cleanup released the publisher)."""
        if self.pub_diag is None:
            return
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

    def _outcome(self, frame, level, message: str, res=None, t_infer=0.0) -> None:
        """The outcome diagnostic of one image (and its terminal line when it is a WARN)."""
        latency = (self.get_clock().now().nanoseconds - frame.stamp_ns) * 1e-6
        self.last = {"level": level, "message": message,
                     "inliers": acceptance.pose_inliers(res) if res is not None else 0,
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

    def _log_event(self, level, kind: str, message: str) -> None:
        """A terminal line for a problem, at most one per ``log_throttle`` seconds for each
        kind of it, so a pip install without ``ros2 topic echo /diagnostics`` still says what
        goes wrong without flooding. The kind is ``kind`` plus the message with its numbers
        and its parenthesised details blanked ("9 inliers < min_inliers 20" and "12 inliers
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
        """The periodic status (every ``diagnostics_period``): the last outcome and the state."""
        last, loc = self.last, self.localizer
        extra = {"reason": last["message"], "inliers": last["inliers"],
                 "inlier_ratio": f"{last['inlier_ratio']:.3f}",
                 "inference_ms": f"{last['inference_ms']:.1f}",
                 "latency_ms": f"{last['latency_ms']:.1f}",
                 "map_points": 0 if loc.map_points is None else len(loc.map_points),
                 "has_prior": loc.has_prior()}
        self._publish_status(self._status(last["level"], last["message"], extra))

