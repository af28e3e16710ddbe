"""Strided convolutions whose input gradient is one matmul and a scatter.

XLA:CPU computes the input gradient of a strided convolution as a convolution
over a zero-dilated copy of the output gradient, at twice the forward's time
or more (ResNet18 layer2's 3x3 stride-2 convolution on 40 images of 256x256:
forward 0.04 s, input gradient 0.15 s). Here that gradient is the matmul
`g @ W^T` (all kernel taps at once) followed by `windows.scatter_taps`: 0.08 s.
The kernel gradient of a 1x1 strided convolution (XLA: 0.05 s, transposing its
input) is the matmul of the strided input with `g` (0.02 s). Everything else is
XLA's. Values are `lax.conv_general_dilated`'s; gradients equal to rounding.
"""

from functools import partial

import jax
import jax.numpy as jnp

from earnet_jax.windows import scatter_taps, window_taps

# flax.linen.Conv's dimension numbers for NHWC inputs and HWIO kernels.
_NHWC = jax.lax.ConvDimensionNumbers(lhs_spec=(0, 3, 1, 2), rhs_spec=(3, 2, 0, 1),
                                     out_spec=(0, 3, 1, 2))


def _lax_conv(x, w, strides, padding):
    return jax.lax.conv_general_dilated(x, w, strides, padding, dimension_numbers=_NHWC)


@partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _strided_conv(x, w, strides, padding):
    return _lax_conv(x, w, strides, padding)


def _strided_conv_fwd(x, w, strides, padding):
    return _lax_conv(x, w, strides, padding), (x, w)


def _strided_conv_bwd(strides, padding, residuals, g):
    x, w = residuals
    kh, kw, c_in, _ = w.shape
    # [M, ho, wo, kh * kw * C_in]: row-major taps, the order scatter_taps expects.
    tap_grads = jnp.einsum("mhwo,abio->mhwabi", g, w).reshape(*g.shape[:3], kh * kw, c_in)
    g_x = scatter_taps([tap_grads[:, :, :, t] for t in range(kh * kw)], (kh, kw), strides,
                       padding, x.shape)
    if (kh, kw) == (1, 1):
        x_padded = jnp.pad(x, ((0, 0), *padding, (0, 0)))
        (x_tap,) = window_taps(x_padded, (1, 1), strides, g.shape[1:3])
        g_w = jnp.einsum("mhwi,mhwo->io", x_tap, g)[None, None]
    else:
        g_w = jax.vjp(lambda w: _lax_conv(x, w, strides, padding), w)[1](g)[0]
    return g_x, g_w


_strided_conv.defvjp(_strided_conv_fwd, _strided_conv_bwd)


def conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None,
                         rhs_dilation=None, dimension_numbers=None, feature_group_count=1,
                         precision=None):
    """`lax.conv_general_dilated` with the backward pass above for strided NHWC/HWIO
    convolutions with explicit padding (anything else goes to lax as it is); pass it as
    `nn.Conv(conv_general_dilated=...)`."""
    strides = tuple(window_strides)
    plain = all(d in (None, 1) for d in (*(lhs_dilation or ()), *(rhs_dilation or ())))
    if (strides != (1, 1) and plain and feature_group_count == 1 and precision is None
            and dimension_numbers == _NHWC and not isinstance(padding, str)):
        return _strided_conv(lhs, rhs, strides, tuple(tuple(p) for p in padding))
    return jax.lax.conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation,
                                        rhs_dilation, dimension_numbers, feature_group_count,
                                        precision=precision)
