"""Depthwise convolution as a sum of k^2 shifted, strided slices times per-channel weights
(the CPU layer set's `depthwise_conv`).

XLA:CPU runs grouped convolutions as slow generic loops, while the slices fuse into
one elementwise loop (`python benchmarks/layers.py` measures both directions at
EfficientNet-Lite0's shapes). Same numbers as the grouped convolution to rounding.
"""

import jax.numpy as jnp


def depthwise_conv(x, kernel, stride, padding):
    """`x [M, H, W, C]`, `kernel [k, k, 1, C]`, explicit `((top, bottom), (left, right))`
    padding -> `[M, ho, wo, C]`, bias-free."""
    k = kernel.shape[0]
    (top, bottom), (left, right) = padding
    padded = jnp.pad(x, ((0, 0), (top, bottom), (left, right), (0, 0)))
    out_h = (x.shape[1] + top + bottom - k) // stride + 1
    out_w = (x.shape[2] + left + right - k) // stride + 1
    y = 0
    for dy in range(k):
        for dx in range(k):
            window = padded[:, dy:dy + (out_h - 1) * stride + 1:stride,
                            dx:dx + (out_w - 1) * stride + 1:stride]
            y = y + window * kernel[dy, dx, 0]
    return y
