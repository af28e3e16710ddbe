"""The direct convolution (native/direct_conv.cc through `convolution.conv_general_dilated`)
against `lax.conv_general_dilated`'s values and gradients, split over 8 CPU devices, and
XLA's convolution taking over where the library cannot be built."""

import os
import subprocess
import sys
import textwrap

import conv_split_check
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from earnet_jax.cpu import convolution, direct_conv

pytestmark = pytest.mark.cpu_only  # the CPU layer set's kernels

_DIMS = ("NHWC", "HWIO", "NHWC")


def _lax(x, w, stride, padding):
    return jax.lax.conv_general_dilated(x, w, (stride, stride), padding, dimension_numbers=_DIMS)


def _ours(x, w, stride, padding):
    dims = jax.lax.conv_dimension_numbers(x.shape, w.shape, _DIMS)
    return convolution.conv_general_dilated(x, w, (stride, stride), padding,
                                            dimension_numbers=dims)


@pytest.fixture(scope="module")
def built():
    if direct_conv.library() is None:
        pytest.skip("no C++ compiler here: XLA's convolution is used (see the fallback test)")


@pytest.mark.parametrize("x_shape, kernel, stride, padding, c_out", [
    ((2, 17, 15, 3), 7, 2, ((3, 3), (3, 3)), 16),   # the stem, odd sizes
    ((3, 20, 18, 3), 3, 2, ((1, 0), (2, 1)), 32),   # asymmetric padding
    ((2, 9, 9, 16), 3, 1, ((1, 1), (1, 1)), 16),    # a residual block's conv
    ((2, 8, 9, 32), 3, 1, ((1, 1), (1, 1)), 32),
    ((2, 17, 17, 16), 3, 2, ((1, 1), (1, 1)), 32),  # strided: scatter input gradient
    ((1, 26, 29, 4), 5, 3, ((2, 2), (0, 1)), 64),
])
def test_matches_lax_values_and_gradients(built, x_shape, kernel, stride, padding, c_out):
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=x_shape), jnp.float32)
    w = jnp.asarray(rng.normal(size=(kernel, kernel, x_shape[-1], c_out)), jnp.float32)
    # 64 output channels are 8 vectors of 8 floats on AVX2, which does not keep them in
    # registers: XLA's convolution there.
    lib = direct_conv.library()
    fits = c_out // lib.EarnetDirectConvLanes() <= lib.EarnetDirectConvMaxVectors()
    assert direct_conv.supports(x.shape, w.shape, x.dtype, (stride, stride), padding) == fits
    hlo = jax.jit(_ours, static_argnums=(2, 3)).lower(x, w, stride, padding).as_text()
    assert ("earnet_direct_conv_forward" in hlo) == fits
    y, vjp = jax.vjp(lambda x, w: _ours(x, w, stride, padding), x, w)
    r_y, r_vjp = jax.vjp(lambda x, w: _lax(x, w, stride, padding), x, w)
    np.testing.assert_allclose(y, r_y, rtol=1e-5, atol=1e-4)
    g = jnp.asarray(rng.normal(size=y.shape), jnp.float32)
    for ours, reference in zip(vjp(g), r_vjp(g), strict=True):
        np.testing.assert_allclose(ours, reference, rtol=1e-5, atol=1e-4)


def test_kernel_gradient_of_many_images_matches_lax(built):
    """The per-image kernel gradients, summed by XLA."""
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.normal(size=(5, 24, 20, 3)), jnp.float32)
    g = jnp.asarray(rng.normal(size=(5, 12, 10, 16)), jnp.float32)
    padding = ((3, 3), (3, 3))
    assert direct_conv.supports(x.shape, (7, 7, 3, 16), x.dtype, (2, 2), padding)
    ours = direct_conv.kernel_grad(x, g, (7, 7), 2, padding)
    reference = jax.vjp(lambda w: _lax(x, w, 2, padding), jnp.zeros((7, 7, 3, 16)))[1](g)[0]
    np.testing.assert_allclose(ours, reference, rtol=1e-5, atol=1e-4)


