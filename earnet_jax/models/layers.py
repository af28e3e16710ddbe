"""The seam between the networks and the backends: the layer set a model is built from.

Every network here (ResNet18 and its BasicBlock, EfficientNet-Lite0, the PFA) takes
its convolution, BatchNorm, max pooling, depthwise convolution and fusion barrier
from one `LayerSet`, the way flax `examples/imagenet` passes `conv` and `norm` as
module fields. Two sets exist:

  "flax"  plain Flax / lax (`nn.Conv`'s `lax.conv_general_dilated`, `nn.BatchNorm`,
          `nn.max_pool`, a grouped convolution, no barrier): what GPUs and TPUs get,
          and the reference the other set is tested against.
  "cpu"   the XLA:CPU kernels of `earnet_jax.cpu` (direct and Winograd convolutions,
          hand-written backward passes, shifted-slice depthwise convolution, a
          fusion barrier in training); `python benchmarks/step_ablation.py` and
          `benchmarks/inference.py --layers=flax` measure what they buy.

Both sets create the same variables under the same names, and give the same values
and gradients to rounding, so a checkpoint trained with one predicts with the other.
`config.model.layers` is "auto", "flax" or "cpu"; "auto" is resolved from the devices
the model runs on (`resolve`: the trainer's mesh, the predictor's device), never from
the default backend at trace time.
"""

import dataclasses
import functools
from collections.abc import Callable

import flax.linen as nn
import jax

LAYER_SETS = ("auto", "flax", "cpu")


@dataclasses.dataclass(frozen=True)
class LayerSet:
    """What the networks build their layers from.

    conv_general_dilated: `nn.Conv(conv_general_dilated=...)`, lax's signature.
    batch_norm: a module class with `nn.BatchNorm`'s variables and the fields
        use_running_average, momentum, epsilon, dtype.
    max_pool: `(x [M, H, W, C], window, strides, padding) -> [M, ho, wo, C]`, padding
        `((top, bottom), (left, right))` with -inf.
    depthwise_conv: `(x [M, H, W, C], kernel [k, k, 1, C], stride, padding) ->
        [M, ho, wo, C]`, bias-free, explicit padding.
    barrier: `(x, token) -> x`, applied to large training activations whose
        producers XLA should not recompute inside their consumers; `token` is a
        replicated array the step depends on (a BatchNorm scale).
    """

    name: str
    conv_general_dilated: Callable
    batch_norm: type[nn.Module]
    max_pool: Callable
    depthwise_conv: Callable
    barrier: Callable


def _flax_max_pool(x, window, strides, padding):
    return nn.max_pool(x, tuple(window), tuple(strides), tuple(padding))


def _flax_depthwise_conv(x, kernel, stride, padding):
    return jax.lax.conv_general_dilated(
        x, kernel, (stride, stride), tuple(padding), dimension_numbers=("NHWC", "HWIO", "NHWC"),
        feature_group_count=x.shape[-1])


FLAX = LayerSet(name="flax", conv_general_dilated=jax.lax.conv_general_dilated,
                batch_norm=nn.BatchNorm, max_pool=_flax_max_pool,
                depthwise_conv=_flax_depthwise_conv, barrier=lambda x, token: x)


@functools.cache
def _cpu_layer_set():
    # Imported here: the flax set (GPU, TPU) never loads the CPU kernels.
    from earnet_jax.cpu import barrier, batch_norm, convolution, depthwise, direct_conv, pooling

    # The native library is built (or found in its cache) now, before any tracing;
    # a failed build is logged once and its convolutions fall back to XLA's.
    direct_conv.library()
    return LayerSet(name="cpu", conv_general_dilated=convolution.conv_general_dilated,
                    batch_norm=batch_norm.BatchNorm, max_pool=pooling.max_pool,
                    depthwise_conv=depthwise.depthwise_conv, barrier=barrier.barrier)


def layer_set(name):
    """The `LayerSet` called `name` ("flax" or "cpu"; "auto" must be `resolve`d first)."""
    if name == "flax":
        return FLAX
    if name == "cpu":
        return _cpu_layer_set()
    if name == "auto":
        raise ValueError('layers="auto" is resolved from devices first (models.layers.resolve)')
    raise ValueError(f"unknown layer set {name!r}; valid: {LAYER_SETS}")


def resolve(name, devices):
    """`name` ("auto", "flax" or "cpu") for a model that runs on `devices`: "auto" is
    "cpu" when every device is a CPU, else "flax"; "cpu" on other devices is an error."""
    if name not in LAYER_SETS:
        raise ValueError(f"unknown layer set {name!r}; valid: {LAYER_SETS}")
    platforms = {d.platform for d in devices}
    if not platforms:
        raise ValueError("resolve needs at least one device")
    on_cpu = platforms == {"cpu"}
    if name == "auto":
        return "cpu" if on_cpu else "flax"
    if name == "cpu" and not on_cpu:
        raise ValueError(f'layers="cpu" runs only on CPU devices, got {sorted(platforms)}')
    return name
