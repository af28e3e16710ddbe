"""Max pooling whose gradient is a few elementwise passes.

`jax.grad` of `nn.max_pool` runs XLA's select-and-scatter, which XLA:CPU builds
from variadic reduce-windows over four int32 iota arrays the size of the padded
input: for the ResNet stem's `[40, 128, 128, 64]` that is 0.7 s of the paper-shape
pretraining step's 5.7 s. Here the forward keeps the winning window tap as int8
and the backward scatters the gradient back tap by tap (one strided pad each),
all of which XLA fuses into loops.
"""

from functools import partial

import jax
import jax.numpy as jnp

from earnet_jax.cpu.windows import scatter_taps, window_taps


def _output_hw(shape, window, strides, padding):
    return tuple((shape[1 + d] + sum(padding[d]) - window[d]) // strides[d] + 1 for d in range(2))


def _pool_with_argmax(x, window, strides, padding):
    x_padded = jnp.pad(x, ((0, 0), *padding, (0, 0)), constant_values=-jnp.inf)
    taps = window_taps(x_padded, window, strides, _output_hw(x.shape, window, strides, padding))
    out, argmax = taps[0], jnp.zeros(taps[0].shape, jnp.int8)
    for t, tap in enumerate(taps[1:], 1):
        # First maximum wins and NaN propagates, as in PyTorch's max_pool2d.
        better = (tap > out) | jnp.isnan(tap)
        out = jnp.where(better, tap, out)
        argmax = jnp.where(better, jnp.int8(t), argmax)
    return out, argmax


@partial(jax.custom_vjp, nondiff_argnums=(1, 2, 3))
def max_pool(x, window, strides, padding):
    """Max pooling of NHWC `x` `[M, H, W, C]` -> `[M, ho, wo, C]`, padding with -inf.

    window, strides: `(kh, kw)`, `(sh, sw)`; padding: `((top, bottom), (left, right))`.
    Values equal `flax.linen.max_pool`'s; the gradient goes to the first maximum of
    each window (row-major), as in PyTorch, and is summed where windows overlap.
    """
    # Without differentiation one reduce-window is the fastest forward.
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, *window, 1), (1, *strides, 1),
                                 ((0, 0), *padding, (0, 0)))


def _max_pool_fwd(x, window, strides, padding):
    out, argmax = _pool_with_argmax(x, window, strides, padding)
    return out, (argmax, x.shape)


def _max_pool_bwd(window, strides, padding, residuals, g):
    argmax, shape = residuals
    zero = jnp.zeros((), g.dtype)
    parts = [jnp.where(argmax == t, g, zero) for t in range(window[0] * window[1])]
    return (scatter_taps(parts, window, strides, padding, shape),)


max_pool.defvjp(_max_pool_fwd, _max_pool_bwd)
