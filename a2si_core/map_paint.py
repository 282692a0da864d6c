"""Colours for a map that has none (a lidar's), taken from the camera's own images.

On a map without colours, map mode has the optical flow and the network only: the alignment
to the map's colours (``map_alignment``), which keeps the flow from drifting on a coloured
map, has nothing to render. Painting gives it something. At an accepted pose, the map points
the camera sees in front (z-buffered against the map rendered at that pose) take the image's
colour at their projection; a painted point keeps its first colour. The alignment of a later
image against the rendering of the painted points then measures its pose against the images
that painted them, at the poses they had then, through the map's own geometry (the
rendering's depths), and not against the flow's chain of images, whose error grows. Where
the camera sees only what it painted itself a moment ago the alignment agrees with the
flow; where it returns to what the first images painted, the drift since is corrected.

    paint = MapPaint(len(map_points), PaintConfig(enabled=True))
    paint.paint(image, K, T_cam_from_map, map_points, crop_idx, spacing)
    points, colors = paint.view(map_points, crop_idx)   # the painted points of a crop

A wrong pose paints wrong colours, and they stay. So the Localizer paints only from a start
the user trusts (``trust_initial_pose``, ``paint_map``) and from the poses that follow it,
and a new trusted start clears the colours (``clear``).

The painted points with their colours (``painted_cloud``) are a coloured map of what the
camera saw, worth keeping (the node's ``painted_map`` topic and ``painted_map_file``,
``a2si-bag-eval --save-painted-map``). A later run gives them back in either of two ways: as
its map (only what was painted, with what a coloured map has: the view step, the alignment,
the search from no start), or as the paint of the same colourless map (``seed``;
``map_paint_file``), which keeps the map's whole geometry: the search runs on what was
painted, and the painting goes on from there.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from a2si_core.data.novel_views import (ColoredCloud, RenderConfig, render_view, scaled_intrinsics,
                                        scaled_size)
from a2si_core.geometry import invert_transform


@dataclass
class PaintConfig:
    """Settings of the painting of a colourless map (one comment per field)."""
    # Paint a map that has no colours from the images at accepted poses; False = never (the
    # node's parameter paint_map).
    enabled: bool = False
    # The z-buffer that decides which points the camera sees is rendered at this fraction of
    # the image size: at full size the gaps between a surface's points, 2-7 px for a 2.5 cm
    # map seen from 1-3 m, would let the points behind it through.
    scale: float = 0.25
    # A point this far (m, plus ``surface_tolerance_rel`` x its depth) behind the z-buffer's
    # depth at its pixel is hidden behind another surface and is not painted.
    surface_tolerance: float = 0.03
    surface_tolerance_rel: float = 0.02
    # Points projecting closer than this to the image's border (px, full size) are not
    # painted: there the colour is the lens's worst and a blurred edge's.
    border_px: int = 8
    # A crop with fewer painted points than this has nothing the alignment can use (the
    # painted view is None): the alignment's own floor is 30 PnP inliers.
    min_view_points: int = 200

    def __post_init__(self) -> None:
        if not 0.0 < self.scale <= 1.0:
            raise ValueError(f"PaintConfig.scale must be in (0, 1], got {self.scale}")
        for name in ("surface_tolerance", "surface_tolerance_rel"):
            if getattr(self, name) < 0:
                raise ValueError(f"PaintConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.border_px < 0 or self.min_view_points < 1:
            raise ValueError(f"PaintConfig needs border_px >= 0 and min_view_points >= 1, got "
                             f"{self.border_px}, {self.min_view_points}")


# Numbers the changes of every MapPaint: a paint's ``version`` names its state, across maps.
_CHANGES = itertools.count(1)


class MapPaint:
    """The colours painted so far on one map's points (see the module docstring)."""

    def __init__(self, num_points: int, cfg: PaintConfig | None = None):
        self.cfg = cfg or PaintConfig()
        self.colors = np.zeros((int(num_points), 3), np.uint8)
        self.painted = np.zeros(int(num_points), bool)
        self._num_painted = 0      # painted.sum(), kept: a map may hold millions of points
        # changes with each painting and clearing, and differs between MapPaints: whoever
        # keeps the painted map (the node's topic) writes it again only when it changed
        self.version = next(_CHANGES)

    def _check_map(self, points: np.ndarray) -> None:
        if len(points) != len(self.painted):
            raise ValueError(f"the paint is for a map of {len(self.painted)} points, got "
                             f"{len(points)}")

    @property
    def num_painted(self) -> int:
        """How many of the map's points have a colour."""
        return self._num_painted

    def clear(self) -> None:
        """Forget every colour (a new start the user trusts paints anew)."""
        self.painted[:] = False
        self.colors[:] = 0
        self._num_painted = 0
        self.version = next(_CHANGES)

    def paint(self, image: np.ndarray, K: np.ndarray, T_cam_from_map: np.ndarray,
              points: np.ndarray, idx: np.ndarray, spacing: float) -> int:
        """Paint the points ``points[idx]`` that ``image`` sees in front at ``T_cam_from_map``
        and that have no colour yet.

        Args:
            image: (H, W, 3) uint8 RGB or (H, W) uint8 grey (painted as grey), undistorted.
            K: (3, 3) its intrinsics.
            T_cam_from_map: (4, 4) its accepted pose.
            points: (N, 3) all the map's points (map frame); ``idx``: (M,) the crop in view.
            spacing: the map's point spacing (m), which sizes the z-buffer's splats.
        Returns:
            how many points were painted.
        """
        self._check_map(points)
        idx = np.asarray(idx, np.int64)
        if self.painted[idx].all():
            return 0
        cfg = self.cfg
        h, w = image.shape[:2]
        crop = points[idx].astype(np.float32)
        T_map_from_cam = invert_transform(np.asarray(T_cam_from_map, np.float64))
        size = scaled_size((h, w), cfg.scale)
        K_small = scaled_intrinsics(K, cfg.scale)
        cloud = ColoredCloud(crop, np.zeros((len(crop), 3), np.uint8),
                             np.ones(len(crop), np.int64), float(spacing))
        zbuf = render_view(cloud, T_map_from_cam, K_small, size,
                           RenderConfig(inpaint_image=False)).depth
        cam = (crop - T_map_from_cam[:3, 3]) @ T_map_from_cam[:3, :3]
        z = cam[:, 2]
        front = z > 1e-6
        uv = np.full((len(crop), 2), -1.0)
        uv[front] = (cam[front] @ np.asarray(K, np.float64).T)[:, :2] / z[front, None]
        b = cfg.border_px
        inside = front & (uv[:, 0] >= b) & (uv[:, 0] <= w - 1 - b) & \
            (uv[:, 1] >= b) & (uv[:, 1] <= h - 1 - b)
        # the z-buffer's pixel of each point (pixel centres kept aligned across the scales)
        sx, sy = size[1] / w, size[0] / h
        col = np.clip(np.round((uv[:, 0] + 0.5) * sx - 0.5), 0, size[1] - 1).astype(np.int64)
        row = np.clip(np.round((uv[:, 1] + 0.5) * sy - 0.5), 0, size[0] - 1).astype(np.int64)
        depth = zbuf[row, col]
        # the painted points hide what lies behind them too, but keep their colours
        seen = inside & (depth > 0) & ~self.painted[idx] & \
            (z <= depth * (1.0 + cfg.surface_tolerance_rel) + cfg.surface_tolerance)
        if not seen.any():
            return 0
        picture = image if image.ndim == 3 else image[..., None]
        self.colors[idx[seen]] = _bilinear(picture, uv[seen])[:, :3] if picture.shape[2] >= 3 \
            else np.repeat(_bilinear(picture, uv[seen]), 3, axis=1)
        self.painted[idx[seen]] = True
        num = int(seen.sum())
        self._num_painted += num
        self.version = next(_CHANGES)
        return num

    def seed(self, points: np.ndarray, painted_points: np.ndarray, painted_colors: np.ndarray,
             max_distance: float) -> int:
        """Paint the map ``points`` with the colours an earlier run painted (``painted_cloud``
        of the same map, kept in a file): each map point within ``max_distance`` (m) of a
        painted point takes the nearest one's colour. Returns how many were painted."""
        from scipy.spatial import cKDTree

        self._check_map(points)
        painted_points = np.asarray(painted_points, np.float64).reshape(-1, 3)
        if len(painted_colors) != len(painted_points):
            raise ValueError(f"{len(painted_points)} painted points and {len(painted_colors)} "
                             "colours")
        if not len(painted_points):
            return 0
        distance, nearest = cKDTree(painted_points).query(
            np.asarray(points, np.float64), distance_upper_bound=max_distance)
        near = np.isfinite(distance) & ~self.painted
        self.colors[near] = np.asarray(painted_colors, np.uint8)[nearest[near]]
        self.painted[near] = True
        num = int(near.sum())
        self._num_painted += num
        self.version = next(_CHANGES)
        return num

    def painted_cloud(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P, 3) the painted points of the map ``points`` (its N points, in its frame) and
        (P, 3) uint8 RGB their colours. Safe beside a ``paint`` on another thread: a point's
        colour is written before it is marked painted, so a point read as painted has its
        colour (a point painted meanwhile is in the next snapshot)."""
        self._check_map(points)
        idx = np.flatnonzero(self.painted)
        return np.asarray(points)[idx], self.colors[idx]

    def view(self, points: np.ndarray, idx: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray | None]:
        """(the painted points of the crop ``points[idx]``, their colours), or (the crop,
        None) when fewer than ``min_view_points`` of them are painted."""
        idx = np.asarray(idx, np.int64)
        painted = idx[self.painted[idx]]
        if len(painted) < self.cfg.min_view_points:
            return points[idx], None
        return points[painted], self.colors[painted]


def _bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(M, C) uint8 colours of the (H, W, C) ``image`` at the (M, 2) pixels ``uv`` (inside it),
    interpolated between the four nearest pixels: the map's points fall between them."""
    h, w = image.shape[:2]
    x0 = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, w - 2)
    y0 = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, h - 2)
    fx, fy = (uv[:, 0] - x0)[:, None], (uv[:, 1] - y0)[:, None]
    img = image.astype(np.float32)
    top = img[y0, x0] * (1 - fx) + img[y0, x0 + 1] * fx
    bottom = img[y0 + 1, x0] * (1 - fx) + img[y0 + 1, x0 + 1] * fx
    return np.clip(np.round(top * (1 - fy) + bottom * fy), 0, 255).astype(np.uint8)
