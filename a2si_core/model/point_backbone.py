"""Point backbone: KPConv / KPFCNN in pure PyTorch, with a numpy/scipy point pyramid.

Pre-processing (numpy/scipy, once per cloud, outside autograd):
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

Network (``KPFCNN``, sized by ``PointBackboneConfig``): the input feature is the constant 1,
or with ``use_color`` [1, has_color, r, g, b] ([1, 0, 0, 0, 0] for a cloud without colour,
and in training mode for a coloured one with probability ``color_dropout``).
    stage 0: KPConv block (Cin -> C0/2), residual block (C0/2 -> C0)             at level 0
    stage l: strided residual block (C_{l-1}, level l-1 -> l), residual (C_{l-1} -> C_l),
             residual (C_l -> C_l)                                            at level l
    coarse head: linear C_last -> coarse_channels at the last level (the superpoints)
    decoder: nearest upsampling + skip concatenation + unary block, level by level down to
             ``fine_stage``; fine head: linear -> fine_channels.
Residual blocks are bottlenecks (unary -> KPConv at a quarter of the output width -> unary),
GroupNorm + LeakyReLU throughout; strided shortcuts max-pool over the subsampling neighbours.

KPConv: rigid kernel points (``kernel_disposition``: one at the centre, the others spread by a
deterministic repulsion optimisation, scaled so their mean distance from the centre is
``kernel_extent`` x the radius), linear influence max(0, 1 - d / sigma), radius and sigma =
``radius_factor`` / ``sigma_factor`` x the voxel of the level, output divided by the number of
real neighbours so sparse and dense regions give comparable magnitudes. The influence depends
only on geometry: KPFCNN computes it once per neighbour set per forward for all its KPConvs.
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from scipy.spatial import cKDTree

from a2si_core.config import PointBackboneConfig

_LEAKY_SLOPE = 0.1
_COLOR_INPUT_CHANNELS = 5       # [1, has_color, r, g, b] (``PointBackboneConfig.use_color``)


def gather_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x[index]`` for a long ``index`` of any shape: (N, *F) -> (*index.shape, *F).

    ``index_select`` of contiguous rows on the flattened index is 5-15x faster on CPU than
    advanced indexing with a multi-dimensional index tensor, and gives the same values (and
    gradients). Point features leave ``PointGroupNorm`` channel-major (a transposed view), so
    they are made row-contiguous first: one copy of (N, C), far cheaper than gathering
    (M*H, C) strided rows.
    """
    return x.contiguous().index_select(0, index.reshape(-1)).view(*index.shape, *x.shape[1:])


# --------------------------------------------------------------------------------------------
# Pre-processing: voxel grids, neighbours, the pyramid
# --------------------------------------------------------------------------------------------

def _as_points(points, what: str) -> np.ndarray:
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
    _check_config(cfg)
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


def _check_config(cfg: PointBackboneConfig) -> None:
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


# --------------------------------------------------------------------------------------------
# KPConv and blocks
# --------------------------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def kernel_disposition(num_points: int) -> np.ndarray:
    """Deterministic, well-spread kernel points: (num_points, 3) float64.

    One point sits at the centre; the others minimise sum 1/d_ij (all pairs, centre included)
    + sum |x_i|^2 by gradient descent from a Fibonacci sphere. The repulsion spreads them, the
    quadratic term holds them in a shell. The result is rescaled so that the non-centre
    points' mean distance from the centre is 1.
    """
    if num_points < 1:
        raise ValueError(f"kernel_points must be >= 1, got {num_points}")
    if num_points == 1:
        return np.zeros((1, 3))
    n = num_points - 1
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    azimuth = np.pi * (1.0 + 5.0 ** 0.5) * i
    x = 0.5 * np.stack([np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth),
                        np.cos(polar)], axis=1)                        # (n, 3)
    step = 0.01
    for _ in range(2000):
        allp = np.vstack([np.zeros((1, 3)), x])                       # (n+1, 3)
        diff = x[:, None, :] - allp[None, :, :]                       # (n, n+1, 3)
        dist = np.linalg.norm(diff, axis=-1)
        dist[np.arange(n), np.arange(n) + 1] = np.inf                 # no self-repulsion
        grad = -(diff / dist[..., None] ** 3).sum(axis=1) + 2.0 * x   # dE/dx
        x = x - step * grad
    x = x / np.linalg.norm(x, axis=1).mean()
    return np.vstack([np.zeros((1, 3)), x])


