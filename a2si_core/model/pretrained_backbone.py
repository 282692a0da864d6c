"""Image backbone on a pretrained encoder: ALIKED's four blocks (frozen by default) under a
small trained head that yields the same two maps as the ResNet-FPN.

Why: trained from scratch on one room, the ResNet-FPN learns that room's appearance (issue 18:
views 0.4 m from every training view fail). ALIKED was trained for local feature matching on
thousands of outdoor and indoor scenes, and its weights ship inside a PyPI wheel, so they load
offline (``a2si_core.model.aliked``).

Layout (strides w.r.t. the network input; c1..c4 are the encoder's widths):

    ALIKED block1 -> x1 (c1, 1/1)   block2 -> x2 (c2, 1/2)
           block3 -> x3 (c3, 1/8)   block4 -> x4 (c4, 1/32 of the padded image, resampled onto the 1/8 grid)
    coarse = conv1x1(GN-conv3x3([x3 ; x4]))                        -> 1/8, coarse_channels
    fine   = conv1x1(GN-conv3x3(up4(conv1x1(coarse)) + conv1x1([avgpool2(x1) ; x2])))
                                                                    -> 1/2, fine_channels

All four levels reach both maps, as they do ALIKED's own dense descriptor. The fine map is at
1/2 (``fine_stride`` must be 2: the encoder has no 1/4 level and a 1/1 map costs more than the
live budget allows). The head is the only part trained unless ``encoder_trainable``.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from a2si_core.config import ImageBackboneConfig
from a2si_core.model.aliked import ALIKEDEncoder, load_pretrained
from a2si_core.model.image_backbone import conv_gn_act


class PretrainedImageBackbone(nn.Module):
    """ALIKED encoder + trained head -> coarse (1/8) and fine (1/2) image feature maps."""

    def __init__(self, cfg: ImageBackboneConfig):
        super().__init__()
        if cfg.in_channels != 3:
            raise ValueError(f"image.encoder={cfg.encoder} takes RGB: image.in_channels must be 3, "
                             f"got {cfg.in_channels}")
        if cfg.fine_stride != 2:
            raise ValueError(f"image.encoder={cfg.encoder} gives the fine map at 1/2: "
                             f"image.fine_stride must be 2, got {cfg.fine_stride}")
        self.cfg = cfg
        name = cfg.encoder
        # Built with random weights: a checkpoint holds the encoder too, so loading one never
        # needs the wheel; training from scratch calls load_pretrained_encoder() first.
        self.encoder = ALIKEDEncoder(name)
        c1, c2, c3, c4 = self.encoder.channels
        g, fc = cfg.num_groups, cfg.fpn_channels
        self.coarse_mix = conv_gn_act(c3 + c4, cfg.coarse_channels, 3, 1, g)
        self.coarse_proj = nn.Conv2d(cfg.coarse_channels, cfg.coarse_channels, 1)
        self.top_down = conv_gn_act(cfg.coarse_channels, fc, 1, 1, g, act=False)
        self.lateral = conv_gn_act(c1 + c2, fc, 1, 1, g, act=False)
        self.smooth = conv_gn_act(fc, fc, 3, 1, g)
        self.fine_out = nn.Conv2d(fc, cfg.fine_channels, 1)
        self._set_encoder_mode()

    def load_pretrained_encoder(self) -> None:
        """Copy the wheel's pretrained weights into the encoder (offline)."""
        self.encoder.load_state_dict(load_pretrained(self.cfg.encoder).state_dict())

    def _set_encoder_mode(self) -> None:
        frozen = not self.cfg.encoder_trainable
        for p in self.encoder.parameters():
            p.requires_grad_(not frozen)
        if frozen:
            self.encoder.eval()                  # BatchNorm keeps the pretrained statistics

    def train(self, mode: bool = True) -> "PretrainedImageBackbone":
        """``nn.Module.train``, then the encoder's mode re-applied: a frozen encoder stays in eval
        mode (BatchNorm keeps the pretrained statistics) while the head trains."""
        super().train(mode)
        self._set_encoder_mode()
        return self

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Extract coarse and fine image features.

        Args:
            image: (B, 3, H, W) float RGB in [0, 1], H and W multiples of 8.

        Returns:
            img_feats_c: (B, coarse_channels, H/8, W/8)
            img_feats_f: (B, fine_channels, H/2, W/2)
        """
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"image must be (B, 3, H, W), got {tuple(image.shape)}")
        height, width = image.shape[-2:]
        if height % 8 or width % 8:
            raise ValueError(f"image height and width must be multiples of 8, got {height}x{width}")
        with torch.set_grad_enabled(torch.is_grad_enabled() and self.cfg.encoder_trainable):
            x1, x2, x3, x4 = self.encoder(image)            # 1/1, 1/2, 1/8, 1/32
        x4 = self.encoder.align_x4(x4, height, width)       # (B, c4, H/8, W/8)
        img_feats_c = self.coarse_proj(self.coarse_mix(torch.cat([x3, x4], dim=1)))  # (B, Cc, H/8, W/8)
        size_f = (height // 2, width // 2)
        x = F.interpolate(self.top_down(img_feats_c), size=size_f, mode="bilinear",
                          align_corners=False)              # (B, Cfpn, H/2, W/2)
        skip = torch.cat([F.avg_pool2d(x1, 2), x2], dim=1)  # (B, c1 + c2, H/2, W/2)
        img_feats_f = self.fine_out(self.smooth(x + self.lateral(skip)))  # (B, Cf, H/2, W/2)
        return img_feats_c, img_feats_f
