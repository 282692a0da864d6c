"""The sensor model of ``a2si-synth``: Kinect-like depth noise and the depth encoding.

Depth noise sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2 m, dropout at grazing incidence and beyond
4.5 m; colour Gaussian noise of ``COLOR_NOISE_DN`` (applied by ``make_scene``, with the
exposure drift).
"""
from __future__ import annotations

import numpy as np

KINECT_MAX_RANGE = 4.5              # metres; farther returns are dropped (noise model)
GRAZING_COS = 0.08                  # |cos incidence| below this drops the return (noise model)
COLOR_NOISE_DN = 2.0


def kinect_depth_noise(depth: np.ndarray, cos_inc: np.ndarray, rng) -> np.ndarray:
    """Axial noise growing with z^2, dropout at grazing angles and beyond the range."""
    sigma = 0.0012 + 0.0019 * (depth - 0.4) ** 2
    noisy = depth + rng.normal(size=depth.shape) * sigma
    drop = (cos_inc < GRAZING_COS) | (depth > KINECT_MAX_RANGE) | (rng.random(depth.shape) < 0.002)
    return np.where(drop | (depth <= 0), 0.0, noisy)


def encode_depth(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """Depth in metres -> uint16 units of ``depth_scale`` metres; 0 (invalid) where out of range."""
    units = np.round(depth / depth_scale)
    return np.where((units > 0) & (units < 65535), units, 0).astype(np.uint16)
