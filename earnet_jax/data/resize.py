"""Image resizing as two matrix products, so that it runs inside jitted functions.

`resize_matrices(in_hw, out_hw, keep_aspect_ratio)` gives `A_h [H, h]` and
`A_w [W, w]` with `out = A_h @ image @ A_w^T` per channel. Downscaling
averages the exact pixel overlap (OpenCV's INTER_AREA, which the training
data was prepared with: the network sees the same pixels either way);
upscaling interpolates linearly (half-pixel centres, edge clamped). With
keep_aspect_ratio the image is scaled by one factor until it covers the
target and centre-cropped, as `data.prepare.resize_image` does.
"""

import jax.numpy as jnp
import numpy as np


def _axis_matrix(n_in, n_scaled):
    """`[n_scaled, n_in]` weights resizing one axis from n_in to n_scaled samples."""
    scale = n_in / n_scaled
    if scale >= 1:  # box filter: overlap of output cell [o s, (o + 1) s) with pixel k
        edges = np.arange(n_scaled + 1) * scale
        lo, hi = edges[:-1, None], edges[1:, None]
        k = np.arange(n_in)[None]
        overlap = np.clip(np.minimum(hi, k + 1) - np.maximum(lo, k), 0, None)
        return overlap / scale
    centres = np.clip((np.arange(n_scaled) + 0.5) * scale - 0.5, 0, n_in - 1)
    left = np.floor(centres).astype(int)
    right = np.minimum(left + 1, n_in - 1)
    frac = centres - left
    m = np.zeros((n_scaled, n_in))
    np.add.at(m, (np.arange(n_scaled), left), 1 - frac)
    np.add.at(m, (np.arange(n_scaled), right), frac)
    return m


def resize_matrices(in_hw, out_hw, keep_aspect_ratio=False):
    """`(A_h [H, h], A_w [W, w])` float32 resizing `[h, w]` images to `out_hw = (H, W)`."""
    (h, w), (oh, ow) = in_hw, out_hw
    if keep_aspect_ratio:  # same rounding as data.prepare.resize_image
        scale = max(oh / h, ow / w)
        sh, sw = max(oh, round(h * scale)), max(ow, round(w * scale))
    else:
        sh, sw = oh, ow
    top, left = (sh - oh) // 2, (sw - ow) // 2
    a_h = _axis_matrix(h, sh)[top:top + oh]
    a_w = _axis_matrix(w, sw)[left:left + ow]
    return a_h.astype(np.float32), a_w.astype(np.float32)


def resize_images(images, out_hw, keep_aspect_ratio=False):
    """`[..., h, w, C]` (any dtype) -> float32 `[..., H, W, C]`; identity when sizes match."""
    in_hw = tuple(images.shape[-3:-1])
    if in_hw == tuple(out_hw):
        return images.astype(jnp.float32)
    a_h, a_w = resize_matrices(in_hw, out_hw, keep_aspect_ratio)
    return jnp.einsum("Hh,...hwc,Ww->...HWc", a_h, images.astype(jnp.float32), a_w,
                      precision="highest")
