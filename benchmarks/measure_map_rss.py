"""Measure register_node's resident memory around oversized map clouds (issue 21, item 6).

Not a test (a measurement, kept out of tests/): a timing-free script that prints the node's RSS
    1. once it is ready, 2. after a good map, 3. after one answered image (the warm node: the
    first inference allocates the model's working memory), 4. after each of ``--huge`` maps
    of ``--points`` points (over ``max_cloud_points``, so each must be rejected), 5. after a
    good map again and 6. another answered image,
with the diagnostic each huge map got (its wording says whether it was refused by the header,
before decoding) and whether the node still takes maps and answers images. Run it alone,
under ``nice`` (the ROS domain id comes from A2SI_TEST_DOMAINS as in the tests, discovery
is limited to localhost and the log folder is a temporary one):

    nice -n 19 .venv/bin/python benchmarks/measure_map_rss.py --points 20000000 --huge 3

The huge map is built as raw bytes (zeros: 12-byte float32 x, y, z points at the origin), so
the publisher holds one copy of it and the node sees exactly the header it would get from a
real 20 M-point map.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

# the tests' ROS helpers (tests/_ros.py): the node process, the client, the domain ids
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from _ros import (MODEL_PARAMS, NodeProcess, RosClient, diag_values, make_scene,  # noqa: E402
                  next_domain, ros_env, rss_mb, wait_for)


def _huge_cloud(points: int, frame: str, stamp):
    from sensor_msgs.msg import PointCloud2, PointField
    msg = PointCloud2(height=1, width=points, point_step=12, row_step=12 * points,
                      is_bigendian=False, is_dense=True,
                      fields=[PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32,
                                         count=1) for i, n in enumerate("xyz")])
    msg.header.frame_id, msg.header.stamp = frame, stamp
    msg.data = bytes(12 * points)
    return msg


def _settled_rss(pid: int, seconds: float = 4.0) -> float:
    """RSS after ``seconds`` without a change of more than 2 MB (memory returned lazily)."""
    last, end = rss_mb(pid), time.monotonic() + 30.0
    stable_since = time.monotonic()
    while time.monotonic() < end:
        time.sleep(0.25)
        now = rss_mb(pid)
        if abs(now - last) > 2.0:
            stable_since, last = time.monotonic(), now
        elif time.monotonic() - stable_since >= seconds:
            break
    return rss_mb(pid)


def main(argv=None) -> int:
    """Start the node, send it the maps and images above, print its RSS after each step."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=20_000_000)
    ap.add_argument("--huge", type=int, default=3, help="oversized maps to send")
    args = ap.parse_args(argv)

    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2
    from a2si_core.geometry import invert_transform
    from a2si_ros.conversions import make_pose_stamped, numpy_to_cloud, numpy_to_image

    tmp = Path(tempfile.mkdtemp(prefix="a2si-rss-"))
    domain = next_domain()
    env = ros_env(domain, tmp)
    os.environ.update(env)
    node = NodeProcess(env, tmp, {**MODEL_PARAMS, "mode": "map", "min_inliers": 6})
    client = RosClient(domain)
    rows: list[tuple[str, float]] = []
    try:
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        pub_map = client.publisher(PointCloud2, "map_cloud", latched)
        pub_prior = client.publisher(PoseStamped, "prior_pose", 10)
        pub_img = client.publisher(Image, "image")
        pub_info = client.publisher(CameraInfo, "camera_info")
        diags = client.collect(DiagnosticArray, "/diagnostics")
        assert wait_for(lambda: diags and pub_map.get_subscription_count(), 120, 0.2), \
            node.output()[-3000:]
        rows.append(("ready", _settled_rss(node.proc.pid)))

        scene = make_scene(max_points=6000)
        h, w = scene.image.shape[:2]

        def send_map(points, what: str) -> None:
            since = time.time()
            pub_map.publish(numpy_to_cloud(points, "world", client.now_stamp()))
            ok = wait_for(lambda: [1 for t, a in list(diags) if t >= since and diag_values(a)
                                   .get("map_points") == str(len(points))], 30)
            rows.append((f"{what}: {'in use' if ok else 'NOT RECEIVED'}",
                         _settled_rss(node.proc.pid)))

        def answer_image(what: str) -> None:
            pub_prior.publish(make_pose_stamped(invert_transform(scene.T_cam_from_cloud),
                                                "world", client.now_stamp()))
            time.sleep(1.0)
            stamp = client.now_stamp()
            info = CameraInfo(width=w, height=h, distortion_model="plumb_bob")
            info.k = [float(v) for v in scene.K.reshape(-1)]
            info.header.stamp, info.header.frame_id = stamp, "camera_optical"
            pub_info.publish(info)
            pub_img.publish(numpy_to_image(scene.image, "rgb8", stamp, "camera_optical"))
            ns = stamp.sec * 10**9 + stamp.nanosec
            ok = wait_for(lambda: [1 for _, a in list(diags)
                                   if diag_values(a).get("image_stamp") == str(ns)], 90)
            rows.append((f"{what}: {'answered' if ok else 'NOT ANSWERED'}",
                         _settled_rss(node.proc.pid, 2.0)))

        send_map(scene.points, "good map")
        answer_image("image (warm-up inference)")
        for k in range(args.huge):
            since = time.time()
            t0 = time.monotonic()
            pub_map.publish(_huge_cloud(args.points, "world", client.now_stamp()))
            got = wait_for(lambda: [v for t, a in list(diags) if t >= since
                                    and "too large" in (v := diag_values(a)).get("reason", "")],
                           120, 0.1)
            reason = got[0]["reason"] if got else "NO DIAGNOSTIC"
            rows.append((f"huge map {k + 1} ({time.monotonic() - t0:.1f} s): {reason}",
                         _settled_rss(node.proc.pid)))
        send_map(scene.points[:-1], "another good map")      # one point less: seen anew
        answer_image("image after the huge maps")
    finally:
        alive = node.alive
        client.close()
        node.stop()
    base = rows[2][1] if len(rows) > 2 else rows[0][1]     # warm: model, map, one inference
    print(f"node alive at the end: {alive}; RSS relative to the warm node (row 3)")
    for label, mb in rows:
        print(f"{mb:8.1f} MB  ({mb - base:+7.1f})  {label}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
