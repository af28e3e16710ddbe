"""BatchNorm with a hand-written backward pass.

Same variables, statistics and outputs as `flax.linen.BatchNorm` (float32
statistics, E[x^2] - E[x]^2 variance clipped at 0, running averages with Flax's
momentum). Autodiff of Flax's version leaves XLA:CPU about twice the reductions
it needs; here the backward is the textbook one, two channel sums (of g and
g * x_hat, one pass) and one elementwise pass:

    dx = scale * rstd * (g - mean(g) - x_hat * mean(g * x_hat))

With a ReLU, forward + backward on the stem's `[40, 128, 128, 64]`: 0.52 -> 0.43 s
on a 2-core CPU (benchmarks/layers.py); the paper-shape pretraining step has 18.
"""

from functools import partial
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

# Floats per row of the view `_channel_sum` reduces over.
_ROW = 1024


def _channel_sum(x):
    """`[..., C]` -> `[C]` sum over all other axes, as the column sum of a `[R / k, k * C]`
    view (k * C up to `_ROW`) and a sum over its k channel groups.

    XLA:CPU turns the column sum of `[R, C]` into a tree of reduce-windows whose inner
    loops read with a stride of C floats; rows of about 1024 floats read contiguously.
    The stem's `[40, 128, 128, 64]` sum and sum of squares: 69 -> 31 ms on a 2-core CPU
    (and closer to a float64 sum).
    """
    c = x.shape[-1]
    rows = x.size // c
    k = max(d for d in range(1, max(1, _ROW // c) + 1) if rows % d == 0)
    return jnp.sum(x.reshape(rows // k, k * c), axis=0).reshape(k, c).sum(axis=0)


def _channel_mean(x):
    """`[..., C]` -> `[C]` mean over all other axes (float32)."""
    return _channel_sum(x) / (x.size // x.shape[-1])


def _statistics(x):
    mean = _channel_mean(x)
    var = jnp.maximum(_channel_mean(x * x) - mean * mean, 0.0)
    return mean, var


def _normalize(x, mean, var, scale, bias, epsilon):
    # Flax's expression order: (x - mean) * (rsqrt(var + eps) * scale) + bias.
    return (x - mean) * (jax.lax.rsqrt(var + epsilon) * scale) + bias


@partial(jax.custom_vjp, nondiff_argnums=(3,))
def _train_norm(x, scale, bias, epsilon):
    """float32 `x [..., C]`, `scale, bias [C]` -> (normalised x, batch mean `[C]`, var `[C]`)."""
    mean, var = _statistics(x)
    return _normalize(x, mean, var, scale, bias, epsilon), mean, var


def _train_norm_fwd(x, scale, bias, epsilon):
    mean, var = _statistics(x)
    return (_normalize(x, mean, var, scale, bias, epsilon), mean, var), (x, mean, var, scale)


def _train_norm_bwd(epsilon, residuals, cotangents):
    x, mean, var, scale = residuals
    g, g_mean, g_var = cotangents
    rstd = jax.lax.rsqrt(var + epsilon)
    x_hat = (x - mean) * rstd
    g_bias = _channel_sum(g)
    g_scale = _channel_sum(g * x_hat)
    count = x.size // x.shape[-1]
    g_x = (scale * rstd) * (g - g_bias / count - x_hat * (g_scale / count))
    # The statistics outputs feed only the running averages; their cotangents (zero in
    # training) are kept so that the rule is exact: d mean / dx = 1/m, d var / dx =
    # 2 (x - mean) / m (the clip at 0 aside).
    g_x = g_x + (g_mean + 2.0 * g_var * (x - mean)) / count
    return g_x, g_scale, g_bias


_train_norm.defvjp(_train_norm_fwd, _train_norm_bwd)


class BatchNorm(nn.Module):
    """`flax.linen.BatchNorm` over the last axis (params `scale`, `bias`; batch_stats
    `mean`, `var`) with the backward pass above. `[..., C]` -> `[..., C]` in `dtype`."""

    use_running_average: bool
    momentum: float = 0.99
    epsilon: float = 1e-5
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        features = x.shape[-1]
        ra_mean = self.variable("batch_stats", "mean", jnp.zeros, (features,), jnp.float32)
        ra_var = self.variable("batch_stats", "var", jnp.ones, (features,), jnp.float32)
        scale = self.param("scale", nn.initializers.ones, (features,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (features,), jnp.float32)
        x = x.astype(jnp.float32)
        if self.use_running_average:
            y = _normalize(x, ra_mean.value, ra_var.value, scale, bias, self.epsilon)
        else:
            y, mean, var = _train_norm(x, scale, bias, self.epsilon)
            if not self.is_initializing():
                ra_mean.value = self.momentum * ra_mean.value + (1 - self.momentum) * mean
                ra_var.value = self.momentum * ra_var.value + (1 - self.momentum) * var
        return y.astype(self.dtype)
