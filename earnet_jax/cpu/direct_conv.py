"""A direct convolution on CPU for few channels: the ResNet stem and the convolutions
of up to 64 channels (which ones: `supports`).

XLA:CPU runs a convolution with 3 input channels as a matmul whose inner dimension
is the output channels, and its kernel gradient as a convolution over the batch:
the stem of the synthetic config (40 images of 80x80, 3 -> 16 channels, 7x7 stride
2) took 4.8 ms forward and 8.5 ms for the kernel gradient, at 256x256 and 64
channels 159 and 768 ms. `native/direct_conv.cc` keeps a block of outputs in
vector registers instead (1.3 / 1.6 ms and 88 / 50 ms on the same 2-core Xeon;
`python benchmarks/convolution.py` measures it); at 16 and 32 channels it runs the
forward at twice XLA's speed.

The library is compiled by `library()`, which the CPU layer set calls when it is
made (`models.layers`, before any tracing; `python -m earnet_jax.cpu.direct_conv`
builds it explicitly), with the machine's C++ compiler (`$CXX`, else `c++`) for
this CPU (`-march=native`), into a cache folder keyed by the source, the compiler,
jaxlib and the CPU (`$EARNET_JAX_CACHE_DIR`, else `~/.cache/earnet_jax`), and
registered as XLA FFI targets. Until it is loaded, where it cannot be built, or with
`EARNET_JAX_DIRECT_CONV=0`, `supports` is False and callers use XLA's convolution; a
failed build is logged once with the compiler's message.

The batch may be split over devices (`custom_partitioning`): each device convolves
its own images, and the kernel gradient is computed per image and summed by XLA.
"""

import ctypes
import hashlib
import logging
import os
import platform
import subprocess
import tempfile
import threading
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental.custom_partitioning import custom_partitioning
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

_SOURCE = Path(__file__).parent / "native" / "direct_conv.cc"
_FORWARD = "earnet_direct_conv_forward"
_KERNEL_GRAD = "earnet_direct_conv_kernel_grad"
# Which convolutions go here: those of images (few input channels), and those with
# at most MAX_CHANNELS channels in and out (3x3, 40 images: at 16 and 32 channels
# forward 2x and kernel gradient 2-4x XLA's speed, at 64 channels and 64x64 the same
# forward and 2.3x; at 128 channels the forward is half XLA's), each with at least
# MIN_OUTPUT_PIXELS output pixels per image (at 5x5 both directions are slower than
# XLA's: the per-image work no longer pays for padding each image and, in the kernel
# gradient, for writing one kernel gradient per image).
MAX_IMAGE_CHANNELS = 4
MAX_CHANNELS = 64
MIN_OUTPUT_PIXELS = 64

_lock = threading.Lock()
_built = {}  # "library": ctypes.CDLL, or None once building failed or is disabled


