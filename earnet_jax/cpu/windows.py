"""Strided sliding windows over NHWC arrays, as slices (gather) and strided pads (scatter).

Pooling and convolution backward passes built from these are loop fusions in
XLA:CPU, where its own gradients run select-and-scatter or a convolution with
a dilated input (see pooling.py, convolution.py).
"""

import jax


def window_taps(x_padded, window, strides, out_hw):
    """The taps of a strided window over `x_padded` `[M, Hp, Wp, C]`: a list of
    `[M, ho, wo, C]` arrays in row-major window order."""
    (ho, wo), (sh, sw) = out_hw, strides
    m, _, _, c = x_padded.shape
    return [jax.lax.slice(x_padded, (0, a, b, 0),
                          (m, a + sh * (ho - 1) + 1, b + sw * (wo - 1) + 1, c), (1, sh, sw, 1))
            for a in range(window[0]) for b in range(window[1])]


def scatter_taps(parts, window, strides, padding, out_shape):
    """Adjoint of `window_taps` followed by cropping the padding: sums the row-major
    `parts` (each `[M, ho, wo, C]`) back onto the padded grid and returns its
    `out_shape` `[M, H, W, C]` interior, `padding` = `((top, bottom), (left, right))`."""
    ho, wo = parts[0].shape[1:3]
    padded_hw = [out_shape[1 + d] + sum(padding[d]) for d in range(2)]
    zero = jax.numpy.zeros((), parts[0].dtype)
    total = None
    for t, part in enumerate(parts):
        a, b = divmod(t, window[1])
        # Interior padding puts tap t's values back on the grid it was sliced from.
        config = ((0, 0, 0),
                  (a, padded_hw[0] - a - strides[0] * (ho - 1) - 1, strides[0] - 1),
                  (b, padded_hw[1] - b - strides[1] * (wo - 1) - 1, strides[1] - 1),
                  (0, 0, 0))
        placed = jax.lax.pad(part, zero, config)
        total = placed if total is None else total + placed
    (top, _), (left, _) = padding
    m, h, w, c = out_shape
    return jax.lax.slice(total, (0, top, left, 0), (m, top + h, left + w, c))
