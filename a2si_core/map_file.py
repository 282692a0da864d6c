"""Maps as files: a point cloud with or without colours in a PLY (or any format Open3D reads
and writes by the file's suffix: .ply, .pcd, .xyz, .pts).

Why a file: a map painted from the camera's images (``paint_map``, a2si_core/map_paint.py) is
a coloured map of the room, worth keeping for the next run; ``a2si-bag-eval --map`` localizes a
recording against such a map (or any other) instead of the one in its bag.

    points, colors = read_map_file("room.ply")        # (N, 3) float32, (N, 3) uint8 or None
    write_map_file("room.ply", points, colors)        # atomically: a complete file or none
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

SUFFIXES = (".ply", ".pcd", ".xyz", ".pts")


def _check_suffix(path: Path) -> None:
    if path.suffix.lower() not in SUFFIXES:
        raise ValueError(f"map file '{path}': the suffix names the format, one of "
                         f"{', '.join(SUFFIXES)}")


def read_map_file(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """The map in ``path``: (N, 3) float32 points and (N, 3) uint8 RGB colours, or None when
    the file has none. ValueError naming the problem when it is missing, unreadable or has no
    finite point."""
    import open3d as o3d         # here: the ROS node and the tests that need no map skip it

    path = Path(path)
    _check_suffix(path)
    if not path.is_file():
        raise ValueError(f"map file '{path}' does not exist")
    cloud = o3d.io.read_point_cloud(str(path))
    points = np.asarray(cloud.points, np.float32)
    finite = np.isfinite(points).all(axis=1)
    if not finite.any():
        raise ValueError(f"map file '{path}' holds no finite point (unreadable or empty)")
    colors = None
    if cloud.has_colors():
        colors = np.clip(np.round(np.asarray(cloud.colors) * 255.0), 0, 255).astype(np.uint8)
        colors = colors[finite]
    return points[finite], colors


def read_paint_file(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """The painted map an earlier run wrote (``painted_map_file``), as ``read_map_file``;
    ValueError also when it has no colours."""
    points, colors = read_map_file(path)
    if colors is None:
        raise ValueError(f"map file '{path}' has no colours: a map_paint_file is the painted "
                         "map of an earlier run (painted_map_file)")
    return points, colors


def write_map_file(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None
                   ) -> Path:
    """Write (N, 3) ``points`` with (N, 3) uint8 RGB ``colors`` (or none) to ``path`` (binary
    where the format has it). Written beside it under a hidden name and renamed at the end:
    an interrupted write leaves no half file at ``path``. Returns ``path``."""
    import open3d as o3d

    path = Path(path)
    _check_suffix(path)
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if colors is not None and len(colors) != len(points):
        raise ValueError(f"{len(points)} points and {len(colors)} colours")
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if colors is not None:
        cloud.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64) / 255.0)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(f".{path.stem}.partial-{os.getpid()}{path.suffix}")
    try:
        if not o3d.io.write_point_cloud(str(partial), cloud, write_ascii=False):
            raise ValueError(f"map file '{path}': Open3D could not write it")
        os.replace(partial, path)
    finally:
        partial.unlink(missing_ok=True)
    return path
