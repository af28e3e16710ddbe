"""Colour jitter: factors drawn per set by the input pipeline, applied on the device
inside the jitted training step.

The host only gathers uint8 sets and draws three numbers per set; jittering
the pixels there in float32 was the pipeline's bottleneck. The factors come
from the pipeline's per-element RNG, which follows a set's global position in
the data stream, so a global batch is jittered the same way for any device or
process count and after a resume. Geometric augmentations change the labels with
the images: `rotation_augment` and `mirror`.
"""

import jax.numpy as jnp
import numpy as np

# Half-widths of the multiplicative factor ranges [1 - r, 1 + r].
BRIGHTNESS = 0.25
CONTRAST = 0.25
SATURATION = 0.25
LUMA = (0.299, 0.587, 0.114)  # ITU-R BT.601 weights of the grey image


def draw_factors(rng):
    """Brightness, contrast and saturation factors of one set, float32 `[3]`, uniform in
    their ranges, from a NumPy Generator."""
    radius = np.array([BRIGHTNESS, CONTRAST, SATURATION])
    return rng.uniform(1 - radius, 1 + radius).astype(np.float32)


def apply_colour_jitter(images, factors):
    """Images `[B, N, H, W, 3]` in [0, 255] (uint8 or float) and factors `[B, 3]` ->
    float32 `[B, N, H, W, 3]` clipped to [0, 255]; all images of a set share its factors.

    Brightness scales, contrast scales about each image's mean, saturation
    scales about each pixel's grey value.
    """
    f = factors.astype(jnp.float32)[:, None, None, None, None, :]
    x = images.astype(jnp.float32) * f[..., 0]
    mean = x.mean(axis=(2, 3, 4), keepdims=True)
    x = (x - mean) * f[..., 1] + mean
    grey = (x @ jnp.array(LUMA, jnp.float32))[..., None]
    x = grey + (x - grey) * f[..., 2]
    return jnp.clip(x, 0, 255)
