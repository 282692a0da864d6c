"""a2si-bench's product benchmark: the shipped model on real frames, its JSON rows."""
import json

import numpy as np
import pytest

from a2si_core.bench import NODE_MAP, main, tile_map
from a2si_core.registrar import DEFAULT_CHECKPOINT

ROW_KEYS = ("model", "input", "mode", "total_ms", "total_p90_ms", "cpu_ms", "stages_ms",
            "peak_rss_mb", "threads", "blas_threads", "cloud_points", "map_points",
            "map_build_ms", "search_grid_ms", "search_grid_crops", "map_index_ms", "registered", "rr",
            "settings", "loadavg")


def test_product_benchmark_json(shared_data, tmp_path):
    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip(f"no shipped checkpoint at {DEFAULT_CHECKPOINT}")
    out = tmp_path / "bench.json"
    # one image with its fragment, and against a one-window map enlarged to 150 k points: the
    # smallest run with both kinds of row (the default: 6 images, a 600-frame map as fused and
    # tiled to 1 M / 5 M / 20 M points). Every case is a fresh interpreter (its own peak RSS),
    # ~5 s of start-up each here, so the test keeps to two.
    assert main(["--model", "shipped", "--input", "real", "--data", str(shared_data / "7scenes"),
                 "--frames", "450:475", "--map-frames", "450:475", "--map-points", "150000",
                 "--repeats", "1", "--warmup", "0", "--threads", "1", "--blas-threads", "1",
                 "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    rows = data["results"]
    assert [r["mode"] for r in rows] == ["fragment", "flow", "map"]
    flow = rows.pop(1)
    assert [(r["mode"], r["map_points"]) for r in rows] == [("fragment", None), ("map", 150_000)]
    # the optical flow between registrations: every 3rd frame of 450-474 after the first
    assert flow["frames"] == 8 and flow["threads"] == 1 and 0 < flow["total_ms"]
    assert set(flow["stages_ms"]) == {"flow", "crop", "add_tracks"}
    assert flow["map_points"] == data["map"]["points"] and flow["peak_rss_mb"] > 0
    assert 0 <= flow["lost"] <= flow["frames"] and 0 <= flow["rr"] <= 1
    # 8 flow images: none is the alignment interval's (10) -th, so no alignment to time
    assert flow["alignment_ms"] is None and flow["aligned"] is None
    for r in rows:
        for key in ROW_KEYS:
            assert key in r, key
        assert r["model"] == "shipped" and r["input"] == "real" and r["threads"] == 1
        assert r["blas_threads"] == 1 and r["frames"] == 1 and r["total_ms"] > 0
        assert r["settings"]["pnp_guided"] is True          # the deployed settings
        # as the node registers: the view step first, the network when it fails
        assert r["settings"]["view"] is True and r["settings"]["view_first"] is True
        assert 0 <= r["view_poses"] <= 1 and "view" in r["stages_ms"]
        if r["view_poses"] < 1:
            assert {"image_backbone", "point_backbone", "pnp"} <= set(r["stages_ms"])
        assert len(r["loadavg"]) == 3
    fragment, big_map = rows
    assert "crop" not in fragment["stages_ms"] and "crop" in big_map["stages_ms"]
    assert big_map["map_build_ms"] > 0 and big_map["search_grid_crops"] >= 1
    # the tiled copies are beyond the crop's depth range: at most the real map is registered
    assert NODE_MAP["min_cloud_points"] < big_map["cloud_points"] <= data["map"]["points"]
    assert big_map["map_source"].startswith("tiled") and big_map["peak_rss_mb"] > 0
    assert len(data["env"]["loadavg_start"]) == 3


def test_synthetic_input_refuses_the_shipped_model():
    with pytest.raises(SystemExit):
        main(["--model", "shipped", "--input", "synthetic"])


def test_tile_map_keeps_the_original_and_separates_copies():
    base = np.random.default_rng(0).uniform(0, 2, (1000, 3)).astype(np.float32)
    big = tile_map(base, 4500, gap=12.0)
    assert big.shape == (4500, 3) and big.dtype == np.float32
    np.testing.assert_array_equal(big[:1000], base)
    others = big[1000:]
    # every copy point is >= gap away from the original's bounding box along x or y
    outside = np.maximum(others[:, :2] - base[:, :2].max(0), base[:, :2].min(0) - others[:, :2])
    assert outside.max(axis=1).min() >= 12.0 - 1e-4
    with pytest.raises(ValueError, match="below the real map"):
        tile_map(base, 10, gap=1.0)


def test_node_map_settings_match_the_node():
    pytest.importorskip("rclpy", reason="the node's parameters need rclpy")
    from a2si_ros.register_node import PARAMETERS
    for name, value in NODE_MAP.items():
        assert PARAMETERS[name][0] == value, name