def kp_influence(q_points: torch.Tensor, s_points: torch.Tensor, neighbor_indices: torch.Tensor,
                 kernel_points: torch.Tensor, sigma: float) -> torch.Tensor:
    """Linear kernel influence max(0, 1 - |x_h - k| / sigma), divided by the neighbour count.

    It depends only on geometry, so KPFCNN computes it once per (level, neighbour set) and
    every KPConv there reuses it; dividing by the number of real neighbours here (rather than
    after each convolution) is the same normalisation at no extra cost. Computed in float32
    even under autocast: squared distances of a few centimetres lose too much in half precision.

    Args:
        q_points: (M, 3) query points.
        s_points: (N, 3) support points.
        neighbor_indices: (M, H) long into s_points, padded with N.
        kernel_points: (Kp, 3) kernel point offsets.
        sigma: influence distance.

    Returns:
        (M, H, Kp) float32 influence; exactly 0 for padded neighbours.
    """
    num_support = s_points.shape[0]
    valid = neighbor_indices < num_support                                    # (M, H)
    with torch.autocast(device_type=q_points.device.type, enabled=False):
        rel = (gather_rows(s_points.float(), neighbor_indices.clamp_max(num_support - 1))
               - q_points.float().unsqueeze(1))                               # (M, H, 3)
        kp = kernel_points.float()
        # |r - k|^2 = |r|^2 + |k|^2 - 2 r.k as one (M*H, 3) x (3, Kp) product: a single
        # matmul is far cheaper than M batched (H, 3) x (3, Kp) ones.
        flat = rel.view(-1, 3)                                                # (M*H, 3)
        sq = torch.addmm(flat.square().sum(-1, keepdim=True) + kp.square().sum(-1), flat,
                         kp.t(), alpha=-2.0).view(*rel.shape[:2], kp.shape[0])
        dist = sq.clamp_min_(0.0).sqrt_()                                     # (M, H, Kp)
        scale = valid.float() / (sigma * valid.sum(dim=1, keepdim=True).clamp_min(1).float())
        return dist.neg_().add_(sigma).clamp_min_(0.0).mul_(scale.unsqueeze(-1))


class KPConv(nn.Module):
    """Rigid kernel point convolution (weights only; geometry comes as ``kp_influence``)."""

    def __init__(self, in_channels: int, out_channels: int, num_kernel_points: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(num_kernel_points, in_channels, out_channels))
        nn.init.kaiming_uniform_(self.weight.view(-1, out_channels).t(), a=5 ** 0.5)

    def forward(self, s_feats: torch.Tensor, gather_indices: torch.Tensor,
                influence: torch.Tensor) -> torch.Tensor:
        """Convolve support features at the query points.

        Args:
            s_feats: (N, Cin) support features.
            gather_indices: (M, H) long into s_feats with no padding value: padded slots point
                at any real row (their influence is 0), which saves padding the features.
            influence: (M, H, Kp) from ``kp_influence``.

        Returns:
            (M, Cout)
        """
        nb_feats = gather_rows(s_feats, gather_indices)                        # (M, H, Cin)
        weighted = influence.to(nb_feats.dtype).transpose(1, 2) @ nb_feats     # (M, Kp, Cin)
        return weighted.flatten(1) @ self.weight.flatten(0, 1).to(weighted.dtype)  # (M, Cout)


@dataclass
class _Geometry:
    """Neighbour indices and kernel influence shared by every KPConv on one neighbour set."""

    indices: torch.Tensor    # (M, H) long into the support, pad = N
    gather: torch.Tensor     # (M, H) the same with padding clamped to a real row
    influence: torch.Tensor  # (M, H, Kp)


