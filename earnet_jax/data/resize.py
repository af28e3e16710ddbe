"""The one image resize of the project: OpenCV's INTER_AREA as two weight matrices.

Both the predictor (`resize_images`, jax, inside jitted functions) and the
training-data preparation (`resize_uint8`, numpy, via `data.prepare`) apply
the same weights `resize_matrices(in_hw, out_hw, keep_aspect_ratio)` in the
same fixed-point arithmetic, so that the network sees the same pixels
either way, bit for bit, on any device.

Weights (what `cv2.resize(..., interpolation=cv2.INTER_AREA)` does, per axis
of scale `s = n_in / n_out`):
  * both axes shrink or keep their size (`s >= 1` on both): area averaging,
    output cell `[o s, (o + 1) s)` weighs input pixel k by its overlap;
  * otherwise (any axis grows) OpenCV takes, on both axes, two taps
    `sx = floor(o s)`, `fx = frac((o + 1) - (sx + 1) / s)` (0 where <= 0) with
    weights `1 - fx`, `fx` on pixels sx, sx + 1 (clamped at the last pixel):
    the area overlap on a growing axis, but only two taps on a shrinking one.
With keep_aspect_ratio the image is scaled by one factor until it covers the
target (the scaled size rounded) and centre-cropped; the weights are those
of the scaled size, cropped.

Arithmetic: the weights are rounded to integers, the rows of the width
matrix summing to 2**16 and those of the height matrix to 2**12. The width
pass sums integer products below 2**24, which float32 holds exactly, and is
rounded to 1/16 of a grey level; the height pass sums integers below 2**24
again and is rounded to a whole grey level (halves up). Every partial sum is
exact in float32, so any summation order (XLA on CPU or GPU, numpy) gives the
same uint8 values. Against OpenCV's INTER_AREA on float32 images the value
before the last rounding is off by the weight rounding (at most
`127.5 n / 2**12` grey levels for n taps on the height axis, in practice a
few hundredths) plus 1/32 (the intermediate rounding); `tests/test_resize.py`
holds it to 0.05, and the uint8 result to 0.55 of OpenCV's float result and
1 of its uint8 result (OpenCV's own uint8 path rounds with 11-bit weights).
"""

import functools

import jax.numpy as jnp
import numpy as np

W_BITS = 16  # the width pass: rows of A_w sum to 2**W_BITS (255 * 2**16 < 2**24)
MID_BITS = 4  # the width pass is kept in 1/16 grey levels (255 * 2**4 * 2**12 < 2**24)
H_BITS = 12  # the height pass: rows of A_h sum to 2**H_BITS


def _area_weights(n_in, n_out):
    """`[n_out, n_in]` overlap of output cell `[o s, (o + 1) s)` with pixel k, over the
    cell's width, as OpenCV computes it (`computeResizeAreaTab`: doubles, and partial
    overlaps under 1e-3 pixels left out)."""
    scale = 1.0 / (n_out / n_in)
    m = np.zeros((n_out, n_in))
    for o in range(n_out):
        fsx1 = o * scale
        fsx2 = fsx1 + scale
        cell = min(scale, n_in - fsx1)
        sx2 = min(int(np.floor(fsx2)), n_in - 1)
        sx1 = min(int(np.ceil(fsx1)), sx2)
        if sx1 - fsx1 > 1e-3:
            m[o, sx1 - 1] += (sx1 - fsx1) / cell
        m[o, sx1:sx2] += 1 / cell
        if fsx2 - sx2 > 1e-3:
            m[o, sx2] += min(min(fsx2 - sx2, 1.0), cell) / cell
    return m


def _two_tap_weights(n_in, n_out):
    """`[n_out, n_in]` OpenCV's INTER_AREA weights when some axis grows (see the module;
    doubles and the float fx as OpenCV's `resize` computes them)."""
    inv = n_out / n_in
    scale = 1.0 / inv
    o = np.arange(n_out)
    sx = np.floor(o * scale).astype(int)
    fx = ((o + 1) - (sx + 1) * inv).astype(np.float32)
    fx = np.where(fx <= 0, 0, fx - np.floor(fx)).astype(np.float64)
    last = sx >= n_in - 1
    sx, fx = np.where(last, n_in - 1, sx), np.where(last, 0.0, fx)
    m = np.zeros((n_out, n_in))
    np.add.at(m, (o, sx), 1 - fx)
    np.add.at(m, (o, np.minimum(sx + 1, n_in - 1)), fx)
    return m


def _to_integers(weights, bits):
    """Rounds each row of non-negative weights (summing to 1, or a little less where
    OpenCV leaves tiny overlaps out) to integers summing to `round(sum * 2**bits)`
    (largest remainders first; ties to the lower index)."""
    scaled = weights * 2.0 ** bits
    out = np.floor(scaled)
    short = (scaled.sum(1).round() - out.sum(1)).astype(int)
    order = np.argsort(-(scaled - out), axis=1, kind="stable")
    for row, n in enumerate(short):
        out[row, order[row, :n]] += 1
    return out


