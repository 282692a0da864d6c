"""register_node's maps beside map_topic (a2si_ros.map_io): the map it painted from a
trusted start on a map without colours comes out latched on ``painted_map_topic``, with the
image's colours, only when more was painted, and into ``painted_map_file``; ``map_file`` is
read at configure as the map, and the painted map is a coloured map for the next run."""
from __future__ import annotations

import time

import numpy as np
import pytest

from _ros import make_scene, ros, wait_for  # noqa: F401
from test_ros_lifecycle import managed  # noqa: F401 (fixture)
from test_ros_node import WORLD, Harness

rclpy = pytest.importorskip("rclpy")

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from a2si_core.geometry import invert_transform, project, transform_points  # noqa: E402
from a2si_ros.conversions import cloud_to_numpy, make_pose_stamped, numpy_to_cloud  # noqa: E402


def test_the_painted_map_is_published_with_the_images_colours(ros):
    scene = make_scene(frames=(0,), max_points=6000)
    h = Harness(ros, {"mode": "map", "trust_initial_pose": True, "painted_map_period": 0.2},
                map_mode=True)
    latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    painted = h.c.collect(PointCloud2, "painted_map", latched)
    h.pub_map.publish(numpy_to_cloud(scene.points, WORLD, h.c.now_stamp()))     # no colours
    h.pub_prior.publish(make_pose_stamped(invert_transform(scene.T_cam_from_cloud), WORLD,
                                          h.c.now_stamp()))
    assert wait_for(lambda: h.diag_with("has_prior", "True") and
                    h.diag_with("map_points", str(len(scene.points))), 30), h.node.output()[-3000:]
    ns, kind, got = h.process(scene, cloud_msg=False)
    assert kind == "pose", (kind, h.node.output()[-3000:])
    assert wait_for(lambda: painted, 10), "no painted map was published"
    msg = painted[0][1]
    assert msg.header.frame_id == WORLD
    points, colors = cloud_to_numpy(msg, with_colors=True)
    assert colors is not None and 100 < len(points) <= len(scene.points)
    # every painted point is a map point, coloured as the image is where it projects
    uv, z = project(scene.K, transform_points(scene.T_cam_from_cloud, points))
    assert (z > 0).all()
    h_img, w_img = scene.image.shape[:2]
    col = np.clip(np.round(uv[:, 0]).astype(int), 0, w_img - 1)
    row = np.clip(np.round(uv[:, 1]).astype(int), 0, h_img - 1)
    error = np.abs(colors.astype(int) - scene.image[row, col].astype(int)).mean(axis=1)
    assert np.median(error) < 25, np.median(error)
    # nothing painted since: not published again
    time.sleep(1.0)
    assert len(painted) == 1, len(painted)


def test_a_map_file_is_the_map_and_the_painted_map_is_written(managed, tmp_path):
    """In process: ``map_file`` is read at configure (no map subscription), and with
    ``painted_map_file`` the painted map is written where the next run's ``map_file`` reads
    it; a map file that cannot be read fails configure, naming it."""
    from a2si_core.map_file import read_map_file, write_map_file
    from test_ros_lifecycle import FAILURE, SUCCESS, _topics
    scene = make_scene(frames=(0,), max_points=6000)
    gray = write_map_file(tmp_path / "lidar.pcd", scene.points)
    painted = tmp_path / "painted.ply"
    node = managed(mode="map", map_file=str(gray), painted_map_file=str(painted),
                   trust_initial_pose=True)
    assert node.trigger_configure() == SUCCESS
    assert "map_cloud" not in _topics(node)
    assert len(node.localizer.map_points) == len(scene.points) and node.localizer.map_frame == "map"
    assert node.localizer.map_colors is None
    assert not node.publish_painted_map() and not painted.exists()       # nothing painted yet
    node.localizer.set_prior(scene.T_cam_from_cloud)
    out = node.localizer.localize(scene.image, scene.K, 1)
    assert "painted" in out.message, out.message
    assert node.publish_painted_map() and not node.publish_painted_map()  # once per change
    points, colors = read_map_file(painted)
    assert colors is not None and 100 < len(points) < len(scene.points)
    # the next run: the painted map is a coloured map
    again = managed(mode="map", map_file=str(painted))
    assert again.trigger_configure() == SUCCESS
    assert np.array_equal(again.localizer.map_colors, colors)
    # or the paint of the same map without colours
    carried = managed(mode="map", map_file=str(gray), map_paint_file=str(painted))
    assert carried.trigger_configure() == SUCCESS
    assert carried.localizer.map_colors is None
    assert len(carried.localizer.search_map[0]) >= len(points)
    bad = managed(mode="map", map_file=str(gray), map_paint_file=str(gray))
    assert bad.trigger_configure() == FAILURE and "has no colours" in str(bad._configure_error)
    bad = managed(mode="map", map_file=str(tmp_path / "missing.ply"))
    assert bad.trigger_configure() == FAILURE
    assert "map_file" in str(bad._configure_error) and "missing.ply" in str(bad._configure_error)
