"""On-device colour jitter against a per-image NumPy reference of the same formulas."""

import jax
import numpy as np

from earnet_jax.data import augment


def _reference(image, brightness, contrast, saturation):
    """One float64 image `[H, W, 3]`: brightness, contrast about its mean, saturation about
    each pixel's BT.601 grey value, clipped."""
    x = image.astype(np.float64) * brightness
    x = (x - x.mean()) * contrast + x.mean()
    grey = 0.299 * x[..., 0] + 0.587 * x[..., 1] + 0.114 * x[..., 2]
    x = grey[..., None] + (x - grey[..., None]) * saturation
    return np.clip(x, 0, 255)


def test_jitter_matches_numpy_reference_per_set():
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, size=(3, 2, 8, 10, 3), dtype=np.uint8)
    factors = np.array([[1.2, 0.8, 1.1], [0.75, 1.25, 0.9], [1.0, 1.0, 1.0]], np.float32)
    out = np.asarray(jax.jit(augment.apply_colour_jitter)(images, factors))
    assert out.dtype == np.float32 and out.shape == images.shape
    for b in range(3):
        for n in range(2):
            np.testing.assert_allclose(out[b, n], _reference(images[b, n], *factors[b]),
                                       atol=2e-3)
    np.testing.assert_allclose(out[2], images[2], atol=2e-3)  # factors 1: unchanged


def test_factors_are_uniform_in_their_ranges_and_seeded():
    rng = np.random.default_rng(3)
    factors = np.stack([augment.draw_factors(rng) for _ in range(4000)])
    radius = np.array([augment.BRIGHTNESS, augment.CONTRAST, augment.SATURATION])
    assert factors.shape == (4000, 3) and factors.dtype == np.float32
    assert np.all(factors >= 1 - radius) and np.all(factors <= 1 + radius)
    np.testing.assert_allclose(factors.mean(0), 1.0, atol=0.01)  # uniform about 1
    np.testing.assert_allclose(factors.std(0), radius / np.sqrt(3), rtol=0.05)
    np.testing.assert_array_equal(augment.draw_factors(np.random.default_rng(3)), factors[0])
