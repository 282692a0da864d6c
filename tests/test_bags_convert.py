"""a2si-bag-convert: round trip, stamps, topics/types, error handling, atomic output."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap_ros2.reader import read_ros2_messages
from rosbags.interfaces import QosDurability
from rosbags.rosbag2 import Reader, Writer, StoragePlugin
from rosbags.typesys import Stores, get_typestore
from scipy.spatial import cKDTree

from a2si_core.data.fragments import fragment_windows, fuse_fragment
from a2si_core.data.readers import open_reader
from a2si_core.geometry import invert_transform, transform_points
from bags import convert
from bags.replay import inspect_bag, read_frames, read_static_transforms
from _bags import write_tiny_7scenes

TS = get_typestore(Stores.ROS2_JAZZY)
EXPECTED_FRAGMENT_TOPICS = {
    "/camera/image_raw": "sensor_msgs/msg/Image",
    "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
    "/cloud/fragment": "sensor_msgs/msg/PointCloud2",
    "/ground_truth/pose": "geometry_msgs/msg/PoseStamped",
    "/tf_static": "tf2_msgs/msg/TFMessage",
}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("tiny7s")
    write_tiny_7scenes(root, num_frames=50)
    return root


FUSED: dict[int, object] = {}     # the fragments the converter fused, by window start


@pytest.fixture(scope="module")
def frag_bag(tiny, tmp_path_factory) -> Path:
    """Converted with a wrapper that keeps the fragments the converter fused, so the bag's
    clouds can be compared bit for bit with exactly what was written."""
    out = tmp_path_factory.mktemp("bags") / "frag"
    real = convert.fuse_fragment

    def keep(frames, *a, **k):
        frag = real(frames, *a, **k)
        FUSED[frag.start] = frag
        return frag
    mp = pytest.MonkeyPatch()
    mp.setattr(convert, "fuse_fragment", keep)
    try:
        convert.convert("7scenes", tiny, out, clouds="fragments", stride=10, progress=False)
    finally:
        mp.undo()
    return out


def _source_sequence(tiny):
    (seq,) = list(open_reader("7scenes", tiny).sequences())
    return seq


def _raw(bag: Path) -> dict[str, list]:
    """topic -> [(log ns, deserialized message)] read with rosbags alone."""
    out: dict[str, list] = {}
    with Reader(bag) as r:
        for conn, ns, raw in r.messages():
            out.setdefault(conn.topic, []).append((ns, TS.deserialize_cdr(raw, conn.msgtype)))
    return out


def test_round_trip_fragments_bit_exact(tiny, frag_bag):
    seq = _source_sequence(tiny)
    windows = fragment_windows(seq.frames)
    fragments = FUSED
    assert sorted(fragments) == [w[0].index for w in windows] == [0, 25]
    # Fusion is deterministic: an independent fusion of the same window is bit-identical.
    assert np.array_equal(fuse_fragment(windows[1]).points, fragments[25].points)
    frames = read_frames(frag_bag)
    picked = [f for f in seq.frames if f.index % 10 == 0]      # stride 10, 2 full windows
    got = list(frames)
    assert [round((g.stamp_ns - got[0].stamp_ns) * 30 / 1e9) for g in got] == \
        [f.index for f in picked]
    for g, f in zip(got, picked):
        assert np.array_equal(g.image, f.load_color())          # rgb8, bit for bit
        assert np.array_equal(g.K, f.K)
        frag = fragments[(f.index // 25) * 25]
        assert g.cloud_frame == f"fragment_{frag.start:06d}"
        assert g.points.dtype == np.float32 and np.array_equal(g.points, frag.points)
        assert g.colors.dtype == np.uint8 and np.array_equal(g.colors, frag.colors)
        T_gt = invert_transform(f.T_world_from_cam) @ frag.T_world_from_fragment
        np.testing.assert_allclose(g.T_cam_from_cloud_gt, T_gt, atol=1e-12)
    static = read_static_transforms(frag_bag)
    for start, frag in fragments.items():
        np.testing.assert_allclose(static[("map", f"fragment_{start:06d}")],
                                   frag.T_world_from_fragment, atol=1e-12)
    body = static[("camera_link", "camera_color_optical_frame")]
    np.testing.assert_allclose(body[:3, :3] @ [0, 0, 1], [1, 0, 0], atol=1e-12)  # z_opt = x_body

    # The same file through mcap_ros2, an independent decoder.
    mcap_file = next(frag_bag.glob("*.mcap"))
    images = [m for m in read_ros2_messages(str(mcap_file), topics=["/camera/image_raw"])]
    assert len(images) == len(picked)
    assert bytes(images[0].ros_msg.data) == picked[0].load_color().tobytes()
    infos = list(read_ros2_messages(str(mcap_file), topics=["/camera/camera_info"]))
    np.testing.assert_array_equal(np.reshape(infos[0].ros_msg.k, (3, 3)), picked[0].K)


def test_bag_cloud_colour_reads_the_same_in_the_node(frag_bag):
    """The fragment's colours, in the rgb field the node reads (a2si_ros.conversions on the
    recorded bytes, as a replay delivers them), rows aligned with the points."""
    pytest.importorskip("rclpy")
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2
    from a2si_ros.conversions import cloud_to_numpy
    with Reader(frag_bag) as r:
        raw = next(raw for conn, _, raw in r.messages() if conn.topic == "/cloud/fragment")
    msg = deserialize_message(bytes(raw), PointCloud2)
    assert [f.name for f in msg.fields] == ["x", "y", "z", "rgb"]
    points, colors = cloud_to_numpy(msg, with_colors=True)
    frag = FUSED[int(msg.header.frame_id.split("_")[1])]
    assert np.array_equal(points, frag.points) and np.array_equal(colors, frag.colors)


def test_stamps_topics_and_types(frag_bag):
    info = inspect_bag(frag_bag)
    assert info.topics == EXPECTED_FRAGMENT_TOPICS
    assert info.custom["a2si.frame_rate_hz"] == "30" and info.custom["a2si.dataset"] == "7scenes"
    raw = _raw(frag_bag)
    assert len(raw["/tf_static"]) == 1
    stamps = {}
    for topic in ("/camera/image_raw", "/camera/camera_info", "/cloud/fragment",
                  "/ground_truth/pose"):
        header_ns = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for _, m in raw[topic]]
        assert header_ns == [ns for ns, _ in raw[topic]]            # log time = header stamp
        stamps[topic] = header_ns
    assert len({tuple(v) for v in stamps.values()}) == 1             # one stamp per image
    d = np.diff(stamps["/camera/image_raw"])
    assert np.all(d > 0)
    # stride 10 at 30 Hz: 10/30 s apart (rounded to the nanosecond)
    assert np.all(np.abs(d - 10 / 30 * 1e9) <= 1)
    img = raw["/camera/image_raw"][0][1]
    assert img.encoding == "rgb8" and img.header.frame_id == "camera_color_optical_frame"
    gt = raw["/ground_truth/pose"][0][1]
    assert gt.header.frame_id.startswith("fragment_")
    assert raw["/camera/camera_info"][0][1].distortion_model == "plumb_bob"


def test_map_mode_sqlite3_latched(tiny, tmp_path):
    out = tmp_path / "map"
    convert.convert("7scenes", tiny, out, clouds="map", stride=5, frames="0:30",
                    storage="sqlite3", progress=False)
    assert list(out.glob("*.db3")) and not list(out.glob("*.mcap"))
    info = inspect_bag(out)
    assert info.clouds == "map" and info.counts["/map/cloud"] == 1
    assert info.qos["/map/cloud"][0].durability == QosDurability.TRANSIENT_LOCAL
    assert info.qos["/tf_static"][0].durability == QosDurability.TRANSIENT_LOCAL
    assert info.qos["/camera/image_raw"][0].durability == QosDurability.VOLATILE
    seq = list(open_reader("7scenes", tiny, frames=(0, 30)).sequences())[0]
    got = list(read_frames(out))
    assert len(got) == 6
    # the map frame is z up (REP 103): 7-Scenes' world (y down) turned about x
    T_map_from_world = convert.z_up_transform(convert.WORLD_UP["7scenes"])
    np.testing.assert_allclose(T_map_from_world[:3, :3] @ [0, -1, 0], [0, 0, 1], atol=1e-12)
    for g, f in zip(got, seq.frames[::5]):
        assert g.cloud_frame == "map"
        np.testing.assert_allclose(g.T_cam_from_cloud_gt,
                                   invert_transform(T_map_from_world @ f.T_world_from_cam),
                                   atol=1e-12)
    world = transform_points(invert_transform(T_map_from_world), got[0].points.astype(np.float64))
    # every map point lies on the wall seen by the frames: z_world in [1.85, 2.15]
    assert got[0].points.shape[0] > 1000
    assert world[:, 2].min() > 1.8 and world[:, 2].max() < 2.2
    # and has the wall's colour there (a texture of the world x, y; voxel means blur it a bit)
    X, Y = world[:, 0], world[:, 1]
    texture = np.stack([127 + 120 * np.sin(9 * X), 127 + 120 * np.cos(7 * Y),
                        127 + 120 * np.sin(5 * (X + Y))], axis=1)
    assert got[0].colors.shape == got[0].points.shape
    assert np.median(np.abs(got[0].colors - texture)) < 6


def test_a_map_of_other_frames_than_the_images(tiny, tmp_path):
    """--map-frames: the images are the selected frames, the map is fused from others."""
    out = tmp_path / "other"
    convert.convert("7scenes", tiny, out, clouds="map", stride=5, frames="10:20",
                    map_frames="0:5,25:30", progress=False)
    got = list(read_frames(out))
    seq = list(open_reader("7scenes", tiny, frames=(10, 20)).sequences())[0]
    assert len(got) == 2
    T_map_from_world = convert.z_up_transform(convert.WORLD_UP["7scenes"])
    for g, f in zip(got, seq.frames[::5]):
        np.testing.assert_allclose(g.T_cam_from_cloud_gt,
                                   invert_transform(T_map_from_world @ f.T_world_from_cam),
                                   atol=1e-12)
    whole = tmp_path / "whole"
    convert.convert("7scenes", tiny, whole, clouds="map", stride=5, frames="0:30",
                    progress=False)
    assert 0 < len(got[0].points) <= len(next(iter(read_frames(whole))).points)
    assert inspect_bag(out).custom["a2si.map_frames"] == "0:5,25:30"
    for bad in ("3:1", "9000:9050"):
        with pytest.raises(ValueError, match="frame"):
            convert.convert("7scenes", tiny, tmp_path / f"bad{bad[0]}", clouds="map",
                            frames="10:20", map_frames=bad, progress=False)
    with pytest.raises(ValueError, match="map_frames needs clouds='map'"):
        convert.convert("7scenes", tiny, tmp_path / "frag", clouds="fragments",
                        map_frames="0:5", progress=False)


def test_truncated_bag_gives_clear_error(frag_bag, tmp_path):
    bad = tmp_path / "frag"
    bad.mkdir()
    (bad / "metadata.yaml").write_bytes((frag_bag / "metadata.yaml").read_bytes())
    data = (frag_bag / "frag.mcap").read_bytes()
    (bad / "frag.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a readable rosbag2 bag|truncated"):
        list(read_frames(bad))
    with pytest.raises(ValueError, match="does not exist"):
        inspect_bag(tmp_path / "nothing")


def test_bag_without_expected_topics(tmp_path):
    path = tmp_path / "other"
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=TS)
        w.write(c, 1, bytes(TS.serialize_cdr(TS.types["std_msgs/msg/String"](data="hi"),
                                             "std_msgs/msg/String")))
    with pytest.raises(ValueError, match=r"lacks the expected topic.*/camera/image_raw.*/chatter"):
        inspect_bag(path)


def test_interrupted_conversion_leaves_no_output(tiny, tmp_path, monkeypatch):
    out = tmp_path / "never"
    real = convert.fuse_fragment
    calls = []

    def interrupted(frames, *a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(frames, *a, **k)
    monkeypatch.setattr(convert, "fuse_fragment", interrupted)
    with pytest.raises(KeyboardInterrupt):
        convert.convert("7scenes", tiny, out, clouds="fragments", stride=5, progress=False)
    assert len(calls) == 2                        # it was mid-way, the first fragment written
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []         # no partial folder either


def test_cli_missing_and_malformed_input_named(tiny, tmp_path):
    broken = tmp_path / "broken"
    scene = write_tiny_7scenes(broken, num_frames=26)
    bad = scene / "seq-01" / "frame-000010.color.png"
    bad.write_bytes(b"not a png")
    cmd = [sys.executable, "-m", "bags.convert", "--dataset", "7scenes", "--root", str(broken),
           "--stride", "5", "--out", str(tmp_path / "out"), "--no-progress"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "frame-000010.color.png" in r.stderr
    assert not (tmp_path / "out").exists()
    (scene / "seq-01" / "frame-000003.pose.txt").unlink()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "frame-000003" in r.stderr
    r = subprocess.run(cmd[:4] + [str(tmp_path / "absent")] + cmd[5:], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "absent" in r.stderr


def test_synthetic_rendered_on_the_spot(tmp_path):
    root = tmp_path / "synth_root"           # absent: the converter renders a scene there
    out = tmp_path / "syn"
    convert.convert("synthetic", root, out, clouds="map", stride=1, synth_frames=3,
                    progress=False)
    (seq,) = list(open_reader("7scenes", root).sequences())
    got = list(read_frames(out))
    assert inspect_bag(out).custom["a2si.dataset"] == "synthetic"
    assert len(got) == len(seq.frames) == 3
    for g, f in zip(got, seq.frames):
        assert np.array_equal(g.image, f.load_color()) and g.image.shape == (480, 640, 3)
        np.testing.assert_allclose(g.T_cam_from_cloud_gt, invert_transform(f.T_world_from_cam),
                                   atol=1e-12)
    # The map is the fused depth: each frame's depth pixels land on map points.
    depth = seq.frames[1].load_depth()
    v, u = np.nonzero(depth > 0)
    pick = np.linspace(0, len(u) - 1, 500).astype(int)
    z = depth[v[pick], u[pick]]
    K = seq.frames[1].K
    cam = np.stack([(u[pick] - K[0, 2]) * z / K[0, 0], (v[pick] - K[1, 2]) * z / K[1, 1], z], 1)
    world = cam @ seq.frames[1].T_world_from_cam[:3, :3].T + seq.frames[1].T_world_from_cam[:3, 3]
    assert np.median(cKDTree(got[0].points).query(world)[0]) < 0.025


def test_sigterm_during_conversion_leaves_no_output(tiny, tmp_path, monkeypatch):
    import os
    import signal
    out = tmp_path / "never"
    real = convert.fuse_fragment
    calls = []

    def terminated(frames, *a, **k):
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)      # as `kill PID` would
        return real(frames, *a, **k)
    monkeypatch.setattr(convert, "fuse_fragment", terminated)
    previous = signal.getsignal(signal.SIGTERM)
    with pytest.raises(SystemExit):
        convert.convert("7scenes", tiny, out, clouds="fragments", stride=5, progress=False)
    assert signal.getsignal(signal.SIGTERM) == previous      # handler restored
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_rgbdv2_layout(tmp_path):
    from a2si_core.data.readers import RGBDV2_K
    from a2si_core.data.synthetic import make_scene
    make_scene(tmp_path / "v2", layout="rgbdv2", frames=3, scene=11)
    out = tmp_path / "v2bag"
    convert.convert("rgbdv2", tmp_path / "v2", out, scene="scene_11", clouds="map", stride=1,
                    progress=False)
    info = inspect_bag(out)
    assert info.custom["a2si.scene"] == "scene_11" and info.num_images == 3
    got = list(read_frames(out))
    np.testing.assert_array_equal(got[0].K, RGBDV2_K)
    # frame 0 is the world, its camera y down; the map frame turns that to z up
    T_map_from_world = convert.z_up_transform(convert.WORLD_UP["rgbdv2"])
    np.testing.assert_allclose(got[0].T_cam_from_cloud_gt, invert_transform(T_map_from_world),
                               atol=1e-9)


def test_real_redkitchen_fragment(shared_data, tmp_path):
    out = tmp_path / "rk"
    convert.convert("7scenes", shared_data / "7scenes", out, scene="redkitchen",
                    frames="100:125", progress=False)
    (seq,) = list(open_reader("7scenes", shared_data / "7scenes", scenes=["redkitchen"],
                              frames=(100, 125)).sequences())
    (g,) = list(read_frames(out))
    f = seq.frames[0]
    assert np.array_equal(g.image, f.load_color()) and g.image.shape == (480, 640, 3)
    assert g.cloud_frame == "fragment_000100" and len(g.points) > 10000
    T_gt = invert_transform(f.T_world_from_cam) @ seq.frames[12].T_world_from_cam
    np.testing.assert_allclose(g.T_cam_from_cloud_gt, T_gt, atol=1e-9)
