"""The point pyramid KPFCNN runs on, built in numpy/scipy once per cloud, outside autograd
(the registrar builds it before the model and times it as its own stage):
- ``grid_subsample``: voxel centroids, one point per occupied voxel (``np.unique`` on packed
  integer voxel keys, O(N log N)).
- ``radius_neighbors``: ``scipy.spatial.cKDTree`` built on the support points (O(N log N)),
  queried with ``k=limit`` and ``distance_upper_bound=radius`` (O(Nq (log N + limit))); the
  result is nearest first and padded with ``len(support)``, so a fixed ``limit`` bounds memory
  and time exactly like the baseline's calibrated neighbour limits. Queries run on
  ``torch.get_num_threads()`` threads, so one setting governs the whole model.
- ``build_point_pyramid``: level 0 is the cloud voxelised at ``input_voxel`` (thinned to
  ``max_points`` with a fixed seed, so the same cloud always gives the same pyramid); level l
  uses voxel ``input_voxel * 2^l``. Per level: neighbours for the KPConvs at that level,
  subsampling neighbours (queries at l+1 in support l, radius of level l) for the strided
  KPConv, and nearest-point upsampling indices (level l into l+1) for the decoder. With
  ``use_color``, per-point colours are averaged into the level-0 voxels exactly as the
  positions are (same voxels, same thinning).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from a2si_core.config import PointBackboneConfig


def _as_points(points, what: str) -> np.ndarray:
    """``points`` as an (N, 3) array; empty, NaN/Inf or another shape is a ``ValueError``."""
    arr = np.asarray(points)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{what} must be (N, 3), got shape {arr.shape}")
    if arr.shape[0] == 0:
        raise ValueError(f"{what} is empty")
    if not np.isfinite(arr).all():
        raise ValueError(f"{what} contains NaN or Inf")
    return arr


def _voxel_groups(points: np.ndarray, voxel: float) -> tuple[np.ndarray, np.ndarray]:
    """Occupied voxels of a ``voxel``-sized grid: (N,) voxel of every point (0..M-1, in voxel
    key order) and (M,) point count per voxel."""
    if not voxel > 0:
        raise ValueError(f"voxel size must be > 0, got {voxel}")
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    if float(dims[0]) * float(dims[1]) * float(dims[2]) >= 2.0 ** 62:
        raise ValueError(f"cloud extent / voxel too large for the voxel grid ({dims.tolist()} cells)")
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return inverse.reshape(-1), counts


def _group_means(values: np.ndarray, inverse: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(N, C) float64 -> (M, C) float32 mean per voxel (``_voxel_groups``' output)."""
    sums = np.stack([np.bincount(inverse, weights=values[:, d], minlength=len(counts))
                     for d in range(values.shape[1])], axis=1)
    return (sums / counts[:, None]).astype(np.float32)


