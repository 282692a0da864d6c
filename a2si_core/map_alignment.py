"""Map-mode pose refinement: the coloured map rendered at a pose, and the image aligned to it.

Why: a registration by the network is typically 5-30 cm off in a room it never saw, and the
optical flow (a2si_core.flow_tracking) keeps the error of the registration that anchored it.
A map fused from RGB-D frames carries each point's colour, so what the camera would see at a
pose can be drawn: the map crop is rendered at the pose by z-buffered point splatting
(``a2si_core.data.novel_views.render_view``, at ``scale`` of the image, where the map's
voxels are a pixel or two apart), corners of the rendering are followed into the camera image
by pyramidal Lucas-Kanade (forward-backward checked), each corner's 3-D point is the
rendering's depth, and PnP over the followed pixels is the refined pose. A second round
renders at that pose when the first moved it. On procedural rooms 10-30 cm / 2-4 deg errors
came back within 2 cm (docs/experiments.md, 2026-12-24 fourth session); a pose a metre off
renders a different view that Lucas-Kanade cannot follow, so the alignment fails instead of
moving it. Nothing is learnt and no depth image is used; a colourless map (a lidar's)
cannot be aligned. How the node uses it: a2si_core.map_flow and docs/ros.md.

    aligner = MapAligner(AlignConfig(enabled=True))
    out = aligner.align(gray, K, T_cam_from_map, crop_points, crop_colors, spacing)
    if out.aligned:
        T = out.T_cam_from_map        # out.points: map-frame points at out.pixels

Poses are ``T_cam_from_map``; pixels are the camera image's, with its ``K``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.spatial import cKDTree

from a2si_core.config import PnPConfig
from a2si_core.data.novel_views import (ColoredCloud, RenderConfig, render_view, scaled_intrinsics,
                                        scaled_size)
from a2si_core.geometry import invert_transform, lift_pixels
from a2si_core.localization import pose_jump
from a2si_core.pnp import solve_pnp

# Points sampled to measure a map's spacing (the median nearest-neighbour distance): enough
# for a stable median, cheap on a 20 M point map.
_SPACING_SAMPLE = 5000


@dataclass(frozen=True)
class AlignConfig:
    """Settings of the alignment to the coloured map (one comment per field)."""
    # Refine map-mode poses by aligning the image to the map's colours; False = never (the
    # node's parameter map_alignment defaults to true).
    enabled: bool = False
    # While the optical flow gives poses, one image in this many is aligned, and the
    # alignment's correction replaces the flow anchor's (a2si_core.map_flow); 0 = only the
    # network's registrations (and predictions) are aligned.
    interval: int = 10
    # Rendering and Lucas-Kanade at this fraction of the image size: a 2.5 cm map seen from
    # 1-3 m is a voxel every 2-7 px of a 480 x 640 image, every 1-3 px at half size.
    scale: float = 0.5
    # Render -> follow -> PnP rounds; each round renders at the previous round's pose. A
    # round that moved the pose less than ``converged_m`` and ``converged_deg`` is the last:
    # a pose the flow kept near costs one rendering, not two.
    rounds: int = 2
    converged_m: float = 0.01
    converged_deg: float = 0.5
    # Shi-Tomasi corners of the rendering that are followed (at most), their least distance
    # (px at ``scale``) and relative quality.
    corners: int = 400
    corner_distance: int = 3
    corner_quality: float = 0.01
    # Pixels at the rendering's edge (where the map ends) are no corners: the valid area is
    # eroded by this many px at ``scale``.
    edge_px: int = 2
    # Lucas-Kanade window (px at ``scale``, odd) and pyramid levels: four levels of 21 px
    # follow the 20-60 px (half size) a 30 cm / 4 deg error shifts the view by.
    window: int = 21
    levels: int = 4
    # A corner whose backward flow returns farther than this (px at ``scale``) is dropped:
    # the rendering and the image differ there (a hole, a moved object, a reflection).
    # On the real kitchen frames 0.5 px kept too few corners (20 cm / 4 deg errors: 70 %
    # aligned against 90 % at 1 px); the procedural tune rooms did not change.
    max_forward_backward_px: float = 1.0
    # PnP over the followed corners: reprojection threshold (camera px), RANSAC iterations
    # (seeded with the pose being refined), and the inliers an alignment needs.
    reprojection_px: float = 3.0
    iterations: int = 200
    min_inliers: int = 30
    # An alignment that moves the pose farther than this is refused (it followed another
    # surface): it is a refinement, not a search.
    max_correction_m: float = 0.5
    max_correction_deg: float = 10.0
    # An initial pose that the alignment moves less than this is confirmed by it
    # (``align_initial_pose``): the aligned pose is the image's own. A third of an RViz
    # 2D Pose Estimate's 0.5 m / 15 deg: a rough start is registered instead, even when it
    # aligns (a wrong alignment would then be followed).
    confirm_m: float = 0.15
    confirm_deg: float = 5.0
    # The point splatting (training's renderer), without inpainting: a pixel no point reaches
    # has no depth, and must not become a corner.
    render: RenderConfig = field(default_factory=lambda: RenderConfig(inpaint_image=False))

    def __post_init__(self) -> None:
        if not 0 < self.scale <= 1:
            raise ValueError(f"alignment scale must be in (0, 1], got {self.scale}")
        for name in ("rounds", "corners", "corner_distance", "levels", "iterations",
                     "min_inliers"):
            if getattr(self, name) < 1:
                raise ValueError(f"alignment {name} must be >= 1, got {getattr(self, name)}")
        if self.interval < 0 or self.edge_px < 0:
            raise ValueError(f"alignment interval and edge_px must be >= 0, got "
                             f"{self.interval}, {self.edge_px}")
        if self.window < 3 or self.window % 2 == 0:
            raise ValueError(f"alignment window must be an odd number >= 3, got {self.window}")
        for name in ("corner_quality", "max_forward_backward_px", "reprojection_px",
                     "max_correction_m", "max_correction_deg", "converged_m", "converged_deg",
                     "confirm_m", "confirm_deg"):
            if not getattr(self, name) > 0:
                raise ValueError(f"alignment {name} must be > 0, got {getattr(self, name)}")


@dataclass
class Alignment:
    """The outcome of one alignment. ``aligned``: ``T_cam_from_map`` is the refined pose
    (else the pose it started from, and ``reason`` says why not); ``pixels`` (M, 2) camera
    pixels and ``points`` (M, 3) map-frame points are the last round's PnP inliers."""
    aligned: bool
    T_cam_from_map: np.ndarray
    num_inliers: int = 0
    num_followed: int = 0
    reason: str = ""
    ms: float = 0.0
    pixels: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


