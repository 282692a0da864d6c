"""Photometric augmentation of training images (the image only: depth, K and pose unchanged).

Real cameras differ in exposure, white balance, response curve, focus and noise, and a
rendered novel view carries the fused cloud's averaged colours; matching that is learned on
one camera's look overfits to it. Each call draws, from its generator only, a gamma, a
contrast and brightness change, per-channel gains, a saturation change, with probability
``blur_prob`` a Gaussian blur, and Gaussian pixel noise; every strength is uniform within its
bound, and all-zero bounds leave the image unchanged.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# Luma weights (ITU-R BT.601) for the grey image saturation blends towards.
_LUMA = np.array([0.299, 0.587, 0.114], np.float32)


@dataclass
class PhotometricConfig:
    """Bounds of the random image changes (intensities as fractions of full scale)."""
    gamma: float = 0.3                  # gamma drawn log-uniformly in [1/(1+g), 1+g]
    contrast: float = 0.3               # gain about the image mean, in [1-c, 1+c]
    brightness: float = 0.1             # offset in [-b, b]
    channel_gain: float = 0.08          # per-channel gain in [1-x, 1+x] (white balance)
    saturation: float = 0.3             # blend with grey: factor in [1-s, 1+s]
    blur_prob: float = 0.3              # probability of a Gaussian blur ...
    max_blur_sigma: float = 1.5         # ... whose sigma is uniform in [0, this] pixels
    max_noise_std: float = 0.02         # pixel noise std uniform in [0, this]

    def __post_init__(self):
        for name in ("gamma", "brightness", "max_blur_sigma", "max_noise_std"):
            if getattr(self, name) < 0:
                raise ValueError(f"PhotometricConfig.{name} must be >= 0, got "
                                 f"{getattr(self, name)}")
        for name in ("contrast", "channel_gain", "saturation", "blur_prob"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"PhotometricConfig.{name} must lie in [0, 1], got "
                                 f"{getattr(self, name)}")


def photometric_augment(image: np.ndarray, rng: np.random.Generator,
                        cfg: PhotometricConfig | None = None) -> np.ndarray:
    """One random photometric change of an image.

    Args:
        image: (H,W,3) uint8 RGB.
        rng: the only source of randomness (same state, same result).
        cfg: PhotometricConfig (defaults if None).
    Returns:
        (H,W,3) uint8 RGB.
    """
    cfg = cfg or PhotometricConfig()
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be HxWx3 uint8 RGB, got {image.dtype} {image.shape}")
    # every draw is made whatever the bounds, so one setting does not shift the others' draws
    gamma = np.exp(rng.uniform(-1.0, 1.0) * np.log1p(cfg.gamma))
    contrast = 1.0 + rng.uniform(-cfg.contrast, cfg.contrast)
    brightness = rng.uniform(-cfg.brightness, cfg.brightness)
    gains = 1.0 + rng.uniform(-cfg.channel_gain, cfg.channel_gain, size=3)
    saturation = 1.0 + rng.uniform(-cfg.saturation, cfg.saturation)
    blur = rng.random() < cfg.blur_prob
    sigma = rng.uniform(0.0, cfg.max_blur_sigma)
    noise_std = rng.uniform(0.0, cfg.max_noise_std)
    x = image.astype(np.float32) / 255.0
    x = x ** np.float32(gamma)
    x = (x - x.mean()) * np.float32(contrast) + x.mean() + np.float32(brightness)
    x = x * gains.astype(np.float32)
    grey = (x @ _LUMA)[..., None]
    x = grey + (x - grey) * np.float32(saturation)
    if blur and sigma > 0:
        x = cv2.GaussianBlur(x, (0, 0), sigmaX=sigma, sigmaY=sigma,
                             borderType=cv2.BORDER_REFLECT)
    if noise_std > 0:
        x = x + rng.normal(0.0, noise_std, size=x.shape).astype(np.float32)
    return np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)
