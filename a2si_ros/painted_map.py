"""The node's painted map: a map without colours painted from the camera's images
(``paint_map``, a2si_core/map_paint.py), published so that it outlives the run.

Every ``painted_map_period`` seconds, when more was painted since the last publication, the
painted points and their colours go out on ``painted_map_topic`` (PointCloud2 x, y, z, rgb
in the map's frame, latched: a late subscriber, ``ros2 bag record``, gets the newest). Given
as the map of a later run, it is a coloured map: the view step, the alignment to its
colours and the view search from no start work where it was painted, from any start.
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2

from a2si_ros.conversions import numpy_to_cloud

# Latched: the painted map is published seldom, and whoever subscribes later wants it.
PAINTED_MAP_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)


class PaintedMapMixin:
    """The painted map's publisher and timer (map mode; mixed into RegisterNode)."""

    def _setup_painted_map(self) -> None:
        """At configure (map mode, ``painted_map_period`` > 0): the latched publisher and the
        timer that publishes the painted map when it changed."""
        self.pub_painted = None
        self._painted_version = None        # the paint's version last published
        period = self.p["painted_map_period"]
        if not self.map_mode or period <= 0:
            return
        self.pub_painted = self.create_publisher(PointCloud2, self.p["painted_map_topic"],
                                                 PAINTED_MAP_QOS)
        self._timers.append(self.create_timer(
            period, self._guarded("painted_map", self.publish_painted_map)))

    def publish_painted_map(self) -> bool:
        """Publish the painted map if it changed since the last publication; True if it was
        published. Runs on the executor beside the inference thread's painting: the paint's
        snapshot is consistent (``MapPaint.painted_cloud``)."""
        if self.pub_painted is None:
            return False
        painted = self.localizer.painted_map()
        if painted is None or painted[3] == self._painted_version:
            return False
        points, colors, frame, version = painted
        self.pub_painted.publish(numpy_to_cloud(points, frame, self.get_clock().now().to_msg(),
                                                colors=colors))
        self._painted_version = version
        return True
