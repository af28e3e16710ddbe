"""The model's convolutions: direct ones for few channels and Winograd's for many on CPU,
and strided ones whose input gradient is one matmul and a scatter.

XLA:CPU computes the input gradient of a strided convolution as a convolution
over a zero-dilated copy of the output gradient, at twice the forward's time
or more (ResNet18 layer2's 3x3 stride-2 convolution on 40 images of 256x256:
forward 0.04 s, input gradient 0.15 s). Here that gradient is the matmul
`g @ W^T` (all kernel taps at once) followed by `windows.scatter_taps`: 0.08 s.
The kernel gradient of a 1x1 strided convolution (XLA: 0.05 s, transposing its
input) is the matmul of the strided input with `g` (0.02 s). Convolutions
with few channels (the stem, up to 64 channels: `direct_conv.supports`) go to
`direct_conv` on CPU: forward, kernel gradient, and the input gradient where the
stride is 1. Stride-1 3x3 convolutions of at least 256 channels (layer3 and the
PFA: `winograd.supports`) run their forward and input gradient as Winograd's
F(4x4, 3x3) matmuls on CPU; their kernel gradient stays XLA's (through Winograd it
was slower). Everything else is XLA's. Values and gradients are
`lax.conv_general_dilated`'s, to rounding.
"""

from functools import partial

import jax
import jax.numpy as jnp

from earnet_jax.cpu import direct_conv, winograd
from earnet_jax.cpu.windows import scatter_taps, window_taps

# flax.linen.Conv's dimension numbers for NHWC inputs and HWIO kernels.
_NHWC = jax.lax.ConvDimensionNumbers(lhs_spec=(0, 3, 1, 2), rhs_spec=(3, 2, 0, 1),
                                     out_spec=(0, 3, 1, 2))


def _lax_conv(x, w, strides, padding):
    return jax.lax.conv_general_dilated(x, w, strides, padding, dimension_numbers=_NHWC)


def forward_path(x_shape, kernel_shape, dtype, strides, padding):
    """Which computes the forward of this NHWC x HWIO convolution with explicit
    `padding`: "direct" (`direct_conv`), "winograd" or "xla"."""
    if direct_conv.supports(x_shape, kernel_shape, dtype, strides, padding):
        return "direct"
    if winograd.supports(x_shape, kernel_shape, dtype, strides, padding):
        return "winograd"
    return "xla"


def _forward(x, w, strides, padding):
    path = forward_path(x.shape, w.shape, x.dtype, strides, padding)
    if path == "direct":
        return direct_conv.forward(x, w, strides[0], padding)
    if path == "winograd":
        return winograd.conv3x3(x, w, padding)
    return _lax_conv(x, w, strides, padding)


@partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def _conv(x, w, strides, padding):
    return _forward(x, w, strides, padding)


def _conv_fwd(x, w, strides, padding):
    return _forward(x, w, strides, padding), (x, w)


def _input_grad(x, w, g, strides, padding):
    kh, kw, c_in, _ = w.shape
    if strides == (1, 1):
        # The adjoint of a stride-1 convolution: the flipped, transposed kernel over g.
        adjoint_padding = tuple((k - 1 - a, k - 1 - b)
                                for k, (a, b) in zip((kh, kw), padding, strict=True))
        w_adjoint = jnp.flip(w, (0, 1)).transpose(0, 1, 3, 2)
        if min(min(p) for p in adjoint_padding) >= 0:
            return _forward(g, w_adjoint, strides, adjoint_padding)
        return jax.vjp(lambda x: _lax_conv(x, w, strides, padding), x)[1](g)[0]
    # [M, ho, wo, kh * kw * C_in]: row-major taps, the order scatter_taps expects.
    tap_grads = jnp.einsum("mhwo,abio->mhwabi", g, w).reshape(*g.shape[:3], kh * kw, c_in)
    return scatter_taps([tap_grads[:, :, :, t] for t in range(kh * kw)], (kh, kw), strides,
                        padding, x.shape)


def _kernel_grad(x, w, g, strides, padding):
    if direct_conv.supports(x.shape, w.shape, x.dtype, strides, padding):
        return direct_conv.kernel_grad(x, g, w.shape[:2], strides[0], padding)
    if w.shape[:2] == (1, 1) and strides != (1, 1):
        x_padded = jnp.pad(x, ((0, 0), *padding, (0, 0)))
        (x_tap,) = window_taps(x_padded, (1, 1), strides, g.shape[1:3])
        return jnp.einsum("mhwi,mhwo->io", x_tap, g)[None, None]
    return jax.vjp(lambda w: _lax_conv(x, w, strides, padding), w)[1](g)[0]


def _conv_bwd(strides, padding, residuals, g):
    x, w = residuals
    return (_input_grad(x, w, g, strides, padding), _kernel_grad(x, w, g, strides, padding))


_conv.defvjp(_conv_fwd, _conv_bwd)


def conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None,
                         rhs_dilation=None, dimension_numbers=None, feature_group_count=1,
                         precision=None):
    """`lax.conv_general_dilated` for NHWC/HWIO convolutions with explicit padding,
    computed by `direct_conv` or `winograd` where they `supports` them and with the
    backward pass above where they are strided; anything else goes to lax as it is. Pass it as
    `nn.Conv(conv_general_dilated=...)`."""
    strides = tuple(window_strides)
    plain = all(d in (None, 1) for d in (*(lhs_dilation or ()), *(rhs_dilation or ())))
    if (plain and feature_group_count == 1 and precision is None
            and dimension_numbers == _NHWC and not isinstance(padding, str)):
        padding = tuple(tuple(p) for p in padding)
        if (strides != (1, 1)
                or forward_path(lhs.shape, rhs.shape, lhs.dtype, strides, padding) != "xla"):
            return _conv(lhs, rhs, strides, padding)
    return jax.lax.conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation,
                                        rhs_dilation, dimension_numbers, feature_group_count,
                                        precision=precision)
