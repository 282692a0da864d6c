"""Maps in and out of the node beside ``map_topic``: a map read from a file at configure
(``map_file``), the paint an earlier run gave a map without colours (``map_paint_file``),
and the map painted from the camera's images (``paint_map`` on a map without
colours, a2si_core/map_paint.py) published and written so that it outlives the run.

Every ``painted_map_period`` seconds, when more was painted since the last time, the painted
points and their colours go out on ``painted_map_topic`` (PointCloud2 x, y, z, rgb in the
map's frame, latched: a late subscriber, ``ros2 bag record``, gets the newest) and, with
``painted_map_file``, into that file (PLY/PCD, written atomically); once more when the node
stops. A later run takes it back as its map (``map_file``, or on ``map_topic``): a coloured
map of what was painted, with the view step, the alignment and the search from no start;
or as the paint of the same map without colours (``map_paint_file``): the whole map's
geometry, the search on what was painted, and the painting goes on from there.
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2

from a2si_core.map_file import read_map_file, read_paint_file, write_map_file
from a2si_ros.conversions import numpy_to_cloud

# Latched: the painted map is published seldom, and whoever subscribes later wants it.
PAINTED_MAP_QOS = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)


class MapIOMixin:
    """The map file, and the painted map's publisher, file and timer (map mode; mixed into
    RegisterNode)."""

    def _load_map_file(self) -> None:
        """At configure (map mode, ``map_file`` set): the file's map is the map, in
        ``frame_id`` or else ``map_frame``; its colours unless ``use_cloud_color`` is false.
        RuntimeError naming the problem when it cannot be read or is refused (configure
        fails)."""
        path = self.p["map_file"]
        try:
            points, colors = read_map_file(path)
        except ValueError as exc:
            raise RuntimeError(f"map_file: {exc}") from None
        frame = self.p["frame_id"] or self.p["map_frame"]
        problem = self._take_map(points, colors if self.p["use_cloud_color"] else None, frame,
                                 f"map read from '{path}'")
        if problem:
            raise RuntimeError(f"map_file '{path}' refused: {problem}")

    def _load_map_paint_file(self) -> None:
        """At configure (map mode): ``map_paint_file``'s points and colours, the paint an
        earlier run gave this map without colours (``carried_paint``, put on each map that
        arrives without colours); None without the parameter. RuntimeError naming the problem
        when the file cannot be read or has no colours (configure fails)."""
        self.carried_paint = None
        path = self.p["map_paint_file"]
        if not self.map_mode or not path:
            return
        try:
            self.carried_paint = read_paint_file(path)
        except ValueError as exc:
            raise RuntimeError(f"map_paint_file: {exc}") from None

    def _setup_painted_map(self) -> None:
        """At configure (map mode, ``painted_map_period`` > 0): the latched publisher and the
        timer that publishes (and writes) the painted map when it changed."""
        self.pub_painted = None
        self._painted_version = None        # the paint's version last published
        period = self.p["painted_map_period"]
        if not self.map_mode or period <= 0:
            return
        self.pub_painted = self.create_publisher(PointCloud2, self.p["painted_map_topic"],
                                                 PAINTED_MAP_QOS)
        self._timers.append(self.create_timer(
            period, self._guarded("painted_map", self.publish_painted_map)))

    def publish_painted_map(self, publish: bool = True) -> bool:
        """Publish the painted map (unless not ``publish``: the node's end, its context gone),
        and write it to ``painted_map_file``, if it changed since the last time; True if it
        did. Runs on the executor beside the inference thread's painting: the paint's
        snapshot is consistent (``MapPaint.painted_cloud``)."""
        if self.pub_painted is None:
            return False
        painted = self.localizer.painted_map()
        if painted is None or painted[3] == self._painted_version:
            return False
        points, colors, frame, version = painted
        self._painted_version = version
        if self.p["painted_map_file"]:
            write_map_file(self.p["painted_map_file"], points, colors)
        if publish:
            self.pub_painted.publish(numpy_to_cloud(points, frame,
                                                    self.get_clock().now().to_msg(),
                                                    colors=colors))
        return True
