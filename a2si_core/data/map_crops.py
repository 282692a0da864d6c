"""Map crops as training clouds: the node's map-mode input, built from training frames.

In map mode the node registers each image against the part of a fused map that lies in the
camera frustum of a prior pose (``a2si_core.localization.frustum_mask`` with the node's
``crop_depth_min`` / ``crop_depth_max`` / ``crop_margin``). Training on fragments alone never
shows the model that distribution: a crop spans a whole room's depth and holds surfaces no
single 25-frame window saw. A ``MapCrop`` is
made the same way, with ``frustum_mask`` itself, around a prior that is the GT pose moved by
up to ``prior_max_translation`` / ``prior_max_rotation_deg`` (the node's prior is its last
estimate, not the truth). ``crop_map`` returns it in the map frame; the training mix then
expresses it in the prior's camera frame, as the node registers a crop.

Visibility (``remove_hidden``): points hidden at the prior pose behind a nearer surface are
removed with a z-buffer at ``visibility_cell_px`` pixels per cell, each point a disc of
``splat_radius`` voxels (so a voxel-spaced surface has no gaps a hidden point could show
through). The node's own crop keeps hidden points; see docs/data.md for that difference.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from a2si_core.data.fragments import MAX_DEPTH, VOXEL_SIZE
from a2si_core.data.novel_views import random_camera_motion, scaled_intrinsics, splat_zbuffer
from a2si_core.geometry import invert_transform, transform_points
from a2si_core.localization import frustum_mask

# The node's map-mode defaults (config/register_node.yaml: crop_depth_min, crop_margin); the
# far limit is the training depth limit, which is also the node's crop_depth_max.
NODE_CROP_DEPTH_MIN = 0.1
NODE_CROP_MARGIN = 0.25


@dataclass
class MapCropConfig:
    """How a training map crop is cut (lengths in metres)."""
    depth_min: float = NODE_CROP_DEPTH_MIN  # nearest kept camera depth (the node's)
    depth_max: float = MAX_DEPTH            # farthest kept depth (training and node limit)
    margin: float = NODE_CROP_MARGIN        # frustum margin per side, fraction of the image
    prior_max_translation: float = 0.1      # crop centred on a prior this far from the GT ...
    prior_max_rotation_deg: float = 5.0     # ... and turned by at most this
    remove_hidden: bool = True              # drop points behind nearer surfaces (not the node)
    visibility_cell_px: int = 4             # image pixels per z-buffer cell
    # A point's disc in the z-buffer, in map voxels. Discs that close every gap of a surface
    # (1.0) also close real gaps the 2.5 cm map blurs (between chair slats, beside edges):
    # on redkitchen frames 100-400 they kept 56 % of the frustum's points but dropped 6.8 % of
    # what the camera sees; 0.5 with the 5 % tolerance below keeps 71 % and drops 2.1 %.
    splat_radius: float = 0.5
    # A point is visible when it lies at most this (plus the relative part x depth) behind
    # the nearest surface of its cell: a cell spans a range of depths on an oblique surface.
    visibility_tolerance: float = 0.05
    visibility_tolerance_rel: float = 0.05
    min_points: int = 50                    # fewer points: no crop (the node's min_cloud_points)

    def __post_init__(self):
        if not 0 <= self.depth_min < self.depth_max:
            raise ValueError(f"MapCropConfig needs 0 <= depth_min < depth_max, got "
                             f"{self.depth_min}, {self.depth_max}")
        if self.margin < 0 or self.prior_max_translation < 0:
            raise ValueError(f"MapCropConfig margin and prior_max_translation must be >= 0, got "
                             f"{self.margin}, {self.prior_max_translation}")
        if not 0 <= self.prior_max_rotation_deg <= 180:
            raise ValueError(f"MapCropConfig.prior_max_rotation_deg must lie in [0, 180], got "
                             f"{self.prior_max_rotation_deg}")
        if self.visibility_cell_px < 1 or not self.splat_radius > 0:
            raise ValueError(f"MapCropConfig needs visibility_cell_px >= 1 and splat_radius > 0,"
                             f" got {self.visibility_cell_px}, {self.splat_radius}")
        if self.visibility_tolerance < 0 or self.visibility_tolerance_rel < 0:
            raise ValueError("MapCropConfig visibility tolerances must be >= 0")
        if self.min_points < 1:
            raise ValueError(f"MapCropConfig.min_points must be >= 1, got {self.min_points}")


@dataclass
class MapCrop:
    """A crop of a map.

    indices: (M,) int64 into the map's points (to carry their colours along).
    points: (M,3) float32 in the map frame.
    T_cam_from_map_prior: (4,4) the prior pose the crop was cut at (not the GT).
    """
    indices: np.ndarray
    points: np.ndarray
    T_cam_from_map_prior: np.ndarray


def visible_mask(points_cam: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
                 margin: float, voxel_size: float, cfg: MapCropConfig) -> np.ndarray:
    """Which camera-frame points no nearer surface hides.

    Args:
        points_cam: (N,3) points in the camera frame, z > 0 (e.g. a frustum crop).
        K: (3,3) intrinsics of the image; image_size: its (H, W).
        margin: the crop's frustum margin (fraction of the image per side): the z-buffer
            covers the image widened by it, so the margin's points are tested too.
        voxel_size: point spacing of the map (metres), which sets the disc size.
        cfg: visibility settings (``visibility_cell_px``, ``splat_radius``, tolerances).
    Returns:
        (N,) bool.
    """
    points_cam = np.asarray(points_cam, np.float64)
    if points_cam.ndim != 2 or points_cam.shape[1] != 3:
        raise ValueError(f"points_cam must be (N,3), got shape {points_cam.shape}")
    if len(points_cam) and not (points_cam[:, 2] > 0).all():
        raise ValueError("visible_mask needs points in front of the camera (z > 0)")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    h, w = image_size
    scale = 1.0 / cfg.visibility_cell_px
    Kc = scaled_intrinsics(K, scale)
    pad_u, pad_v = margin * w * scale, margin * h * scale
    Kc[0, 2] += pad_u                           # the margin becomes part of the grid
    Kc[1, 2] += pad_v
    size = (int(np.ceil(h * scale + 2 * pad_v)), int(np.ceil(w * scale + 2 * pad_u)))
    z = points_cam[:, 2]
    uv = (points_cam @ Kc.T)[:, :2] / z[:, None]
    radius = np.maximum(cfg.splat_radius * Kc[0, 0] * voxel_size / z, 0.5)
    zbuf, _, _, _ = splat_zbuffer(uv, z, radius, size)
    cu = np.clip(np.round(uv[:, 0]).astype(np.int64), 0, size[1] - 1)
    cv = np.clip(np.round(uv[:, 1]).astype(np.int64), 0, size[0] - 1)
    front = zbuf[cv * size[1] + cu].astype(np.float64)
    return z <= front + cfg.visibility_tolerance + cfg.visibility_tolerance_rel * front


def crop_map(map_points: np.ndarray, T_cam_from_map: np.ndarray, K: np.ndarray,
             image_size: tuple[int, int], rng: np.random.Generator,
             cfg: MapCropConfig | None = None, voxel_size: float = VOXEL_SIZE
             ) -> MapCrop | None:
    """The map crop the node would register this image against, from a prior near the GT.

    Args:
        map_points: (N,3) map points (map = world frame of the GT poses).
        T_cam_from_map: (4,4) GT pose of the image's camera.
        K: (3,3) intrinsics; image_size: (H, W) of the image.
        rng: draws the prior's error (same state, same crop).
        cfg: MapCropConfig (defaults if None).
        voxel_size: the map's point spacing (metres), for the visibility discs.
    Returns:
        MapCrop, or None when fewer than ``cfg.min_points`` points remain.
    """
    cfg = cfg or MapCropConfig()
    map_points = np.asarray(map_points)
    if map_points.ndim != 2 or map_points.shape[1] != 3:
        raise ValueError(f"map_points must be (N,3), got shape {map_points.shape}")
    prior_error = random_camera_motion(rng, cfg.prior_max_translation,
                                       cfg.prior_max_rotation_deg)
    T_prior = invert_transform(invert_transform(np.asarray(T_cam_from_map, np.float64))
                               @ prior_error)
    indices = np.flatnonzero(frustum_mask(map_points, T_prior, K, image_size, cfg.depth_min,
                                          cfg.depth_max, cfg.margin))
    if cfg.remove_hidden and len(indices):
        cam = transform_points(T_prior, map_points[indices].astype(np.float64))
        indices = indices[visible_mask(cam, K, image_size, cfg.margin, voxel_size, cfg)]
    if len(indices) < cfg.min_points:
        return None
    return MapCrop(indices, np.ascontiguousarray(map_points[indices], np.float32), T_prior)