def grid_subsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Centroid of the points in every occupied voxel of a ``voxel``-sized grid.

    Args:
        points: (N, 3) float.
        voxel: voxel edge in the points' unit (> 0).

    Returns:
        (M, 3) float32, one row per occupied voxel, ordered by voxel key (deterministic).
    """
    pts = _as_points(points, "points").astype(np.float64)
    inverse, counts = _voxel_groups(pts, voxel)
    return _group_means(pts, inverse, counts)


def grid_subsample_colors(points: np.ndarray, colors: np.ndarray, voxel: float
                          ) -> tuple[np.ndarray, np.ndarray]:
    """``grid_subsample`` and the mean colour of each voxel's points (same voxels, same order).

    Args:
        points: (N, 3) float.
        colors: (N, 3) float RGB in [0, 1], one row per point.
        voxel: voxel edge in the points' unit (> 0).

    Returns:
        (M, 3) float32 centroids (equal to ``grid_subsample``'s) and (M, 3) float32 colours.
    """
    pts = _as_points(points, "points").astype(np.float64)
    colors = np.asarray(colors, dtype=np.float64)
    if colors.shape != pts.shape:
        raise ValueError(f"colors must be (N, 3) like the points {pts.shape}, got {colors.shape}")
    inverse, counts = _voxel_groups(pts, voxel)
    return _group_means(pts, inverse, counts), _group_means(colors, inverse, counts)


def radius_neighbors(queries, support, radius: float, limit: int,
                     tree: cKDTree | None = None) -> np.ndarray:
    """Up to ``limit`` support points within ``radius`` of every query, nearest first.

    Args:
        queries: (Nq, 3) float.
        support: (Ns, 3) float.
        radius: search radius (> 0).
        limit: neighbours kept per query (>= 1).
        tree: a cKDTree already built on ``support`` (saves the O(Ns log Ns) build).

    Returns:
        (Nq, limit) int64 indices into support, padded with Ns.
    """
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    if limit < 1:
        raise ValueError(f"neighbour limit must be >= 1, got {limit}")
    queries = _as_points(queries, "queries")
    support = _as_points(support, "support")
    if tree is None:
        tree = cKDTree(support)
    _, idx = tree.query(queries, k=limit, distance_upper_bound=radius, workers=torch.get_num_threads())
    return np.asarray(idx, dtype=np.int64).reshape(len(queries), limit)


@dataclass
class PointPyramid:
    """Multi-level point structure for KPFCNN (every field a list over levels)."""

    points: list[torch.Tensor]       # level l: (N_l, 3) float32; level 0 = input voxel grid
    neighbors: list[torch.Tensor]    # (N_l, K_l) long into level l, pad = N_l
    subsampling: list[torch.Tensor]  # l < L-1: (N_{l+1}, K_l) long into level l, pad = N_l
    upsampling: list[torch.Tensor]   # l < L-1: (N_l, 1) long into level l+1 (nearest, no pad)
    # (N_0, 3) float32 RGB in [0, 1], mean colour of each level-0 point's input points; None
    # for a cloud without colour, or when the config does not use colour (nothing reads it)
    colors: torch.Tensor | None = None

    @property
    def num_levels(self) -> int:
        """Number of levels (``PointBackboneConfig.num_stages``)."""
        return len(self.points)

    def to(self, device) -> "PointPyramid":
        """A copy with every tensor on ``device``."""
        levels = {f.name: [t.to(device) for t in getattr(self, f.name)]
                  for f in dataclasses.fields(self) if f.name != "colors"}
        return dataclasses.replace(
            self, colors=None if self.colors is None else self.colors.to(device), **levels)


def build_point_pyramid(points: np.ndarray, cfg: PointBackboneConfig,
                        colors: np.ndarray | None = None) -> PointPyramid:
    """Voxelise, thin deterministically, and build every level's neighbour structures.

    Args:
        points: (N, 3) float cloud (metres).
        cfg: point backbone config (voxel, stages, radius factor, neighbour limits, max_points).
        colors: optional (N, 3) float RGB in [0, 1] per point; carried (voxel means at level
            0) only with ``cfg.use_color``, ignored otherwise.

    Returns:
        PointPyramid with cfg.num_stages levels (CPU tensors).
    """
    check_point_config(cfg)
    level_colors = None
    if cfg.use_color and colors is not None:
        level, level_colors = grid_subsample_colors(points, colors, cfg.input_voxel)
    else:
        level = grid_subsample(points, cfg.input_voxel)
    if len(level) > cfg.max_points:
        rng = np.random.default_rng(cfg.thinning_seed)
        keep = np.sort(rng.choice(len(level), cfg.max_points, replace=False))
        level = level[keep]
        if level_colors is not None:
            level_colors = level_colors[keep]
    levels = [level]
    for stage in range(1, cfg.num_stages):
        levels.append(grid_subsample(levels[-1], cfg.input_voxel * 2 ** stage))

    trees = [cKDTree(pts) for pts in levels]
    neighbors, subsampling, upsampling = [], [], []
    for stage, pts in enumerate(levels):
        radius = cfg.radius_factor * cfg.input_voxel * 2 ** stage
        limit = cfg.neighbor_limits[stage]
        neighbors.append(radius_neighbors(pts, pts, radius, limit, trees[stage]))
        if stage + 1 < len(levels):
            subsampling.append(radius_neighbors(levels[stage + 1], pts, radius, limit, trees[stage]))
            # Nearest point one level up, with no radius: every point gets a decoder feature.
            _, nearest = trees[stage + 1].query(pts, k=1, workers=torch.get_num_threads())
            upsampling.append(np.asarray(nearest, dtype=np.int64).reshape(-1, 1))
    return PointPyramid(points=[torch.from_numpy(p) for p in levels],
                        neighbors=[torch.from_numpy(a) for a in neighbors],
                        subsampling=[torch.from_numpy(a) for a in subsampling],
                        upsampling=[torch.from_numpy(a) for a in upsampling],
                        colors=None if level_colors is None else torch.from_numpy(level_colors))


def check_point_config(cfg: PointBackboneConfig) -> None:
    """A ``ValueError`` naming the first inconsistent field of ``cfg`` (stages, voxel, ...)."""
    if cfg.num_stages < 1:
        raise ValueError(f"point.num_stages must be >= 1, got {cfg.num_stages}")
    for name in ("stage_channels", "neighbor_limits"):
        if len(getattr(cfg, name)) != cfg.num_stages:
            raise ValueError(f"point.{name} needs {cfg.num_stages} entries (num_stages), "
                             f"got {getattr(cfg, name)}")
    if not 0 <= cfg.fine_stage < cfg.num_stages:
        raise ValueError(f"point.fine_stage must be in [0, {cfg.num_stages}), got {cfg.fine_stage}")
    if not cfg.input_voxel > 0:
        raise ValueError(f"point.input_voxel must be > 0, got {cfg.input_voxel}")
    if cfg.max_points < 1:
        raise ValueError(f"point.max_points must be >= 1, got {cfg.max_points}")
    if not 0.0 <= cfg.color_dropout <= 1.0:
        raise ValueError(f"point.color_dropout must lie in [0, 1], got {cfg.color_dropout}")
