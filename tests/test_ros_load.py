"""Load: 640x480 images + CameraInfo at 30 Hz and clouds at 10 Hz for 60 s into the running
node. It must stay alive, keep its memory bounded, report its drops, and answer with the
latency of keep-latest processing (no backlog), not of a growing queue."""
from __future__ import annotations

import time

import numpy as np
import pytest

from _ros import MODEL_PARAMS, diag_values, make_scene, ros, rss_mb, wait_for  # noqa: F401

pytest.importorskip("rclpy")
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image, PointCloud2  # noqa: E402

from a2si_ros.conversions import ns_to_stamp, numpy_to_cloud, numpy_to_image  # noqa: E402

DURATION_S = 60.0
IMAGE_HZ, CLOUD_EVERY = 30.0, 3
RSS_GROWTH_MB = 300.0     # after warm-up; a leak of one image per frame would be ~1.6 GB
SLACK_S = 1.5             # shared 2-core machine: scheduling, DDS, GIL


def test_load_30hz_images_10hz_clouds(ros):
    scene = make_scene(max_points=5000)
    node = ros.start_node({**MODEL_PARAMS, "min_inliers": 6, "sync_slop": 0.01,
                           "max_image_age": 3.0, "diagnostics_period": 0.5})
    c = ros.client()
    pub_img, pub_info = c.publisher(Image, "image"), c.publisher(CameraInfo, "camera_info")
    pub_cloud = c.publisher(PointCloud2, "cloud")
    diags = c.collect(DiagnosticArray, "/diagnostics")
    assert wait_for(lambda: diags and pub_cloud.get_subscription_count() > 0, 90, 0.2), \
        node.output()[-3000:]

    img = numpy_to_image(scene.image, "rgb8", None, "camera_optical")
    cloud = numpy_to_cloud(scene.points, "world")
    h, w = scene.image.shape[:2]
    info = CameraInfo(width=w, height=h, distortion_model="plumb_bob")
    info.k = [float(v) for v in scene.K.reshape(-1)]
    info.header.frame_id = "camera_optical"

    rss, sent = [], {"image": 0, "cloud": 0}
    start = time.monotonic()
    next_rss = start
    tick = 0
    while (now := time.monotonic()) - start < DURATION_S:
        stamp = ns_to_stamp(time.time_ns())
        img.header.stamp = info.header.stamp = stamp
        pub_info.publish(info)
        pub_img.publish(img)
        sent["image"] += 1
        if tick % CLOUD_EVERY == 0:
            cloud.header.stamp = stamp
            pub_cloud.publish(cloud)
            sent["cloud"] += 1
        if now >= next_rss:
            assert node.alive, node.output()[-3000:]
            rss.append((now - start, rss_mb(node.proc.pid)))
            next_rss += 1.0
        tick += 1
        time.sleep(max(0.0, start + tick / IMAGE_HZ - time.monotonic()))
    time.sleep(2.0)
    assert node.alive, node.output()[-3000:]

    with c.lock:
        records = [(t, diag_values(a)) for t, a in diags]
    outcomes = {}
    for t, v in records:
        if "image_stamp" in v and "input" not in v and "inference_ms" in v:
            outcomes.setdefault(v["image_stamp"], (t, v))
    assert len(outcomes) >= 10, f"only {len(outcomes)} registrations in {DURATION_S} s"
    lat = np.array([t - int(s) * 1e-9 for s, (t, _) in sorted(outcomes.items())])
    inf = np.array([float(v["inference_ms"]) / 1000 for _, (_, v) in sorted(outcomes.items())])
    # Keep-latest: a set waits at most for the inference in progress, then its own.
    bound = 2 * np.percentile(inf, 90) + SLACK_S
    assert np.percentile(lat, 90) <= bound, (np.percentile(lat, 90), bound)
    assert np.median(lat[-10:]) <= np.median(lat[:10]) + SLACK_S, "latency grows: a backlog"

    warm = [m for t, m in rss if t >= 15]
    assert max(warm) - warm[0] < RSS_GROWTH_MB, rss
    last = [v for _, v in records if "rate_image_hz" in v and "image_stamp" not in v][-1]
    assert "dropped.busy" in last and int(last["dropped.busy"]) >= 0
    dropped = int(last.get("dropped.image.unmatched", 0))
    matched = int(last["dropped.busy"]) + sum(
        int(last[k]) for k in ("registered", "rejected", "not_registered", "errors"))
    # Two images in three have no cloud. Compared with the sets the synchroniser delivered, not
    # with what was sent: on a loaded 2-core machine DDS loses messages before the node sees
    # them (seen: 7 of 30 images per second arriving), and those it cannot count.
    assert dropped > 1.5 * matched, (dropped, matched, sent)
    # The rate the node measured, not a speed target (this machine's node took from 2.6 to 20
    # of the 30 images per second in December 2026, depending on what else ran): it must be
    # reported, non-zero and not above the rate sent.
    assert 0 < float(last["rate_image_hz"]) <= 1.2 * IMAGE_HZ, last["rate_image_hz"]
    print(f"\nload: sent {sent}, {len(outcomes)} registrations, latency p50 "
          f"{np.median(lat):.2f} s p90 {np.percentile(lat, 90):.2f} s, inference p50 "
          f"{np.median(inf):.2f} s, RSS {warm[0]:.0f}->{max(warm):.0f} MB, drops "
          f"{ {k: v for k, v in last.items() if k.startswith('dropped')} }, "
          f"rates image {last['rate_image_hz']} cloud {last['rate_cloud_hz']} Hz")
