"""Image backbone: a ResNet encoder (BasicBlocks, GroupNorm, LeakyReLU) with an FPN decoder.

Layout (strides w.r.t. the network input):

    stem   conv7x7 s2                      -> 1/2, stem_channels
    stage1 BasicBlock x blocks_per_stage   -> 1/2, stage_channels[0]
    stage2 BasicBlock x n, first stride 2  -> 1/4, stage_channels[1]
    stage3 BasicBlock x n, first stride 2  -> 1/8, stage_channels[2]

    coarse = conv1x1(stage3) (linear projection)            -> 1/8, coarse_channels
    top-down: up2(x) + lateral1x1(stage_s), 3x3 smoothing   -> 1/4, 1/2 (fpn_channels wide)
    fine_stride == 1: up2(x) + conv3x3(image), 3x3 smoothing -> 1/1
    fine = conv1x1 of the decoder at fine_stride             -> fine_channels

``fpn_channels`` may be narrower than ``fine_channels``: the 3x3 smoothing at the fine level is
the most expensive layer of the live preset, and a 1x1 projection widens it for free.

The full-resolution step takes its skip from the raw image (there is no encoder map at 1/1);
it is a single cheap 3x3 conv of the ``in_channels`` input, so the paper preset's 1/1 fine map
keeps pixel-accurate edges without a full-resolution encoder stage.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from a2si_core.config import ImageBackboneConfig

_FPN_STRIDES = (8, 4, 2, 1)


def _check_groups(channels: int, groups: int, what: str) -> None:
    if channels % groups != 0:
        raise ValueError(f"{what}: {channels} channels are not divisible by num_groups={groups}")


def conv_gn_act(in_ch: int, out_ch: int, kernel: int, stride: int, groups: int,
                act: bool = True) -> nn.Sequential:
    """Conv (no bias: GroupNorm follows) + GroupNorm (+ LeakyReLU)."""
    _check_groups(out_ch, groups, "conv_gn_act")
    layers: list[nn.Module] = [
        nn.Conv2d(in_ch, out_ch, kernel, stride=stride, padding=kernel // 2, bias=False),
        nn.GroupNorm(groups, out_ch),
    ]
    if act:
        layers.append(nn.LeakyReLU(0.1, inplace=True))
    return nn.Sequential(*layers)


class BasicBlock(nn.Module):
    """ResNet BasicBlock with GroupNorm: two 3x3 convs and a (projected) identity shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int, groups: int):
        super().__init__()
        self.conv1 = conv_gn_act(in_ch, out_ch, 3, stride, groups)
        self.conv2 = conv_gn_act(out_ch, out_ch, 3, 1, groups, act=False)
        if stride != 1 or in_ch != out_ch:
            self.shortcut = conv_gn_act(in_ch, out_ch, 1, stride, groups, act=False)
        else:
            self.shortcut = nn.Identity()
        self.act = nn.LeakyReLU(0.1, inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, in_ch, H, W) -> (B, out_ch, H/stride, W/stride)."""
        return self.act(self.conv2(self.conv1(x)) + self.shortcut(x))


class ImageBackbone(nn.Module):
    """ResNet-FPN producing the coarse (1/8) and fine (1/fine_stride) image feature maps."""

    def __init__(self, cfg: ImageBackboneConfig):
        super().__init__()
        if len(cfg.stage_channels) != 3:
            raise ValueError(f"image.stage_channels must have 3 entries (1/2, 1/4, 1/8), "
                             f"got {cfg.stage_channels}")
        if cfg.fine_stride not in _FPN_STRIDES:
            raise ValueError(f"image.fine_stride must be one of {_FPN_STRIDES}, "
                             f"got {cfg.fine_stride}")
        if cfg.blocks_per_stage < 1:
            raise ValueError(f"image.blocks_per_stage must be >= 1, got {cfg.blocks_per_stage}")
        self.cfg = cfg
        g = cfg.num_groups
        c1, c2, c3 = cfg.stage_channels

        self.stem = conv_gn_act(cfg.in_channels, cfg.stem_channels, 7, 2, g)
        self.stages = nn.ModuleList()
        in_ch = cfg.stem_channels
        for out_ch, stride in ((c1, 1), (c2, 2), (c3, 2)):
            blocks = [BasicBlock(in_ch, out_ch, stride, g)]
            blocks += [BasicBlock(out_ch, out_ch, 1, g) for _ in range(cfg.blocks_per_stage - 1)]
            self.stages.append(nn.Sequential(*blocks))
            in_ch = out_ch

        # Coarse head at 1/8: a linear projection, like the baseline. The stage already ends in
        # two 3x3 convs and the interaction projects again, so a smoothing conv here would cost
        # the most expensive layer of the live preset for little.
        self.coarse_proj = nn.Conv2d(c3, cfg.coarse_channels, 1)

        # Top-down path: only the levels down to fine_stride are built (and run).
        self.fine_levels = [s for s in _FPN_STRIDES[1:] if s >= cfg.fine_stride]
        skip_channels = {4: c2, 2: c1, 1: cfg.in_channels}
        fc = cfg.fpn_channels
        self.top_down = conv_gn_act(cfg.coarse_channels, fc, 1, 1, g, act=False)
        self.laterals = nn.ModuleDict()
        self.smooths = nn.ModuleDict()
        for s in self.fine_levels:
            k = 3 if s == 1 else 1  # the raw image needs a receptive field to become features
            self.laterals[str(s)] = conv_gn_act(skip_channels[s], fc, k, 1, g, act=False)
            self.smooths[str(s)] = conv_gn_act(fc, fc, 3, 1, g)
        self.fine_out = nn.Conv2d(fc, cfg.fine_channels, 1)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Extract coarse and fine image features.

        Args:
            image: (B, in_channels, H, W) float, H and W multiples of 8.

        Returns:
            img_feats_c: (B, coarse_channels, H/8, W/8)
            img_feats_f: (B, fine_channels, H/fine_stride, W/fine_stride)
        """
        if image.dim() != 4 or image.shape[1] != self.cfg.in_channels:
            raise ValueError(f"image must be (B, {self.cfg.in_channels}, H, W), "
                             f"got {tuple(image.shape)}")
        height, width = image.shape[-2:]
        if height % 8 or width % 8:
            raise ValueError(f"image height and width must be multiples of 8, got {height}x{width}")

        x = self.stem(image)                       # (B, stem, H/2, W/2)
        skips = {}
        for stride, stage in zip((2, 4, 8), self.stages):
            x = stage(x)
            skips[stride] = x                      # (B, c_s, H/s, W/s)
        skips[1] = image

        img_feats_c = self.coarse_proj(skips[8])   # (B, Cc, H/8, W/8)

        x = self.top_down(img_feats_c)             # (B, Cfpn, H/8, W/8)
        for s in self.fine_levels:
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)
            x = self.smooths[str(s)](x + self.laterals[str(s)](skips[s]))  # (B, Cfpn, H/s, W/s)
        img_feats_f = self.fine_out(x)             # (B, Cf, H/fs, W/fs)
        return img_feats_c, img_feats_f