def test_other_convolutions_stay_with_xla(built):
    pad = ((1, 1), (1, 1))
    assert direct_conv.supports((2, 8, 8, 3), (3, 3, 3, 16), jnp.float32, (1, 1), pad)
    assert not direct_conv.supports((2, 8, 8, 3), (3, 3, 3, 5), jnp.float32, (1, 1), pad)
    assert not direct_conv.supports((2, 8, 8, 3), (3, 3, 3, 16), jnp.bfloat16, (1, 1), pad)
    assert not direct_conv.supports((2, 8, 8, 3), (3, 3, 3, 16), jnp.float32, (1, 2), pad)
    assert not direct_conv.supports((2, 8, 8, 64), (3, 3, 64, 128), jnp.float32, (1, 1), pad)
    assert not direct_conv.supports((2, 7, 8, 3), (3, 3, 3, 16), jnp.float32, (1, 1), pad)


def _run(script, **env):
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300, env=dict(os.environ, **env))
    assert out.returncode == 0, out.stderr[-3000:]
    return out


def test_batch_stays_split_over_devices(built):
    """8 CPU devices, batch split on 'data': each device convolves its own 2 images (no
    all-gather of the images); values and kernel gradient equal one device's."""
    result = conv_split_check.run((16, 32, 32, 3), (7, 7, 3, 16), (2, 2), ((3, 3), (3, 3)),
                                  grad_argnums=(1,))
    hlo = result["forward_hlo"] + result["grad_hlo"]
    assert result["devices"] == 8
    assert "earnet_direct_conv_forward" in hlo
    assert "earnet_direct_conv_kernel_grad" in hlo
    assert "all-gather" not in hlo
    assert result["output_spec"] == ["data"]
    assert result["local_shape"] == [2, 16, 16, 16]
    assert result["forward_error"] < 1e-4
    assert result["grad_errors"][0] < 1e-5 * result["grad_scales"][0]


_FALLBACK_SCRIPT = textwrap.dedent("""
    import jax, jax.numpy as jnp, numpy as np
    from earnet_jax.cpu import convolution
    from earnet_jax.cpu import direct_conv
    x = jnp.asarray(np.random.default_rng(0).normal(size=FALLBACK_SHAPE), jnp.float32)
    w = jnp.ones((7, 7, 3, 16), jnp.float32)
    dims = jax.lax.ConvDimensionNumbers((0, 3, 1, 2), (3, 2, 0, 1), (0, 3, 1, 2))
    args = ((2, 2), ((3, 3), (3, 3)))
    direct_conv.library()  # the build step the CPU layer set runs before tracing
    y = convolution.conv_general_dilated(x, w, *args, dimension_numbers=dims)
    r = jax.lax.conv_general_dilated(x, w, *args, dimension_numbers=dims)
    print(direct_conv.supports(x.shape, w.shape, x.dtype, *args), float(np.abs(y - r).max()))
""")


_FALLBACK_SHAPE = (2, 20, 20, 3)
_FALLBACK_SCRIPT = _FALLBACK_SCRIPT.replace("FALLBACK_SHAPE", str(_FALLBACK_SHAPE))


def test_fallback_shape_is_direct_when_built(built):
    """The shape of the tests below takes the direct path where nothing stops it."""
    assert direct_conv.supports(_FALLBACK_SHAPE, (7, 7, 3, 16), jnp.float32, (2, 2),
                                ((3, 3), (3, 3)))


def test_without_a_compiler_xla_convolves_and_says_why(tmp_path):
    out = _run(_FALLBACK_SCRIPT, CXX=str(tmp_path / "no-such-compiler"),
               EARNET_JAX_CACHE_DIR=str(tmp_path / "cache"))
    supported, error = out.stdout.split()
    assert supported == "False" and float(error) < 1e-4
    assert "direct convolution not built" in out.stderr
    assert "no-such-compiler" in out.stderr


def test_disabled_by_environment():
    out = _run(_FALLBACK_SCRIPT, EARNET_JAX_DIRECT_CONV="0")
    assert out.stdout.split()[0] == "False"