def map_spacing(points: np.ndarray, rng_seed: int = 0) -> float:
    """The map's point spacing (m): the median distance of a sample of its points to their
    nearest neighbour (the voxel size of a voxelised map), which sets the splat size."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    if len(points) < 2:
        raise ValueError(f"a map's spacing needs at least 2 points, got {len(points)}")
    rng = np.random.default_rng(rng_seed)
    sample = points[rng.choice(len(points), min(len(points), _SPACING_SAMPLE), replace=False)]
    dist, _ = cKDTree(points).query(sample, k=2)
    spacing = float(np.median(dist[:, 1]))
    if not spacing > 0:
        raise ValueError("the map's points are all duplicates: no spacing to render them at")
    return spacing


class MapAligner:
    """Aligns camera images to a coloured map crop (see the module docstring)."""

    def __init__(self, cfg: AlignConfig | None = None):
        self.cfg = cfg or AlignConfig()

    def align(self, gray: np.ndarray, K: np.ndarray, T_cam_from_map: np.ndarray,
              points: np.ndarray, colors: np.ndarray, spacing: float) -> Alignment:
        """Refine ``T_cam_from_map`` of ``gray`` against the coloured map points.

        Args:
            gray: (H, W) uint8 camera image.
            K: (3, 3) its intrinsics.
            T_cam_from_map: (4, 4) the pose to refine.
            points: (N, 3) map points around the view (a crop: the rendering's cost is
                linear in N), map frame.
            colors: (N, 3) uint8 RGB of ``points``.
            spacing: the map's point spacing (m, ``map_spacing``).
        Returns:
            an ``Alignment``; not aligned (the pose unchanged) when the rendering has no
            corners, too few are followed, PnP finds fewer than ``min_inliers`` inliers, or
            the refined pose lies beyond ``max_correction_*`` of the given one.
        """
        t0 = time.perf_counter()
        cfg = self.cfg
        T0 = np.asarray(T_cam_from_map, np.float64)
        points = np.asarray(points, np.float32).reshape(-1, 3)
        colors = np.asarray(colors, np.uint8).reshape(-1, 3)
        if len(points) != len(colors):
            raise ValueError(f"alignment needs one colour per point, got {len(points)} points "
                             f"and {len(colors)} colours")
        cloud = ColoredCloud(points, colors, np.ones(len(points), np.int64), float(spacing))
        size = scaled_size(gray.shape, cfg.scale)
        K_small = scaled_intrinsics(K, cfg.scale)
        small = cv2.resize(gray, size[::-1], interpolation=cv2.INTER_AREA)
        T = T0
        for _ in range(cfg.rounds):
            step = self._round(small, K, K_small, T, cloud)
            if isinstance(step, str):
                return Alignment(False, T0, reason=step, ms=_ms(t0))
            T_before, (T, pixels, world, num_followed) = T, step
            step_m, step_deg = pose_jump(T_before, T)
            if step_m < cfg.converged_m and step_deg < cfg.converged_deg:
                break
        moved_m, moved_deg = pose_jump(T0, T)
        if moved_m > cfg.max_correction_m or moved_deg > cfg.max_correction_deg:
            return Alignment(False, T0, len(pixels), num_followed,
                             f"it would move the pose {moved_m:.2f} m / {moved_deg:.1f} deg "
                             f"(> {cfg.max_correction_m} m / {cfg.max_correction_deg} deg)",
                             _ms(t0))
        return Alignment(True, T, len(pixels), num_followed, "", _ms(t0), pixels, world)

    def _round(self, small: np.ndarray, K: np.ndarray, K_small: np.ndarray, T: np.ndarray,
               cloud: ColoredCloud):
        """One render -> follow -> PnP round at ``T``: (pose, (M,2) inlier camera pixels,
        (M,3) their map points, corners followed), or the reason it failed (str)."""
        cfg = self.cfg
        T_map_from_cam = invert_transform(T)
        view = render_view(cloud, T_map_from_cam, K_small, small.shape, cfg.render)
        rendered = cv2.cvtColor(view.image, cv2.COLOR_RGB2GRAY)
        mask = view.valid.astype(np.uint8) * 255
        if cfg.edge_px:
            mask = cv2.erode(mask, np.ones((2 * cfg.edge_px + 1,) * 2, np.uint8))
        corners = cv2.goodFeaturesToTrack(rendered, cfg.corners, cfg.corner_quality,
                                          cfg.corner_distance, mask=mask)
        if corners is None:
            return "the map's rendering at the pose has no corners"
        corners = corners.reshape(-1, 2)
        lk = dict(winSize=(cfg.window, cfg.window), maxLevel=cfg.levels - 1,
                  criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        ahead, ok, _ = cv2.calcOpticalFlowPyrLK(rendered, small, corners.reshape(-1, 1, 2),
                                                None, **lk)
        back, ok_back, _ = cv2.calcOpticalFlowPyrLK(small, rendered, ahead, None, **lk)
        ahead, back = ahead.reshape(-1, 2), back.reshape(-1, 2)
        good = (ok.ravel() == 1) & (ok_back.ravel() == 1)
        good &= np.linalg.norm(back - corners, axis=1) <= cfg.max_forward_backward_px
        col, row = np.round(corners[good]).astype(np.int64).T
        depth = view.depth[row, col]
        has_depth = depth > 0
        followed = int(has_depth.sum())
        if followed < cfg.min_inliers:
            return f"{followed} of {len(corners)} corners of the map's rendering followed"
        world = lift_pixels(corners[good][has_depth], depth[has_depth], K_small, T_map_from_cam)
        # pixel centres stay aligned between the scales (as scaled_intrinsics keeps them)
        pixels = (ahead[good][has_depth].astype(np.float64) + 0.5) / cfg.scale - 0.5
        pnp = solve_pnp(pixels, world, K,
                        PnPConfig(iterations=cfg.iterations, reprojection_error=cfg.reprojection_px,
                                  min_inliers=cfg.min_inliers, refine="cauchy",
                                  refine_scale=cfg.reprojection_px), seed=T)
        if not pnp.registered:
            return f"PnP over {followed} followed corners: {pnp.num_inliers} inliers"
        return pnp.T_cam_from_cloud, pixels[pnp.inliers], world[pnp.inliers], followed


def _ms(t0: float) -> float:
    return 1000.0 * (time.perf_counter() - t0)
