"""Winograd's F(4x4, 3x3) against a float64 convolution summed tap by tap, and inside
`convolution.conv_general_dilated` against `lax.conv_general_dilated`'s values and
gradients, on one CPU device and split over 8."""

import conv_split_check
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from earnet_jax.cpu import convolution, winograd

pytestmark = pytest.mark.cpu_only  # the CPU layer set's kernels

_DIMS = ("NHWC", "HWIO", "NHWC")


def _reference(x, w, padding):
    """float64 NHWC x HWIO stride-1 correlation: one matmul per kernel tap."""
    (top, bottom), (left, right) = padding
    x = np.pad(np.asarray(x, np.float64), ((0, 0), (top, bottom), (left, right), (0, 0)))
    w = np.asarray(w, np.float64)
    out_h, out_w = x.shape[1] - 2, x.shape[2] - 2
    y = np.zeros((x.shape[0], out_h, out_w, w.shape[3]))
    for a in range(3):
        for b in range(3):
            y += x[:, a:a + out_h, b:b + out_w] @ w[a, b]
    return y


@pytest.mark.parametrize("x_shape, padding, c_out", [
    ((2, 16, 16, 8), ((1, 1), (1, 1)), 8),   # whole tiles
    ((1, 7, 10, 5), ((1, 1), (1, 1)), 3),    # partial tiles in both directions
    ((2, 9, 6, 4), ((0, 2), (2, 0)), 6),     # asymmetric padding
    ((1, 5, 5, 3), ((0, 0), (0, 0)), 2),     # no padding: a 3x3 output, one tile
])
def test_conv3x3_matches_float64_convolution(x_shape, padding, c_out):
    rng = np.random.default_rng(0)
    x = rng.normal(size=x_shape).astype(np.float32)
    w = rng.normal(size=(3, 3, x_shape[-1], c_out)).astype(np.float32)
    y = np.asarray(jax.jit(winograd.conv3x3, static_argnums=2)(x, w, padding))
    reference = _reference(x, w, padding)
    assert y.shape == reference.shape
    # F(4x4, 3x3)'s transforms (constants 1/24 .. 8) cost float32 a few bits.
    np.testing.assert_allclose(y, reference, rtol=0, atol=2e-5 * np.abs(reference).max())


def test_supports_only_wide_stride_1_3x3_float32():
    ok = dict(x_shape=(2, 8, 8, 256), kernel_shape=(3, 3, 256, 512), dtype=jnp.float32,
              strides=(1, 1), padding=((1, 1), (1, 1)))
    assert winograd.supports(**ok)
    assert not winograd.supports(**{**ok, "strides": (2, 2)})
    assert not winograd.supports(**{**ok, "kernel_shape": (1, 1, 256, 512)})
    assert not winograd.supports(**{**ok, "kernel_shape": (3, 3, 128, 512)})
    assert not winograd.supports(**{**ok, "dtype": jnp.bfloat16})
    assert not winograd.supports(**{**ok, "padding": ((-1, 1), (1, 1))})
    assert winograd.supports(**{**ok, "x_shape": (2, 4, 4, 256)})
    assert not winograd.supports(**{**ok, "x_shape": (2, 3, 4, 256)})  # under one tile


def test_model_convolution_uses_winograd_with_lax_gradients():
    rng = np.random.default_rng(1)
    x = jnp.asarray(np.maximum(rng.normal(size=(2, 6, 7, 256)), 0), jnp.float32)
    w = jnp.asarray(rng.normal(size=(3, 3, 256, 256)) / 48, jnp.float32)
    padding = ((1, 1), (1, 1))
    dims = jax.lax.conv_dimension_numbers(x.shape, w.shape, _DIMS)

    def ours(x, w):
        return convolution.conv_general_dilated(x, w, (1, 1), padding, dimension_numbers=dims)

    def lax(x, w):
        return jax.lax.conv_general_dilated(x, w, (1, 1), padding, dimension_numbers=dims)

    # The forward and the input gradient are Winograd's matmuls; the kernel gradient
    # is XLA's one convolution.
    hlo = jax.jit(jax.grad(lambda x, w: jnp.sum(ours(x, w) ** 2), (0, 1))).lower(x, w).as_text()
    assert hlo.count("stablehlo.convolution") == 1
    y, vjp = jax.vjp(ours, x, w)
    r_y, r_vjp = jax.vjp(lax, x, w)
    np.testing.assert_allclose(y, r_y, rtol=0, atol=2e-5 * np.abs(r_y).max())
    g = jnp.asarray(rng.normal(size=y.shape), jnp.float32)
    for got, expected in zip(vjp(g), r_vjp(g), strict=True):
        np.testing.assert_allclose(got, expected, rtol=0, atol=2e-5 * np.abs(expected).max())


def test_batch_stays_split_over_devices():
    """8 CPU devices, batch split on 'data': each device transforms and multiplies its
    own 2 images (no all-gather); values and gradients equal one device's lax ones."""
    x_shape, kernel_shape, padding = (16, 8, 8, 256), (3, 3, 256, 256), ((1, 1), (1, 1))
    assert winograd.supports(x_shape, kernel_shape, jnp.float32, (1, 1), padding)
    result = conv_split_check.run(x_shape, kernel_shape, (1, 1), padding, kernel_scale=1 / 48)
    assert result["devices"] == 8
    assert "convolution(" not in result["forward_hlo"]  # Winograd's matmuls
    assert "convolution(" in result["grad_hlo"]  # XLA's kernel gradient
    assert "all-gather" not in result["forward_hlo"] + result["grad_hlo"]
    assert result["output_spec"] == ["data"] and result["grad_specs"][0] == ["data"]
    assert result["local_shape"] == [2, 8, 8, 256]
    assert result["forward_error"] < 2e-5 * result["forward_scale"]
    for error, scale in zip(result["grad_errors"], result["grad_scales"], strict=True):
        assert error < 2e-5 * scale
