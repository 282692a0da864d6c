"""Fourier positional encodings of 2-D patch centres and 3-D superpoints.

Encoding: gamma(x) = [x, sin(pi 2^k x), cos(pi 2^k x)] for k = 0 .. num_freqs-1 and every
coordinate, followed by a learnable linear projection to ``out_dim``. Coordinates are expected
in a known range: pixels through ``normalize_pixel_coords`` ([-1, 1] over the image extent),
points through ``center_points`` (metres around the cloud's centroid, not rescaled).
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn


class FourierPositionalEncoding(nn.Module):
    """[x, sin(pi 2^k x), cos(pi 2^k x)]_k -> Linear -> out_dim."""

    def __init__(self, in_dim: int, num_freqs: int, out_dim: int):
        super().__init__()
        if in_dim < 1 or num_freqs < 0 or out_dim < 1:
            raise ValueError(f"invalid positional encoding sizes: in_dim={in_dim}, "
                             f"num_freqs={num_freqs}, out_dim={out_dim}")
        self.in_dim = in_dim
        bands = math.pi * 2.0 ** torch.arange(num_freqs, dtype=torch.float32)
        self.register_buffer("bands", bands, persistent=False)      # (L,)
        self.proj = nn.Linear(in_dim * (2 * num_freqs + 1), out_dim)

    def forward(self, coords: torch.Tensor) -> torch.Tensor:
        """Encode coordinates.

        Args:
            coords: (..., in_dim) float.

        Returns:
            (..., out_dim)
        """
        if coords.shape[-1] != self.in_dim:
            raise ValueError(f"coords must end in {self.in_dim}, got {tuple(coords.shape)}")
        coords = coords.to(self.bands.dtype)
        angles = coords.unsqueeze(-1) * self.bands                   # (..., D, L)
        feats = torch.cat([coords, angles.sin().flatten(-2), angles.cos().flatten(-2)], dim=-1)
        return self.proj(feats)                                      # (..., out_dim)


def normalize_pixel_coords(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Pixel coordinates (u, v) -> [-1, 1] over the image extent.

    Integer coordinates are pixel centres (OpenCV), so the image spans [-0.5, W-0.5] x
    [-0.5, H-0.5]; that extent maps to [-1, 1] (pixel centres to (2u+1)/W - 1).

    Args:
        uv: (..., 2) pixels, (column, row).
        height, width: image size in pixels.

    Returns:
        (..., 2) in [-1, 1] for coordinates inside the image.
    """
    if height <= 0 or width <= 0:
        raise ValueError(f"image size must be positive, got {height}x{width}")
    if uv.shape[-1] != 2:
        raise ValueError(f"uv must end in 2, got {tuple(uv.shape)}")
    size = torch.tensor([width, height], dtype=uv.dtype if uv.is_floating_point() else torch.float32,
                        device=uv.device)
    return (2.0 * uv + 1.0) / size - 1.0


def center_points(points: torch.Tensor) -> torch.Tensor:
    """Subtract the centroid; no scaling, so the encoding keeps metric distances.

    Scaling by the cloud's extent would make the same geometry encode differently depending on
    how much of the scene the cloud covers; centring alone removes the arbitrary frame origin.

    Args:
        points: (N, 3).

    Returns:
        (N, 3) centred points.
    """
    if points.dim() != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be (N, 3), got {tuple(points.shape)}")
    if points.shape[0] == 0:
        raise ValueError("points is empty")
    return points - points.mean(dim=0, keepdim=True)