class PointGroupNorm(nn.Module):
    """GroupNorm over all points of a cloud: (N, C) -> (N, C)."""

    def __init__(self, groups: int, channels: int):
        super().__init__()
        if channels % groups != 0:
            raise ValueError(f"{channels} point channels are not divisible by num_groups={groups}")
        self.norm = nn.GroupNorm(groups, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, C) -> (N, C), normalised per group over all N points (a channel-major view)."""
        return self.norm(x.t().unsqueeze(0)).squeeze(0).t()


class UnaryBlock(nn.Module):
    """Per-point linear + GroupNorm (+ LeakyReLU)."""

    def __init__(self, in_channels: int, out_channels: int, groups: int, act: bool = True):
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=False)
        self.norm = PointGroupNorm(groups, out_channels)
        self.act = act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, Cin) -> (N, Cout)."""
        x = self.norm(self.linear(x))
        return F.leaky_relu(x, _LEAKY_SLOPE) if self.act else x


def _geometry_key(level: int, strided: bool) -> tuple[int, bool]:
    """Which neighbour set a block convolves over: level l, or strided from l-1 into l."""
    return level, strided


class ConvBlock(nn.Module):
    """KPConv + GroupNorm + LeakyReLU at one level."""

    def __init__(self, in_channels: int, out_channels: int, cfg: PointBackboneConfig, level: int):
        super().__init__()
        self.key = _geometry_key(level, False)
        self.conv = KPConv(in_channels, out_channels, cfg.kernel_points)
        self.norm = PointGroupNorm(cfg.num_groups, out_channels)

    def forward(self, feats: torch.Tensor, geometry: dict) -> torch.Tensor:
        """feats (N_l, Cin) -> (N_l, Cout)."""
        geo = geometry[self.key]
        return F.leaky_relu(self.norm(self.conv(feats, geo.gather, geo.influence)), _LEAKY_SLOPE)


class ResidualBlock(nn.Module):
    """Bottleneck residual block: unary -> KPConv (Cout/4) -> unary, plus a shortcut.

    Strided (level l-1 -> l): the KPConv uses level l-1's radius and the subsampling
    neighbours; the shortcut max-pools level l-1 features over the same neighbours.
    """

    def __init__(self, in_channels: int, out_channels: int, cfg: PointBackboneConfig, level: int,
                 strided: bool = False):
        super().__init__()
        mid = out_channels // 4
        if mid < 1:
            raise ValueError(f"residual block width {out_channels} too small (needs >= 4)")
        g = cfg.num_groups
        self.key = _geometry_key(level, strided)
        self.strided = strided
        self.unary1 = UnaryBlock(in_channels, mid, g) if in_channels != mid else nn.Identity()
        self.conv = KPConv(mid, mid, cfg.kernel_points)
        self.conv_norm = PointGroupNorm(g, mid)
        self.unary2 = UnaryBlock(mid, out_channels, g, act=False)
        self.shortcut = (UnaryBlock(in_channels, out_channels, g, act=False)
                         if in_channels != out_channels else nn.Identity())

    def forward(self, feats: torch.Tensor, geometry: dict) -> torch.Tensor:
        """feats (N_s, Cin) at the support level -> (N_q, Cout) at this block's level."""
        geo = geometry[self.key]
        x = self.unary1(feats)                                                 # (N_s, mid)
        x = F.leaky_relu(self.conv_norm(self.conv(x, geo.gather, geo.influence)), _LEAKY_SLOPE)
        x = self.unary2(x)                                                     # (N_q, Cout)
        skip = feats
        if self.strided:
            padded = torch.cat([feats, feats.new_zeros((1, feats.shape[1]))], dim=0)
            # Neighbour-major gather: reducing over the leading dim is ~3x faster on CPU.
            skip = gather_rows(padded, geo.indices.t()).amax(dim=0)            # (N_q, Cin)
        return F.leaky_relu(x + self.shortcut(skip), _LEAKY_SLOPE)


