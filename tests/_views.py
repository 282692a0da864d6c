"""Helpers of the novel-view / map-crop tests: a small exact synthetic scene, hand-made clouds."""
from __future__ import annotations

import numpy as np

from a2si_core.data.novel_views import ColoredCloud
from a2si_core.data.readers import open_reader
from a2si_core.data.synthetic import make_scene

SCENE_FRAMES = 12                # enough for a recorded view in the middle of a fused window


def synthetic_sequence(root):
    """(SynthScene, Sequence): ``SCENE_FRAMES`` exact (noise-free) frames of room 0."""
    scene = make_scene(root, "7scenes", seed=0, frames=SCENE_FRAMES, noise=False)
    return scene, next(open_reader("7scenes", scene.root).sequences())


def pixel_grid_cloud(K: np.ndarray, size: tuple[int, int], depth_of_column, spacing: float,
                     skip_columns=()) -> ColoredCloud:
    """One point on the ray of every pixel centre (camera = world frame), at
    ``depth_of_column(u)``; colour encodes (u, v) so a pixel's source point is known.
    ``skip_columns``: pixel columns left without points (holes one pixel wide)."""
    h, w = size
    vs, us = np.mgrid[0:h, 0:w]
    keep = ~np.isin(us, list(skip_columns))
    us, vs = us[keep].astype(np.float64), vs[keep].astype(np.float64)
    z = np.array([depth_of_column(int(u)) for u in us])
    pts = np.stack([(us - K[0, 2]) * z / K[0, 0], (vs - K[1, 2]) * z / K[1, 1], z], axis=1)
    colors = np.stack([us * 255 // (w - 1), vs * 255 // (h - 1), np.full_like(us, 128)], 1)
    return ColoredCloud(pts.astype(np.float32), colors.astype(np.uint8),
                        np.ones(len(pts), np.int64), spacing)


def plane_cloud(depth: float, half_extent: float, spacing: float) -> ColoredCloud:
    """A square plane z = ``depth`` (camera = world frame), points every ``spacing``, colour a
    smooth function of x and y."""
    axis = np.arange(-half_extent, half_extent + 1e-9, spacing)
    x, y = (a.ravel() for a in np.meshgrid(axis, axis))
    pts = np.stack([x, y, np.full_like(x, depth)], 1)
    t = (x - x.min()) / np.ptp(x), (y - y.min()) / np.ptp(y)
    colors = np.stack([40 + 180 * t[0], 40 + 180 * t[1], np.full_like(x, 100)], 1)
    return ColoredCloud(pts.astype(np.float32), np.round(colors).astype(np.uint8),
                        np.ones(len(pts), np.int64), spacing)
