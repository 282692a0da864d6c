"""Point backbone: KPFCNN, the KPConv encoder-decoder, in pure PyTorch.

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

Its input, the numpy/scipy point pyramid, is built in ``point_pyramid``; the convolution in
``kpconv``; the patches over its superpoints in ``superpoints``. ``PointPyramid``,
``build_point_pyramid``, ``superpoint_patches`` and ``gather_rows`` stay importable from here,
where the model and the registrar import them.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from a2si_core.config import PointBackboneConfig
from a2si_core.model.kpconv import KPConv, gather_rows, kernel_disposition, kp_influence
from a2si_core.model.point_pyramid import PointPyramid, build_point_pyramid, check_point_config
from a2si_core.model.superpoints import superpoint_patches

__all__ = ["KPFCNN", "ConvBlock", "PointGroupNorm", "PointPyramid", "ResidualBlock",
           "UnaryBlock", "build_point_pyramid", "gather_rows", "superpoint_patches"]

_LEAKY_SLOPE = 0.1
_COLOR_INPUT_CHANNELS = 5       # [1, has_color, r, g, b] (``PointBackboneConfig.use_color``)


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
        check_point_config(cfg)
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