def _cache_dir():
    if os.environ.get("EARNET_JAX_CACHE_DIR"):
        return Path(os.environ["EARNET_JAX_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "earnet_jax"


def _cpu_signature():
    """What -march=native depends on: the CPU's model and feature flags."""
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return platform.processor() + platform.machine()
    keys = ("model name", "flags", "Features", "CPU part")
    return "\n".join(sorted({line for line in lines if line.split(":")[0].strip() in keys}))


def _compile_command(compiler, output):
    return [compiler, "-O3", "-march=native", "-std=c++17", "-shared", "-fPIC", "-w",
            f"-I{jax.ffi.include_dir()}", str(_SOURCE), "-o", str(output)]


def _build():
    """Compiles the library into the cache (once per source, compiler, jaxlib and CPU)
    -> its path."""
    compiler = os.environ.get("CXX", "c++")
    version = subprocess.run([compiler, "--version"], capture_output=True, text=True,
                             check=True).stdout
    key = hashlib.sha256("\0".join([_SOURCE.read_text(), version, jax.lib.__version__,
                                    _cpu_signature(),
                                    " ".join(_compile_command(compiler, ""))]).encode())
    path = _cache_dir() / f"direct_conv-{key.hexdigest()[:16]}.so"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        # Compile beside the target and rename: processes building at once each
        # write their own file, and the rename is atomic.
        fd, tmp = tempfile.mkstemp(suffix=".so", dir=path.parent)
        os.close(fd)
        try:
            subprocess.run(_compile_command(compiler, tmp), capture_output=True, text=True,
                           check=True, timeout=600)
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.remove(tmp)
    return path


def library():
    """The compiled library with its FFI targets registered, or None where it cannot be."""
    with _lock:
        if "library" not in _built:
            _built["library"] = None
            if os.environ.get("EARNET_JAX_DIRECT_CONV", "1") != "0":
                try:
                    lib = ctypes.CDLL(str(_build()))
                except (OSError, subprocess.SubprocessError) as e:
                    message = getattr(e, "stderr", None) or str(e)
                    logging.warning("direct convolution not built; XLA's convolution is used "
                                    "instead: %s", message.strip()[-2000:])
                else:
                    jax.ffi.register_ffi_target(
                        _FORWARD, jax.ffi.pycapsule(lib.EarnetDirectConvForward), platform="cpu")
                    jax.ffi.register_ffi_target(
                        _KERNEL_GRAD, jax.ffi.pycapsule(lib.EarnetDirectConvKernelGrad),
                        platform="cpu")
                    _built["library"] = lib
        return _built["library"]


def supports(x_shape, kernel_shape, dtype, strides, padding):
    """Whether `forward` and `kernel_grad` compute this NHWC x HWIO convolution with
    explicit `padding` (else use XLA's): False until `library()` has loaded the library,
    so that tracing never starts the compiler."""
    if (len(x_shape) != 4 or len(kernel_shape) != 4 or jnp.dtype(dtype) != jnp.float32
            or len(set(strides)) != 1):
        return False
    c_in, c_out = kernel_shape[2:]
    out_hw = [_output_size(x_shape[1 + d], kernel_shape[d], strides[0], padding[d])
              for d in range(2)]
    if ((c_in > MAX_IMAGE_CHANNELS and max(c_in, c_out) > MAX_CHANNELS)
            or out_hw[0] * out_hw[1] < MIN_OUTPUT_PIXELS):
        return False
    lib = _built.get("library")  # built by `library()` before tracing, never here
    if lib is None:
        return False
    lanes = lib.EarnetDirectConvLanes()
    return (c_out % lanes == 0 and c_out // lanes in (1, 2, 4, 8)
            and c_out // lanes <= lib.EarnetDirectConvMaxVectors())


def _attributes(stride, padding):
    (top, bottom), (left, right) = padding
    return dict(stride=np.int64(stride), pad_top=np.int64(top), pad_bottom=np.int64(bottom),
                pad_left=np.int64(left), pad_right=np.int64(right))


def _output_size(size, kernel, stride, pads):
    return (size + sum(pads) - kernel) // stride + 1


def _registered():
    if library() is None:
        raise RuntimeError("the direct convolution is not available here (see `supports`)")


def _forward_call(x, w, stride, padding):
    """x `[B, H, W, C]`, w `[kh, kw, C, O]` -> `[B, Ho, Wo, O]`."""
    _registered()
    shape = (x.shape[0], _output_size(x.shape[1], w.shape[0], stride, padding[0]),
             _output_size(x.shape[2], w.shape[1], stride, padding[1]), w.shape[3])
    return jax.ffi.ffi_call(_FORWARD, jax.ShapeDtypeStruct(shape, x.dtype))(
        x, w, **_attributes(stride, padding))


def _kernel_grad_call(x, dy, kernel_hw, stride, padding):
    """x `[B, H, W, C]`, dy `[B, Ho, Wo, O]` -> per-image kernel gradients
    `[B, kh, kw, C, O]`."""
    _registered()
    shape = (x.shape[0], *kernel_hw, x.shape[3], dy.shape[3])
    return jax.ffi.ffi_call(_KERNEL_GRAD, jax.ShapeDtypeStruct(shape, x.dtype))(
        x, dy, **_attributes(stride, padding))


def _batch_parallel(op, rule, batched, num_static):
    """`op(a, b, *static)` wrapped so that its leading (batch) dimension may stay split
    over devices: the result and the operands marked in `batched` keep the first
    operand's batch sharding, and everything else is whole on every device."""
    wrapped = custom_partitioning(op, static_argnums=tuple(range(2, 2 + num_static)))

    def partition(*args):
        *static, mesh, arg_shapes, _ = args
        spec = arg_shapes[0].sharding.spec
        batch = NamedSharding(mesh, P(spec[0] if len(spec) else None))
        whole = NamedSharding(mesh, P())
        arg_shardings = tuple(batch if b else whole for b in batched)
        return mesh, lambda a, b: op(a, b, *static), batch, arg_shardings

    wrapped.def_partition(partition=partition, sharding_rule=rule)
    return wrapped


_forward = _batch_parallel(_forward_call, "b h w c, i j c o -> b p q o", (True, False), 2)
_kernel_grad = _batch_parallel(_kernel_grad_call, "b h w c, b p q o -> b i j c o",
                               (True, True), 3)


def forward(x, w, stride, padding):
    """x `[B, H, W, C]`, w `[kh, kw, C, O]`, explicit `padding` ((top, bottom),
    (left, right)) -> `[B, Ho, Wo, O]`, as `lax.conv_general_dilated`; no gradient
    (see convolution.py); check `supports` first."""
    return _forward(x, w, stride, padding)


def kernel_grad(x, dy, kernel_hw, stride, padding):
    """The kernel gradient `[kh, kw, C, O]` of `forward` for x `[B, H, W, C]` and the
    output's gradient dy `[B, Ho, Wo, O]`."""
    return _kernel_grad(x, dy, tuple(kernel_hw), stride, padding).sum(0)


if __name__ == "__main__":  # explicit build step: python -m earnet_jax.cpu.direct_conv
    print(_build() if library() is not None else "direct convolution not built (see the log)")