class KPFCNN(nn.Module):
    """KPConv encoder-decoder: superpoint (coarse) and fine point features."""

    def __init__(self, cfg: PointBackboneConfig):
        super().__init__()
        _check_config(cfg)
        if cfg.stage_channels[0] % 2:
            raise ValueError(f"point.stage_channels[0] must be even, got {cfg.stage_channels[0]}")
        self.cfg = cfg
        ch = cfg.stage_channels
        # Every KPConv of a level shares one rigid kernel, scaled to that level's radius.
        unit_kernel = torch.from_numpy(kernel_disposition(cfg.kernel_points)).float()
        radii = [cfg.radius_factor * cfg.input_voxel * 2 ** lv for lv in range(cfg.num_stages)]
        self.register_buffer("kernel_points", torch.stack(
            [unit_kernel * cfg.kernel_extent * r for r in radii]), persistent=False)  # (L, Kp, 3)
        self.sigmas = [cfg.sigma_factor * cfg.input_voxel * 2 ** lv for lv in range(cfg.num_stages)]

        self.encoders = nn.ModuleList([nn.ModuleList([
            ConvBlock(_COLOR_INPUT_CHANNELS if cfg.use_color else 1, ch[0] // 2, cfg, 0),
            ResidualBlock(ch[0] // 2, ch[0], cfg, 0),
        ])])
        for level in range(1, cfg.num_stages):
            self.encoders.append(nn.ModuleList([
                ResidualBlock(ch[level - 1], ch[level - 1], cfg, level, strided=True),
                ResidualBlock(ch[level - 1], ch[level], cfg, level),
                ResidualBlock(ch[level], ch[level], cfg, level),
            ]))
        self.coarse_head = nn.Linear(ch[-1], cfg.coarse_channels)
        # decoders[i] fuses level (L-1-i) into level (L-2-i), down to fine_stage.
        self.decoders = nn.ModuleList([
            UnaryBlock(ch[level + 1] + ch[level], ch[level], cfg.num_groups)
            for level in range(cfg.num_stages - 2, cfg.fine_stage - 1, -1)])
        self.fine_head = nn.Linear(ch[cfg.fine_stage], cfg.fine_channels)

    def _geometry(self, pyramid: PointPyramid) -> dict:
        """Kernel influence of every neighbour set, computed once per forward."""
        geometry = {}
        for level in range(pyramid.num_levels):
            sets = [(_geometry_key(level, False), pyramid.points[level],
                     pyramid.neighbors[level], level)]
            if level > 0:
                sets.append((_geometry_key(level, True), pyramid.points[level - 1],
                             pyramid.subsampling[level - 1], level - 1))
            for key, support, idx, kernel_level in sets:
                influence = kp_influence(pyramid.points[level], support, idx,
                                         self.kernel_points[kernel_level],
                                         self.sigmas[kernel_level])
                geometry[key] = _Geometry(idx, idx.clamp_max(support.shape[0] - 1), influence)
        return geometry

    def input_features(self, pyramid: PointPyramid) -> torch.Tensor:
        """(N_0, 1) ones, or with ``use_color`` (N_0, 5) [1, has_color, r, g, b].

        Colour dropout (training mode only) draws from torch's global generator, which the
        trainer seeds per step, so a resumed run drops the same samples' colours.
        """
        points0 = pyramid.points[0]
        ones = points0.new_ones((points0.shape[0], 1))
        if not self.cfg.use_color:
            return ones
        colors = pyramid.colors
        if (colors is not None and self.training and self.cfg.color_dropout > 0
                and float(torch.rand(())) < self.cfg.color_dropout):
            colors = None
        if colors is None:
            return torch.cat([ones, points0.new_zeros((points0.shape[0], 4))], dim=1)
        return torch.cat([ones, ones, colors.to(points0.dtype)], dim=1)

    def forward(self, pyramid: PointPyramid) -> tuple[torch.Tensor, torch.Tensor]:
        """Extract superpoint and fine point features.

        Args:
            pyramid: PointPyramid with cfg.num_stages levels (on the model's device).

        Returns:
            pcd_feats_c: (N_c, coarse_channels) at the last level (the superpoints).
            pcd_feats_f: (N_f, fine_channels) at level cfg.fine_stage.
        """
        if pyramid.num_levels != self.cfg.num_stages:
            raise ValueError(f"pyramid has {pyramid.num_levels} levels, the KPFCNN expects "
                             f"{self.cfg.num_stages} (point.num_stages)")
        geometry = self._geometry(pyramid)
        feats = self.input_features(pyramid)                                   # (N_0, Cin)
        skips = []
        for encoder in self.encoders:
            for block in encoder:
                feats = block(feats, geometry)
            skips.append(feats)                                                # (N_l, C_l)
        pcd_feats_c = self.coarse_head(feats)                                  # (N_c, Cc)

        for decoder in self.decoders:
            level = len(skips) - 2
            up = gather_rows(feats, pyramid.upsampling[level][:, 0])           # (N_l, C_{l+1})
            feats = decoder(torch.cat([up, skips[level]], dim=1))              # (N_l, C_l)
            skips.pop()
        pcd_feats_f = self.fine_head(feats)                                    # (N_f, Cf)
        return pcd_feats_c, pcd_feats_f


# --------------------------------------------------------------------------------------------
# Superpoint patches
# --------------------------------------------------------------------------------------------

_CDIST_BLOCK = 1 << 22  # distance-matrix entries per chunk (bounds memory, not results)


def _nearest_superpoint(points_f: torch.Tensor, points_c: torch.Tensor,
                        use_tree: bool | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance (N_f,) float and index (N_f,) long of every fine point's nearest superpoint.

    On CPU a KD-tree over the superpoints (O(N_f log N_c)) is ~4x cheaper than the dense
    (N_f, N_c) distance matrix; on an accelerator the chunked dense matrix is the fast path
    (``use_tree=None`` picks by device). Both give the same nearest superpoint (up to exact
    distance ties) and distances equal up to float32 rounding.
    """
    if use_tree is None:
        use_tree = points_f.device.type == "cpu"
    if use_tree:
        dist, owner = cKDTree(points_c.detach().double().numpy()).query(
            points_f.detach().double().numpy(), k=1, workers=torch.get_num_threads())
        return (torch.from_numpy(np.asarray(dist, dtype=np.float32)).to(points_f.dtype),
                torch.from_numpy(np.asarray(owner, dtype=np.int64)))
    chunk = max(1, _CDIST_BLOCK // points_c.shape[0])
    nearest_dist, nearest = [], []
    for start in range(0, points_f.shape[0], chunk):
        d, i = torch.cdist(points_f[start:start + chunk], points_c).min(dim=1)
        nearest_dist.append(d)
        nearest.append(i)
    if not nearest:
        return points_f.new_zeros(0), torch.zeros(0, dtype=torch.long, device=points_f.device)
    return torch.cat(nearest_dist), torch.cat(nearest)


def superpoint_patches(points_f: torch.Tensor, points_c: torch.Tensor, max_points: int,
                       min_points: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest-superpoint partition of the fine points into bounded patches.

    Every fine point goes to its nearest superpoint; each patch keeps its ``max_points``
    nearest members, nearest first.

    Args:
        points_f: (N_f, 3) fine points.
        points_c: (N_c, 3) superpoints.
        max_points: points kept per patch.
        min_points: patches with fewer assigned points are masked out.

    Returns:
        patch_indices: (N_c, max_points) long into points_f, padded with N_f.
        patch_mask: (N_c,) bool, False where the patch has < min_points points.
    """
    if points_f.dim() != 2 or points_f.shape[1] != 3 or points_c.dim() != 2 or points_c.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got fine {tuple(points_f.shape)} and "
                         f"coarse {tuple(points_c.shape)}")
    if points_c.shape[0] == 0:
        raise ValueError("no superpoints")
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    num_f, num_c = points_f.shape[0], points_c.shape[0]
    device = points_f.device
    dist, owner = _nearest_superpoint(points_f, points_c)                     # (N_f,), (N_f,)

    # Sort by (owner, distance): stable sort on distance, then stable sort on owner.
    order = torch.sort(dist, stable=True).indices
    order = order[torch.sort(owner[order], stable=True).indices]
    counts = torch.bincount(owner, minlength=num_c)                            # (N_c,)
    starts = torch.cumsum(counts, 0) - counts
    sorted_owner = owner[order]
    rank = torch.arange(num_f, device=device) - starts[sorted_owner]           # within patch
    keep = rank < max_points
    patch_indices = torch.full((num_c, max_points), num_f, dtype=torch.long, device=device)
    patch_indices[sorted_owner[keep], rank[keep]] = order[keep]
    patch_mask = counts >= min_points
    return patch_indices, patch_mask