def scaled_size(in_hw, out_hw, keep_aspect_ratio=False):
    """`(sh, sw)` the image is scaled to before the centre crop to `out_hw` (no crop:
    `out_hw`)."""
    (h, w), (oh, ow) = in_hw, out_hw
    if not keep_aspect_ratio:
        return oh, ow
    scale = max(oh / h, ow / w)
    return max(oh, round(h * scale)), max(ow, round(w * scale))


def resize_weights(in_hw, out_hw, keep_aspect_ratio=False):
    """`(A_h [H, h], A_w [W, w])` float64, rows summing to 1: OpenCV's INTER_AREA
    resize of `[h, w]` images to `out_hw = (H, W)` is `A_h @ image @ A_w^T`."""
    (h, w), (oh, ow) = in_hw, out_hw
    sh, sw = scaled_size(in_hw, out_hw, keep_aspect_ratio)
    axis = _area_weights if (h >= sh and w >= sw) else _two_tap_weights
    top, left = (sh - oh) // 2, (sw - ow) // 2
    return axis(h, sh)[top:top + oh], axis(w, sw)[left:left + ow]


def resize_matrices(in_hw, out_hw, keep_aspect_ratio=False):
    """`(A_h [H, h], A_w [W, w])` float32 with integer entries: `resize_weights` rounded,
    rows summing to 2**H_BITS and 2**W_BITS (see the module for the arithmetic).
    Computed once per size pair (read-only arrays): a dataset's images share a few."""
    return _cached_matrices(tuple(map(int, in_hw)), tuple(map(int, out_hw)),
                            bool(keep_aspect_ratio))[0]


@functools.lru_cache(maxsize=64)
def _cached_matrices(in_hw, out_hw, keep_aspect_ratio):
    a_h, a_w = resize_weights(in_hw, out_hw, keep_aspect_ratio)
    matrices = (_to_integers(a_h, H_BITS).astype(np.float32),
                _to_integers(a_w, W_BITS).astype(np.float32))
    for m in matrices:
        m.flags.writeable = False
    return matrices, tuple(_banded(m) for m in matrices)


def _round_shift(x, xp, bits):
    """`round(x / 2**bits)`, halves up, exact for integer-valued float32 x < 2**24."""
    return xp.floor((x + np.float32(2 ** (bits - 1))) * np.float32(2.0 ** -bits))


def resize_images(images, out_hw, keep_aspect_ratio=False):
    """uint8 `[..., h, w, C]` -> float32 `[..., H, W, C]` holding the uint8 values that
    `resize_uint8` gives (jax, for jitted code); identity when sizes match."""
    in_hw = tuple(images.shape[-3:-1])
    if in_hw == tuple(out_hw):
        return images.astype(jnp.float32)
    a_h, a_w = resize_matrices(in_hw, out_hw, keep_aspect_ratio)
    x = jnp.einsum("...hwc,Ww->...hWc", images.astype(jnp.float32), a_w, precision="highest")
    x = _round_shift(x, jnp, W_BITS - MID_BITS)
    x = jnp.einsum("Hh,...hWc->...HWc", a_h, x, precision="highest")
    return _round_shift(x, jnp, H_BITS + MID_BITS)


def _banded(matrix):
    """`(index [O, n], weight [O, n])`: row o of `matrix` is `sum_k weight[o, k]` at
    column `index[o, k]` (its non-zero band; weight 0 past the band's end)."""
    nonzero = matrix != 0
    first = nonzero.argmax(1)
    last = matrix.shape[1] - 1 - nonzero[:, ::-1].argmax(1)
    taps = first[:, None] + np.arange(int((last - first).max()) + 1)
    inside = taps <= last[:, None]
    index = np.where(inside, taps, first[:, None])
    return index, np.where(inside, np.take_along_axis(matrix, index, 1), 0).astype(np.float32)


def _apply_banded(x, band, axis):
    """A matrix given by its band (`_banded`) applied along `axis` of float32 x (exact
    integer sums)."""
    index, weight = band
    shape = [1] * x.ndim
    shape[axis] = len(index)
    out = np.zeros(x.shape[:axis] + (len(index),) + x.shape[axis + 1:], np.float32)
    for k in range(index.shape[1]):
        out += weight[:, k].reshape(shape) * np.take(x, index[:, k], axis=axis)
    return out


def resize_uint8(image, out_hw, keep_aspect_ratio=False):
    """uint8 `[h, w, C]` -> uint8 `[H, W, C]` (numpy): the same weights and arithmetic as
    `resize_images`, applied by their bands so that large photos stay cheap."""
    out_hw = tuple(int(v) for v in out_hw)
    if tuple(image.shape[:2]) == out_hw:
        return np.array(image, np.uint8)
    _, (band_h, band_w) = _cached_matrices(tuple(image.shape[:2]), out_hw,
                                           bool(keep_aspect_ratio))
    x = _round_shift(_apply_banded(image.astype(np.float32), band_w, 1), np,
                     W_BITS - MID_BITS)
    x = _round_shift(_apply_banded(x, band_h, 0), np, H_BITS + MID_BITS)
    return x.astype(np.uint8)
