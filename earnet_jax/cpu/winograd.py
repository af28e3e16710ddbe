"""Winograd's minimal filtering F(4x4, 3x3): a 3x3 stride-1 convolution as 36 matmuls.

Each 4x4 block of outputs is computed from the 6x6 block of inputs around it
(Lavin & Gray, "Fast Algorithms for Convolutional Neural Networks", 2016):
`Y = A^T [(G g G^T) * (B^T d B)] A`, so that the channel contraction runs once per
point of the 6x6 transformed tile: 36 matmuls `[M * tiles, C] x [C, O]` with 4x
fewer multiplications than the convolution. The transforms are additions and
small constant multiples, computed here as elementwise XLA ops (rows first,
then columns, which keeps each fusion to a few strided reads).

`convolution.conv_general_dilated` uses it on CPU for the forward and the input
gradient (the forward with the flipped kernel) of the convolutions `supports`
accepts. On a 2-core Xeon, forward alone: the pair head's 3x3 convolutions (21
pairs at 16x16, 256 -> 512 and 512 -> 512 channels) took 34 and 64 ms against
XLA's 50 and 81, layer3's (7 images, 256 channels) 4.8 against 7.9. JAX's
gradient through it (the transposed transforms, and the matmuls' gradients over
the short tile dimension) was slower than XLA's, so the kernel gradient stays
XLA's.

Results differ from the direct convolution by rounding: about 1e-5 of the output's
largest value in float32 (the transforms' constants 1/24 .. 8).
"""

import jax
import jax.numpy as jnp
import numpy as np

_TILE = 4  # outputs per tile side: F(4x4, 3x3)
# B^T [6, 6], G [6, 3], A^T [4, 6]: the points 0, +-1, +-2 and infinity.
_INPUT_TRANSFORM = np.array([[4, 0, -5, 0, 1, 0],
                             [0, -4, -4, 1, 1, 0],
                             [0, 4, -4, -1, 1, 0],
                             [0, -2, -1, 2, 1, 0],
                             [0, 2, -1, -2, 1, 0],
                             [0, 4, 0, -5, 0, 1]], np.float32)
_KERNEL_TRANSFORM = np.array([[1 / 4, 0, 0],
                              [-1 / 6, -1 / 6, -1 / 6],
                              [-1 / 6, 1 / 6, -1 / 6],
                              [1 / 24, 1 / 12, 1 / 6],
                              [1 / 24, -1 / 12, 1 / 6],
                              [0, 0, 1]], np.float32)
_OUTPUT_TRANSFORM = np.array([[1, 1, 1, 1, 1, 0],
                              [0, 1, -1, 2, -2, 0],
                              [0, 1, 1, 4, 4, 0],
                              [0, 1, -1, 8, -8, 1]], np.float32)
# Which convolutions go here (`supports`): at least this many channels in and out.
# Below it the matmuls' inner dimension is too short for XLA's matmul to beat
# its own convolution (ResNet18's 128-channel layer2 at 32x32 was slower).
MIN_CHANNELS = 256
# An output smaller than a tile per side saves nothing (a 2x2 output still costs a
# 6x6 tile: 36 products per channel pair, as many as the direct convolution).
MIN_OUTPUT_SIZE = _TILE


def supports(x_shape, kernel_shape, dtype, strides, padding):
    """Whether `conv3x3` should compute this NHWC x HWIO convolution with explicit
    `padding` (else XLA's convolution)."""
    if (len(x_shape) != 4 or tuple(kernel_shape[:2]) != (3, 3) or tuple(strides) != (1, 1)
            or jnp.dtype(dtype) != jnp.float32 or min(kernel_shape[2:]) < MIN_CHANNELS
            or any(p < 0 for pads in padding for p in pads)):
        return False
    out_hw = [x_shape[1 + d] + sum(padding[d]) - 2 for d in range(2)]
    return min(out_hw) >= MIN_OUTPUT_SIZE


def _combine(matrix, parts):
    """`[sum_k matrix[i, k] parts[k] for i]`, skipping zeros and unit multiplies."""
    rows = []
    for coefficients in matrix:
        terms = [p if c == 1 else -p if c == -1 else c * p
                 for c, p in zip(coefficients, parts, strict=True) if c != 0]
        total = terms[0]
        for term in terms[1:]:
            total = total + term
        rows.append(total)
    return rows


def _tile_starts(x, axis, tiles):
    """The 6 strided views `x[..., k + 4 t, ...]` (t < tiles) along `axis`."""
    return [jax.lax.slice_in_dim(x, k, k + _TILE * (tiles - 1) + 1, _TILE, axis)
            for k in range(_TILE + 2)]


def _transform_input(x, padding, tiles):
    """x `[M, H, W, C]` -> `B^T d B` of every 6x6 input tile `[6, 6, M, th * tw, C]`."""
    (top, _), (left, _) = padding
    th, tw = tiles
    rows_needed, cols_needed = _TILE * th + 2, _TILE * tw + 2
    x = jnp.pad(x, ((0, 0), (top, rows_needed - top - x.shape[1]),
                    (left, cols_needed - left - x.shape[2]), (0, 0)))
    # Rows first, kept as one array, so that the column pass reads 6 views, not 36.
    rows = jax.lax.optimization_barrier(
        jnp.stack(_combine(_INPUT_TRANSFORM, _tile_starts(x, 1, th))))  # [6, M, th, Wp, C]
    tiles_ = jnp.stack(_combine(_INPUT_TRANSFORM, _tile_starts(rows, 3, tw)), axis=1)
    return tiles_.reshape(6, 6, x.shape[0], th * tw, x.shape[3])


def _transform_kernel(w):
    """w `[3, 3, C, O]` -> `G g G^T` `[6, 6, C, O]`."""
    rows = jnp.stack(_combine(_KERNEL_TRANSFORM, list(w)))  # [6, 3, C, O]
    return jnp.stack(_combine(_KERNEL_TRANSFORM, [rows[:, k] for k in range(3)]), axis=1)


def _transform_output(m, tiles):
    """`[6, 6, M, th * tw, O]` -> `A^T m A` assembled as `[M, 4 th, 4 tw, O]`."""
    th, tw = tiles
    m = m.reshape(*m.shape[:3], th, tw, m.shape[-1])
    rows = _combine(_OUTPUT_TRANSFORM, list(m))  # 4 x [6, M, th, tw, O]
    blocks = [jnp.stack(_combine(_OUTPUT_TRANSFORM, list(r)), axis=3) for r in rows]
    y = jnp.stack(blocks, axis=2)  # [M, th, 4, tw, 4, O]
    return y.reshape(y.shape[0], _TILE * th, _TILE * tw, y.shape[-1])


def conv3x3(x, w, padding):
    """`lax.conv_general_dilated(x, w, (1, 1), padding)` for NHWC x HWIO, to rounding.

    x `[M, H, W, C]`, w `[3, 3, C, O]`, padding `((top, bottom), (left, right))`
    (non-negative) -> `[M, H + top + bottom - 2, W + left + right - 2, O]`.
    """
    (top, bottom), (left, right) = padding
    out_h = x.shape[1] + top + bottom - 2
    out_w = x.shape[2] + left + right - 2
    tiles = (-(-out_h // _TILE), -(-out_w // _TILE))
    v = _transform_input(x, padding, tiles)
    u = _transform_kernel(w.astype(x.dtype))
    m = jnp.einsum("abmtc,abco->abmto", v, u)
    return _transform_output(m, tiles)[:, :out_h, :out_w]
