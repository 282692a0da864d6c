"""Phase Map Extractor (paper eqs. 1-4) and its fusion with the coarse image features.

Phase map. For every image channel x (H x W), with F the 2-D DFT (eq. 1):
    B = |F(x)|, Phi = arg F(x)                      (eqs. 2, 3)
    c = mean(B)                                     (the "average constant" amplitude)
    I_f = Re F^-1( c * exp(J * Phi) )               (eq. 4)
The paper writes eq. 4 as ``Phi * e^{-Jc}``; we read it as the spectrum whose phase is Phi and
whose amplitude is the constant c, which is what the text says ("fix the amplitude to an
average constant"). For a real x the DFT is Hermitian, so exp(J*Phi) is too and the inverse
is real up to rounding; the real part only drops that rounding.

Normalisation: c scales linearly with the image intensity, so I_f would too. We divide I_f by
its root-mean-square over the channel (plus a tiny epsilon for an all-zero input), so the map
has unit RMS and is invariant to a global intensity scale x -> s*x, s > 0 (the phase itself
is invariant). The map still carries edges and texture positions, not brightness; that is the
point of using it next to the intensity features.

Fusion (``PhaseMapExtractor``). A three-layer lightweight CNN adaptor (three 3x3 stride-2 convs
with GroupNorm + LeakyReLU, the last without activation) takes the phase map down to 1/8, giving
phi (B, C, H/8, W/8). It is fused residually with the image features:
    fused = img_feats_c + conv1x1([img_feats_c ; phi])
so the backbone's features pass through unchanged and the 1x1 conv learns, per location, how
much phase texture to add given both inputs. The 1x1 conv is zero-initialised: at the start of
training the fused map equals the backbone's, and the phase branch grows in as it helps (a
randomly initialised extra term would otherwise add noise to a working backbone).
"""
from __future__ import annotations

import torch
import torch.nn as nn

from a2si_core.config import PhaseConfig
from a2si_core.model.image_backbone import conv_gn_act

_EPS = 1e-12


def phase_spectrum_inverse(image: torch.Tensor) -> torch.Tensor:
    """Complex inverse DFT of the constant-amplitude, original-phase spectrum (eq. 4, before Re).

    Args:
        image: (B, C, H, W) real.

    Returns:
        (B, C, H, W) complex; its imaginary part is rounding error for a real input.
    """
    if image.dim() != 4:
        raise ValueError(f"image must be (B, C, H, W), got {tuple(image.shape)}")
    if image.is_complex():
        raise ValueError("image must be real, got a complex tensor")
    spectrum = torch.fft.fft2(image.float())                          # (B, C, H, W) complex
    amplitude = spectrum.abs().mean(dim=(-2, -1), keepdim=True)      # (B, C, 1, 1) = c
    phase = torch.angle(spectrum)                                    # (B, C, H, W) = Phi
    return torch.fft.ifft2(torch.polar(amplitude.expand_as(phase), phase))


def phase_map(image: torch.Tensor) -> torch.Tensor:
    """Phase texture map I_f of eqs. 1-4, normalised to unit RMS per channel.

    Args:
        image: (B, C, H, W) real.

    Returns:
        (B, C, H, W) real, invariant to image -> s * image for s > 0.
    """
    texture = phase_spectrum_inverse(image).real                     # (B, C, H, W)
    rms = texture.square().mean(dim=(-2, -1), keepdim=True).sqrt()   # (B, C, 1, 1)
    return texture / (rms + _EPS)


class PhaseMapExtractor(nn.Module):
    """Phase map -> three-layer CNN adaptor (to 1/8) -> residual 1x1 fusion with the image features.

    See the module docstring for the fusion.
    """

    def __init__(self, cfg: PhaseConfig, in_channels: int, coarse_channels: int):
        super().__init__()
        a, g = cfg.adaptor_channels, cfg.num_groups
        self.adaptor = nn.Sequential(
            conv_gn_act(in_channels, a, 3, 2, g),          # 1/2
            conv_gn_act(a, a, 3, 2, g),                    # 1/4
            conv_gn_act(a, coarse_channels, 3, 2, g, act=False),  # 1/8
        )
        self.fuse = nn.Conv2d(2 * coarse_channels, coarse_channels, 1)
        nn.init.zeros_(self.fuse.weight)
        nn.init.zeros_(self.fuse.bias)

    def forward(self, image: torch.Tensor, img_feats_c: torch.Tensor) -> torch.Tensor:
        """Fuse phase texture into the coarse image features.

        Args:
            image: (B, Cin, H, W) the network's input image.
            img_feats_c: (B, C, H/8, W/8) coarse image features.

        Returns:
            fused: (B, C, H/8, W/8)
        """
        phi = self.adaptor(phase_map(image))                          # (B, C, H/8, W/8)
        if phi.shape != img_feats_c.shape:
            raise ValueError(f"phase features {tuple(phi.shape)} do not match img_feats_c "
                             f"{tuple(img_feats_c.shape)} (image must be 8x the coarse map)")
        return img_feats_c + self.fuse(torch.cat([img_feats_c, phi], dim=1))
