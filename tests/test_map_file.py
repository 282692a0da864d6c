"""Maps as files (a2si_core.map_file): what is written is read back, colours or none, and a
failed write leaves nothing behind."""
from __future__ import annotations

import numpy as np
import pytest

from a2si_core.map_file import read_map_file, write_map_file


def _cloud(n: int = 500):
    rng = np.random.default_rng(0)
    return (rng.uniform(-3, 3, (n, 3)).astype(np.float32),
            rng.integers(0, 256, (n, 3)).astype(np.uint8))


@pytest.mark.parametrize("suffix", [".ply", ".pcd"])
def test_points_and_colours_round_trip(tmp_path, suffix):
    points, colors = _cloud()
    path = write_map_file(tmp_path / f"map{suffix}", points, colors)
    read_points, read_colors = read_map_file(path)
    assert read_points.dtype == np.float32 and read_colors.dtype == np.uint8
    assert np.array_equal(read_points, points) and np.array_equal(read_colors, colors)
    # without colours: none read back
    write_map_file(path, points)
    read_points, read_colors = read_map_file(path)
    assert np.array_equal(read_points, points) and read_colors is None
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"map{suffix}"]


def test_bad_files_are_named(tmp_path):
    points, colors = _cloud()
    with pytest.raises(ValueError, match="suffix names the format"):
        write_map_file(tmp_path / "map.txt", points)
    with pytest.raises(ValueError, match="does not exist"):
        read_map_file(tmp_path / "missing.ply")
    with pytest.raises(ValueError, match="500 points and 3 colours"):
        write_map_file(tmp_path / "map.ply", points, colors[:3])
    (tmp_path / "broken.ply").write_text("not a ply file\n")
    with pytest.raises(ValueError, match="no finite point"):
        read_map_file(tmp_path / "broken.ply")


def test_a_failed_write_leaves_no_file(tmp_path, monkeypatch):
    import open3d as o3d
    points, colors = _cloud()
    write_map_file(tmp_path / "map.ply", points, colors)
    monkeypatch.setattr(o3d.io, "write_point_cloud", lambda *a, **k: False)
    with pytest.raises(ValueError, match="could not write"):
        write_map_file(tmp_path / "map.ply", points[:10])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["map.ply"]     # the old one, whole
    assert len(read_map_file(tmp_path / "map.ply")[0]) == len(points)
