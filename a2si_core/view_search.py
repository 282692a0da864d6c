"""Global search of a coloured map by renderings at candidate viewpoints (no prior pose).

Why: the network's global search (``localization.grid_crops`` + ``registrar.search_map``)
registers the image against map crops with no idea where the camera is, and in rooms the
network never saw it rarely finds the pose (MODEL_CARD.md), while the view step
(``view_matching``) registers almost every image from a viewpoint within about 0.4 m and
20 deg of the camera. So the search here looks for such a viewpoint:

1. ``candidate_viewpoints``: camera poses over the map's free space. Positions on a grid of
   pitch ``position_step`` over the map's extent widened by ``expand`` (an RGB-D camera stands
   back from what it sees), at least ``clearance`` from every map point; at each, ``yaw_steps``
   headings around the map's ``up`` axis at each of ``pitches_deg``, the camera upright (its
   image's down along -up). A pose is kept when enough surface (20 cm cells of the map, not
   hidden behind nearer ones) lies in its view at ``depth_min``-``depth_max`` and little
   nearer; the kept poses, most surface
   first, are thinned so that none lies within ``nms_m`` and ``nms_deg`` of a better one, at
   most ``max_views``, and put in coverage order (``coverage_order``): any first part of the
   list spreads over the free space and the headings, so an index of its first views already
   serves a search while the rest is built.
2. ``view_index.ViewIndex.build``: each viewpoint's rendering (``novel_views.render_view``
   of the map's points in its frustum, at the view step's scale) gets ALIKED keypoints, and
   each keypoint with a rendered depth its map point. Built once per map and camera (minutes
   for a kitchen on this 2-core CPU: the Localizer builds it on worker threads), optionally
   cached on disk keyed by the map's content, the intrinsics and these settings.
3. ``view_index.ViewIndex.retrieve``: a bag of visual words (``view_vocabulary``, learnt from
   the index's own descriptors) ranks every view in milliseconds; the ``prefilter_views`` best
   ranked are then scored, the image's ALIKED descriptors against each view's first
   ``retrieval_keypoints``: a view scores its mutual nearest matches of cosine
   ``>= min_similarity`` (the strict cosine keeps chance matches, which every view has a few
   hundred of, out of the score). The ``top_views`` best views are then matched in full (mutual
   nearest over all their keypoints) and PnP-RANSAC over those 2-D-3-D matches gives each a
   pose; the poses with at least ``min_inliers`` PnP inliers, most inliers first, are the
   search's hypotheses.

The caller (``Localizer``) registers the image at the best hypothesis as at any prior (the crop
there, the view step first, the acceptance gate), so a hypothesis is never published unchecked.
Poses are ``T_cam_from_map``, frames as in docs/ARCHITECTURE.md. Nothing here sees depth
images or ground truth.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from a2si_core.localization import far_outliers

# Surface is counted in cells of this side (m): one sample per occupied cell, so a count is
# an area, whatever the map's point density.
_SURFACE_CELL_M = 0.2
# Candidate poses are scored per position against the surface cells within reach; this many
# positions at most (a map whose free space needs more raises, naming the numbers).
MAX_POSITIONS = 50_000


# Occlusion of the surface samples is judged on a coarse grid of the image (bins of ~1/16 of
# its width): a sample counts as seen when it is within this of the nearest sample in its bin
# (a wall hides the room behind it; a counter's front and top both show).
_OCCLUSION_BINS = 16
_OCCLUSION_SLACK_M = 0.3
# Coverage order: a heading difference of one radian weighs as this many metres between
# positions (one 30-deg heading step ~ one 0.5 m position step).
_HEADING_M_PER_RAD = 1.0
# A position scores the surface samples within this many depth_max of it: a frustum's far
# corners at depth_max lie within 1.2-1.8 depth_max for fields of view up to ~110 deg.
_REACH = 1.8


@dataclass(frozen=True)
class ViewSearchConfig:
    """Settings of the global view search (module docstring); the node's parameters set
    ``up`` and ``max_views``, the rest are fixed here."""
    # The map frame's up axis (REP 103: z up). Viewpoints turn around it and keep the camera
    # upright; a map whose frame is tilted by more than ~15 deg needs it set.
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    # Camera positions: grid pitch (m), how far beyond the map's extent (1st-99th percentile
    # per axis), and the free space a position needs around it.
    position_step: float = 0.5
    expand: float = 1.0
    clearance: float = 0.3
    # Headings per position (every 30 deg) and pitches (level, and 25 deg down as a handheld
    # or robot camera looking at a counter or the floor ahead).
    yaw_steps: int = 12
    pitches_deg: tuple[float, ...] = (0.0, -25.0)
    # A viewpoint sees the surface between these depths (the view step's working range:
    # nearer renderings are a few splats, farther ones too coarse) ...
    depth_min: float = 0.5
    depth_max: float = 3.5
    # ... at least this much of it (m^2, counted in 20 cm cells: ~40 % of a 2 m view) ...
    min_surface_m2: float = 1.5
    # ... and at most this share of what it sees nearer than depth_min (a wall at its nose).
    max_near_share: float = 0.2
    # Thinning: a viewpoint within both of these of a better one is dropped; at most
    # max_views are kept (each costs a rendering and its keypoints once, ~0.15 s here, and
    # ~270 KB of index (1,024 float16 descriptors and their points)).
    nms_m: float = 0.25
    nms_deg: float = 15.0
    max_views: int = 1000
    # Rendering scale (the view step's) and keypoints per rendering.
    scale: float = 0.5
    max_keypoints: int = 1024
    # Retrieval: a bag of this many visual words (view_vocabulary, learnt from the index's
    # descriptors) ranks every view, and the prefilter_views best ranked are scored by their
    # matches; the score: each view's first (strongest) keypoints against the image, and the
    # cosine a mutual nearest match needs to count. 2,048 words and 100 views: chosen on the
    # kitchen_other tune bag, where the best-scored view always ranked within the first 35
    # (docs/experiments.md, 2026-12-24 seventh session).
    vocabulary_words: int = 2048
    prefilter_views: int = 100
    retrieval_keypoints: int = 256
    min_similarity: float = 0.75
    # The best views matched in full, PnP over their matches (pixels of the image) and the
    # inliers a hypothesis needs (the registration at it then needs the view step's own).
    top_views: int = 5
    reprojection_px: float = 6.0
    iterations: int = 1000
    min_inliers: int = 12

    def __post_init__(self) -> None:
        up = np.asarray(self.up, np.float64)
        if up.shape != (3,) or not np.isfinite(up).all() or np.linalg.norm(up) < 1e-6:
            raise ValueError(f"up must be a non-zero 3-vector, got {self.up}")
        for name in ("position_step", "clearance", "depth_min", "depth_max", "scale",
                     "nms_m", "reprojection_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.depth_max > self.depth_min:
            raise ValueError(f"depth_max {self.depth_max} must exceed depth_min {self.depth_min}")
        if self.expand < 0 or self.min_surface_m2 < 0 or not 0 <= self.max_near_share <= 1:
            raise ValueError("expand and min_surface_m2 must be >= 0, max_near_share in [0, 1]")
        for name in ("yaw_steps", "max_views", "max_keypoints", "vocabulary_words",
                     "prefilter_views", "retrieval_keypoints", "top_views", "iterations"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.min_similarity <= 1:
            # > 0: the index's zero padding (similarity 0) must never count as a match
            raise ValueError(f"min_similarity must be in (0, 1], got {self.min_similarity}")
        if self.min_inliers < 4 or not self.pitches_deg:
            raise ValueError("min_inliers must be >= 4 and pitches_deg non-empty")
        if not self.scale <= 1:
            raise ValueError(f"scale must be in (0, 1], got {self.scale}")


def upright_rotations(up: np.ndarray, yaw_steps: int, pitches_deg: tuple[float, ...]
                      ) -> np.ndarray:
    """(yaw_steps * len(pitches), 3, 3) ``R_map_from_cam`` of upright cameras (OpenCV axes:
    x right, y down along -up, z forward) at every heading and pitch (negative: down)."""
    up = np.asarray(up, np.float64) / np.linalg.norm(up)
    seed = np.eye(3)[np.argmin(np.abs(up))]           # the axis least along up
    east = np.cross(up, seed)
    east /= np.linalg.norm(east)
    north = np.cross(up, east)
    out = []
    for k in range(yaw_steps):
        yaw = 2 * np.pi * k / yaw_steps
        for pitch in np.deg2rad(np.asarray(pitches_deg, np.float64)):
            heading = np.cos(yaw) * east + np.sin(yaw) * north
            forward = np.cos(pitch) * heading + np.sin(pitch) * up
            right = np.cross(forward, up)
            right /= np.linalg.norm(right)
            out.append(np.stack([right, np.cross(forward, right), forward], axis=1))
    return np.array(out)


def candidate_viewpoints(points: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
                         cfg: ViewSearchConfig) -> list[np.ndarray]:
    """Step 1 of the module docstring: (4, 4) ``T_map_from_cam`` viewpoints in coverage order
    (the one that sees the most surface first).

    Args:
        points: (N, 3) map points (far outliers are ignored).
        K: (3, 3) intrinsics of the camera at ``image_size`` (H, W).
    Raises:
        ValueError: the free space needs more than ``MAX_POSITIONS`` positions at this pitch.
    """
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    pts = pts[~far_outliers(pts)] if len(pts) > 10 else pts
    if len(pts) == 0:
        return []
    cells = np.unique(np.floor(pts / _SURFACE_CELL_M).astype(np.int64), axis=0)
    surface = (cells + 0.5) * _SURFACE_CELL_M                 # (S, 3) one sample per cell
    lo = np.percentile(pts, 1, axis=0) - cfg.expand
    hi = np.percentile(pts, 99, axis=0) + cfg.expand
    axes = [np.arange(lo[d] + cfg.position_step / 2, hi[d], cfg.position_step) for d in range(3)]
    count = int(np.prod([max(len(a), 1) for a in axes]))
    if count > MAX_POSITIONS:
        raise ValueError(f"the map's extent {np.round(hi - lo, 1).tolist()} m needs {count} "
                         f"camera positions at {cfg.position_step} m (> {MAX_POSITIONS}): "
                         f"raise the position step or crop the map")
    positions = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    free = cKDTree(pts).query(positions, distance_upper_bound=cfg.clearance)[0] > cfg.clearance
    positions = positions[free]
    rotations = upright_rotations(np.asarray(cfg.up), cfg.yaw_steps, cfg.pitches_deg)
    surface_tree = cKDTree(surface)
    h, w = image_size
    min_cells = cfg.min_surface_m2 / _SURFACE_CELL_M ** 2
    scored = []                                               # (cells seen, T_map_from_cam)
    for position, near in zip(positions,
                              surface_tree.query_ball_point(positions, cfg.depth_max * _REACH)):
        if len(near) < min_cells:
            continue
        local = surface[near] - position                      # (M, 3)
        cam = np.einsum("md,odk->omk", local, rotations)      # (O, M, 3) camera coordinates
        z = cam[..., 2]
        zs = np.maximum(z, 1e-6)
        u = cam[..., 0] / zs * K[0, 0] + K[0, 2]
        v = cam[..., 1] / zs * K[1, 1] + K[1, 2]
        in_view = (z > 0.05) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
        in_view &= _unoccluded(u, v, z, in_view, h, w)
        seen = (in_view & (z >= cfg.depth_min) & (z <= cfg.depth_max)).sum(axis=1)
        nearer = (in_view & (z < cfg.depth_min)).sum(axis=1)
        for o in np.flatnonzero((seen >= min_cells)
                                & (nearer <= cfg.max_near_share * in_view.sum(axis=1))):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = rotations[o], position
            scored.append((int(seen[o]), T))
    scored.sort(key=lambda s: -s[0])
    kept: list[np.ndarray] = []
    kept_pos = np.zeros((0, 3))
    kept_fwd = np.zeros((0, 3))
    cos_nms = np.cos(np.deg2rad(cfg.nms_deg))
    for _, T in scored:
        if len(kept):
            close = np.linalg.norm(kept_pos - T[:3, 3], axis=1) < cfg.nms_m
            # upright cameras differ by their viewing direction alone
            if np.any(close & (kept_fwd @ T[:3, 2] > cos_nms)):
                continue
        kept.append(T)
        kept_pos = np.vstack([kept_pos, T[:3, 3]])
        kept_fwd = np.vstack([kept_fwd, T[:3, 2]])
        if len(kept) >= cfg.max_views:
            break
    return [kept[i] for i in coverage_order(np.array(kept))] if kept else []


def coverage_order(T_map_from_cam: np.ndarray) -> np.ndarray:
    """(V,) an order of the (V, 4, 4) poses in which every next one is the farthest from all
    before it (farthest-point order; distance: between positions plus ``_HEADING_M_PER_RAD``
    times the chord between viewing directions), starting with the first pose."""
    V = len(T_map_from_cam)
    if V == 0:
        return np.zeros(0, np.int64)
    X = np.concatenate([T_map_from_cam[:, :3, 3],
                        _HEADING_M_PER_RAD * T_map_from_cam[:, :3, 2]], axis=1)     # (V, 6)
    order = np.zeros(V, np.int64)
    nearest = np.linalg.norm(X - X[0], axis=1)            # distance to the chosen so far
    nearest[0] = -1.0
    for k in range(1, V):
        i = int(np.argmax(nearest))
        order[k] = i
        nearest = np.minimum(nearest, np.linalg.norm(X - X[i], axis=1))
        nearest[i] = -1.0
    return order


def _unoccluded(u: np.ndarray, v: np.ndarray, z: np.ndarray, in_view: np.ndarray, h: int,
                w: int) -> np.ndarray:
    """(O, M) bool: the in-view samples within ``_OCCLUSION_SLACK_M`` of the nearest one in
    their image bin (a z-buffer at the resolution of the surface samples)."""
    bins_x = _OCCLUSION_BINS
    bins_y = max(1, round(_OCCLUSION_BINS * h / w))
    bx = np.clip((u * (bins_x / w)).astype(np.int64), 0, bins_x - 1)
    by = np.clip((v * (bins_y / h)).astype(np.int64), 0, bins_y - 1)
    views = np.arange(len(z))[:, None]
    flat = (views * (bins_x * bins_y) + by * bins_x + bx)[in_view]
    nearest = np.full(len(z) * bins_x * bins_y, np.inf)
    np.minimum.at(nearest, flat, z[in_view])
    front = np.zeros_like(in_view)
    front[in_view] = z[in_view] <= nearest[flat] + _OCCLUSION_SLACK_M
    return front
