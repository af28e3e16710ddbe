"""The model's CPU-speed layers against independent references: max pooling (NumPy loops,
PyTorch), BatchNorm (flax.linen.BatchNorm, float64 NumPy), strided convolutions (lax's
own gradients), the depthwise convolution (lax's grouped one), the fusion barrier
(identity, no collective)."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from earnet_jax.cpu import batch_norm, convolution, depthwise, pooling
from earnet_jax.cpu.barrier import MIN_ELEMENTS, barrier

pytestmark = pytest.mark.cpu_only  # the CPU layer set's kernels

WINDOW, STRIDES, PADDING = (3, 3), (2, 2), ((1, 1), (1, 1))


def _numpy_max_pool(x, weights):
    """Loops: pooled values (first maximum of each window wins, a NaN wins, as in
    PyTorch) and the
    gradient of `sum(weights * pooled)` with respect to `x`."""
    m, h, w, c = x.shape
    ho, wo = (h + 1) // 2, (w + 1) // 2
    out = np.empty((m, ho, wo, c), x.dtype)
    grad = np.zeros_like(x)
    for b, i, j, k in np.ndindex(m, ho, wo, c):
        best, where = -np.inf, None
        for a in range(3):
            for d in range(3):
                r, s = 2 * i + a - 1, 2 * j + d - 1
                if 0 <= r < h and 0 <= s < w and (x[b, r, s, k] > best or np.isnan(x[b, r, s, k])):
                    best, where = x[b, r, s, k], (r, s)
        out[b, i, j, k] = best
        grad[b, where[0], where[1], k] += weights[b, i, j, k]
    return out, grad


def _pool_and_grad(x, weights, fn):
    out, vjp = jax.vjp(fn, jnp.asarray(x))
    return np.asarray(out), np.asarray(vjp(jnp.asarray(weights))[0])


@pytest.mark.parametrize("shape", [(2, 7, 9, 3), (1, 8, 6, 2)])
def test_max_pool_matches_loops_with_ties(shape):
    rng = np.random.default_rng(0)
    x = np.round(rng.normal(size=shape) * 2).astype(np.float32)  # many ties
    weights = rng.normal(size=(shape[0], (shape[1] + 1) // 2, (shape[2] + 1) // 2,
                               shape[3])).astype(np.float32)
    want_out, want_grad = _numpy_max_pool(x, weights)
    out, grad = _pool_and_grad(x, weights, lambda x: pooling.max_pool(x, WINDOW, STRIDES, PADDING))
    np.testing.assert_array_equal(out, want_out)
    np.testing.assert_allclose(grad, want_grad, atol=1e-6)
    # The forward without differentiation (one reduce-window) gives the same values.
    np.testing.assert_array_equal(jax.jit(pooling.max_pool, static_argnums=(1, 2, 3))(
        x, WINDOW, STRIDES, PADDING), want_out)


def test_max_pool_propagates_nan_like_torch():
    x = np.arange(2 * 6 * 6, dtype=np.float32).reshape(2, 6, 6, 1) % 7
    x[0, 2, 3, 0] = np.nan
    weights = np.ones((2, 3, 3, 1), np.float32)
    want_out, want_grad = _numpy_max_pool(x, weights)
    out, grad = _pool_and_grad(x, weights, lambda x: pooling.max_pool(x, WINDOW, STRIDES, PADDING))
    np.testing.assert_array_equal(out, want_out)
    np.testing.assert_array_equal(grad, want_grad)
    assert np.isnan(out[0]).sum() == 2 and not np.isnan(out[1]).any()


def test_max_pool_matches_torch_and_flax():
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(1)
    x = np.round(rng.normal(size=(3, 10, 12, 4)) * 3).astype(np.float32)
    weights = rng.normal(size=(3, 5, 6, 4)).astype(np.float32)
    out, grad = _pool_and_grad(x, weights, lambda x: pooling.max_pool(x, WINDOW, STRIDES, PADDING))
    xt = torch.tensor(x.transpose(0, 3, 1, 2), requires_grad=True)
    yt = torch.nn.functional.max_pool2d(xt, 3, 2, 1)
    (yt * torch.tensor(weights.transpose(0, 3, 1, 2))).sum().backward()
    np.testing.assert_array_equal(out, yt.detach().numpy().transpose(0, 2, 3, 1))
    np.testing.assert_allclose(grad, xt.grad.numpy().transpose(0, 2, 3, 1), atol=1e-6)
    flax_out = nn.max_pool(jnp.asarray(x), WINDOW, strides=STRIDES, padding=PADDING)
    np.testing.assert_array_equal(out, flax_out)


def _bn_loss(module, params, stats, x, weights):
    y, updates = module.apply({"params": params, "batch_stats": stats}, x,
                              mutable=["batch_stats"])
    return jnp.sum(jnp.sin(y) * weights), (y, updates["batch_stats"])


@pytest.mark.parametrize("train", [True, False])
def test_batch_norm_matches_flax(train):
    rng = np.random.default_rng(2)
    x = jnp.asarray(rng.normal(size=(6, 5, 7, 16)) * 3 + 1, jnp.float32)
    weights = jnp.asarray(rng.normal(size=x.shape), jnp.float32)
    params = {"scale": jnp.linspace(0.5, 2.0, 16), "bias": jnp.linspace(-1.0, 1.0, 16)}
    stats = {"mean": jnp.linspace(-0.2, 0.3, 16), "var": jnp.linspace(0.5, 3.0, 16)}
    kwargs = dict(use_running_average=not train, momentum=0.9, epsilon=1e-5)
    ours, reference = batch_norm.BatchNorm(**kwargs), nn.BatchNorm(**kwargs)
    assert (jax.tree.structure(ours.init(jax.random.key(0), x))
            == jax.tree.structure(reference.init(jax.random.key(0), x)))
    grad = jax.grad(_bn_loss, argnums=(1, 3), has_aux=True)
    (g_params, g_x), (y, new_stats) = grad(ours, params, stats, x, weights)
    (r_params, r_x), (r_y, r_stats) = grad(reference, params, stats, x, weights)
    np.testing.assert_allclose(y, r_y, atol=2e-6)
    for a, b in zip(jax.tree.leaves((g_params, new_stats)), jax.tree.leaves((r_params, r_stats)),
                    strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=2e-5)
    np.testing.assert_allclose(g_x, r_x, atol=2e-6)


def test_batch_norm_train_matches_float64_closed_form():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 3, 5, 8)) * 2 - 0.5
    g = rng.normal(size=x.shape)
    scale, bias = np.linspace(0.5, 1.5, 8), np.linspace(-1.0, 1.0, 8)
    module = batch_norm.BatchNorm(use_running_average=False, momentum=0.9, epsilon=1e-5)
    variables = module.init(jax.random.key(0), jnp.asarray(x, jnp.float32))
    params = {"scale": jnp.asarray(scale, jnp.float32), "bias": jnp.asarray(bias, jnp.float32)}

    def apply(params, x):
        return module.apply({"params": params, "batch_stats": variables["batch_stats"]}, x,
                            mutable=["batch_stats"])[0]

    y, vjp = jax.vjp(apply, params, jnp.asarray(x, jnp.float32))
    g_params, g_x = vjp(jnp.asarray(g, jnp.float32))
    mean, var = x.mean((0, 1, 2)), x.var((0, 1, 2))
    x_hat = (x - mean) / np.sqrt(var + 1e-5)
    m = x.size // 8
    want_gx = scale / np.sqrt(var + 1e-5) * (g - g.sum((0, 1, 2)) / m
                                             - x_hat * (g * x_hat).sum((0, 1, 2)) / m)
    np.testing.assert_allclose(y, x_hat * scale + bias, atol=1e-5)
    np.testing.assert_allclose(g_params["bias"], g.sum((0, 1, 2)), rtol=1e-5)
    np.testing.assert_allclose(g_params["scale"], (g * x_hat).sum((0, 1, 2)), rtol=1e-4)
    np.testing.assert_allclose(g_x, want_gx, atol=1e-5)


@pytest.mark.parametrize("shape", [(2, 3, 4, 5), (16, 64, 32, 32)])  # below / at MIN_ELEMENTS
def test_barrier_is_the_identity_and_keeps_its_gradient(shape):
    x = jnp.asarray(np.random.default_rng(4).normal(size=shape), jnp.float32)
    token = jnp.ones(5)
    out, vjp = jax.vjp(jax.jit(barrier), x, token)
    np.testing.assert_array_equal(out, x)
    np.testing.assert_array_equal(vjp(2 * x)[0], 2 * x)
    # A NaN in x, or in the token, changes no other value.
    x_nan = x.at[0, 0, 0, 0].set(jnp.nan)
    for args in ((x_nan, token), (x_nan, token.at[0].set(jnp.nan))):
        out = np.asarray(jax.jit(barrier)(*args))
        assert np.isnan(out).sum() == 1
        np.testing.assert_array_equal(out.reshape(-1)[1:], np.asarray(x).reshape(-1)[1:])
    hlo = jax.jit(barrier).lower(x, token).compile().as_text()
    assert ("conditional" in hlo) == (x.size >= MIN_ELEMENTS)


@pytest.mark.parametrize("shape, kernel, stride, pad", [
    ((2, 9, 9, 3), 3, 2, 1), ((2, 8, 6, 3), 1, 2, 0), ((1, 10, 11, 4), 3, 3, 2),
    ((2, 7, 7, 3), 7, 2, 3), ((2, 6, 6, 2), 3, 1, 1)])
def test_convolution_matches_lax_values_and_gradients(shape, kernel, stride, pad):
    rng = np.random.default_rng(5)
    x = jnp.asarray(rng.normal(size=shape), jnp.float32)
    w = jnp.asarray(rng.normal(size=(kernel, kernel, shape[-1], 5)), jnp.float32)
    args = ((stride, stride), ((pad, pad), (pad, pad)))
    dims = jax.lax.conv_dimension_numbers(shape, w.shape, ("NHWC", "HWIO", "NHWC"))

    def ours(x, w):
        return convolution.conv_general_dilated(x, w, *args, dimension_numbers=dims)

    def reference(x, w):
        return jax.lax.conv_general_dilated(x, w, *args, dimension_numbers=dims)

    y, vjp = jax.vjp(ours, x, w)
    r_y, r_vjp = jax.vjp(reference, x, w)
    g = jnp.asarray(rng.normal(size=y.shape), jnp.float32)
    np.testing.assert_array_equal(y, r_y)
    for a, b in zip(vjp(g), r_vjp(g), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("shape, kernel, stride, padding", [
    ((2, 9, 9, 4), 3, 2, ((0, 1), (0, 1))), ((1, 8, 7, 3), 5, 1, ((2, 2), (2, 2))),
    ((2, 10, 10, 2), 5, 2, ((1, 2), (1, 2))), ((1, 6, 6, 3), 3, 1, ((1, 1), (1, 1)))])
def test_depthwise_convolution_matches_grouped_lax_convolution(shape, kernel, stride, padding,
                                                              x64):
    """Float64 values and gradients of both inputs against lax's grouped convolution
    (`feature_group_count` = channels), EfficientNet-Lite0's strides and paddings."""
    rng = np.random.default_rng(7)
    x = jnp.asarray(rng.normal(size=shape))
    w = jnp.asarray(rng.normal(size=(kernel, kernel, 1, shape[-1])))

    def reference(x, w):
        return jax.lax.conv_general_dilated(
            x, w, (stride, stride), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"),
            feature_group_count=shape[-1])

    y, vjp = jax.vjp(lambda x, w: depthwise.depthwise_conv(x, w, stride, padding), x, w)
    r_y, r_vjp = jax.vjp(reference, x, w)
    g = jnp.asarray(rng.normal(size=y.shape))
    np.testing.assert_allclose(y, r_y, rtol=1e-12, atol=1e-12)
    for a, b in zip(vjp(g), r_vjp(g), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
