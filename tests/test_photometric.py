"""Photometric augmentation: bounded, seeded, identity at zero strength, image only."""
import numpy as np
import pytest

from a2si_core.data.photometric import PhotometricConfig, photometric_augment

ZERO = PhotometricConfig(gamma=0.0, contrast=0.0, brightness=0.0, channel_gain=0.0,
                         saturation=0.0, blur_prob=0.0, max_blur_sigma=0.0, max_noise_std=0.0)


@pytest.fixture
def image():
    rng = np.random.default_rng(0)
    smooth = np.linspace(20, 230, 64)[None, :, None] * np.ones((48, 1, 3))
    return np.clip(smooth + rng.normal(0, 10, (48, 64, 3)), 0, 255).astype(np.uint8)


def test_zero_strength_is_the_identity(image):
    out = photometric_augment(image, np.random.default_rng(1), ZERO)
    assert np.array_equal(out, image)


def test_augmentation_changes_the_image_within_its_bounds_and_is_seeded(image):
    outs = [photometric_augment(image, np.random.default_rng(s)) for s in range(8)]
    assert all(o.dtype == np.uint8 and o.shape == image.shape for o in outs)
    diffs = [np.abs(o.astype(int) - image).mean() for o in outs]
    assert min(diffs) > 1.0 and max(diffs) < 60.0, diffs
    assert np.array_equal(outs[3], photometric_augment(image, np.random.default_rng(3)))
    # brightness alone moves the mean by at most its bound
    bright = PhotometricConfig(**{**ZERO.__dict__, "brightness": 0.1})
    shifts = [photometric_augment(image, np.random.default_rng(s), bright).mean() - image.mean()
              for s in range(20)]
    assert max(np.abs(shifts)) <= 0.1 * 255 + 0.5 and np.ptp(shifts) > 5.0
    # a blur lowers the pixel noise
    blur = PhotometricConfig(**{**ZERO.__dict__, "blur_prob": 1.0, "max_blur_sigma": 1.5})
    sharp_var = np.diff(image.astype(float), axis=0).var()
    blurred = [np.diff(photometric_augment(image, np.random.default_rng(s), blur).astype(float),
                       axis=0).var() for s in range(5)]
    assert min(blurred) < 0.8 * sharp_var


def test_bad_input_is_refused(image):
    with pytest.raises(ValueError, match="contrast"):
        PhotometricConfig(contrast=1.5)
    with pytest.raises(ValueError, match="max_noise_std"):
        PhotometricConfig(max_noise_std=-0.1)
    with pytest.raises(ValueError, match="uint8"):
        photometric_augment(image.astype(np.float32), np.random.default_rng(0))
