"""`convolution.conv_general_dilated` with the batch split over 8 CPU devices, against
`lax.conv_general_dilated` on one: run by `run(...)` in a fresh process (the device
count is fixed at JAX's start), which prints one JSON line."""

import json
import os
import subprocess
import sys

# The checkout, so that the subprocess imports this earnet_jax whether or not it is installed.
_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run(x_shape, kernel_shape, strides, padding, kernel_scale=1.0, grad_argnums=(0, 1)):
    """Result dict of the check in a subprocess with `JAX_NUM_CPU_DEVICES=8`.

    x `[B, H, W, C]` and the kernel `[kh, kw, C, O]` are standard normals (the kernel
    times `kernel_scale`), x split on 'data'. Keys: devices, forward_hlo and grad_hlo
    (compiled), output_spec, local_shape, grad_specs, forward_error / forward_scale
    (max |difference| / max |lax|), grad_errors / grad_scales (per argnum, of the loss
    sum(y ** 2)).
    """
    arguments = dict(x_shape=x_shape, kernel_shape=kernel_shape, strides=strides,
                     padding=padding, kernel_scale=kernel_scale, grad_argnums=grad_argnums)
    out = subprocess.run([sys.executable, __file__, json.dumps(arguments)], capture_output=True,
                         text=True, timeout=300,
                         env=dict(os.environ, JAX_NUM_CPU_DEVICES="8", PYTHONPATH=os.pathsep.join(
                             p for p in (_REPO, os.environ.get("PYTHONPATH")) if p)))
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.splitlines()[-1])


def _check(x_shape, kernel_shape, strides, padding, kernel_scale, grad_argnums):
    import jax
    import numpy as np
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    from earnet_jax.cpu import convolution, direct_conv

    direct_conv.library()  # the build step the CPU layer set runs before tracing

    strides, padding, grad_argnums = tuple(strides), tuple(map(tuple, padding)), tuple(grad_argnums)
    dims = jax.lax.ConvDimensionNumbers((0, 3, 1, 2), (3, 2, 0, 1), (0, 3, 1, 2))

    def loss(conv, x, w):
        return (conv(x, w, strides, padding, dimension_numbers=dims) ** 2).sum()

    mesh = Mesh(np.array(jax.devices()), ("data",))
    rng = np.random.default_rng(0)
    x = rng.normal(size=x_shape).astype(np.float32)
    w = (rng.normal(size=kernel_shape) * kernel_scale).astype(np.float32)
    xs = jax.device_put(x, NamedSharding(mesh, P("data")))
    ws = jax.device_put(w, NamedSharding(mesh, P()))
    grad = jax.jit(jax.grad(lambda x, w: loss(convolution.conv_general_dilated, x, w),
                            grad_argnums))
    forward = jax.jit(lambda x, w: convolution.conv_general_dilated(
        x, w, strides, padding, dimension_numbers=dims))
    reference = jax.grad(lambda x, w: loss(jax.lax.conv_general_dilated, x, w), grad_argnums)
    y = forward(xs, ws)
    y_ref = jax.lax.conv_general_dilated(x, w, strides, padding, dimension_numbers=dims)
    got, expected = grad(xs, ws), reference(x, w)
    return dict(
        devices=jax.device_count(),
        forward_error=float(np.abs(y - y_ref).max()),
        forward_scale=float(np.abs(y_ref).max()),
        grad_errors=[float(np.abs(a - b).max()) for a, b in zip(got, expected, strict=True)],
        grad_scales=[float(np.abs(b).max()) for b in expected],
        grad_specs=[list(a.sharding.spec) for a in got],
        output_spec=list(y.sharding.spec),
        local_shape=list(y.addressable_shards[0].data.shape),
        forward_hlo=forward.lower(xs, ws).compile().as_text(),
        grad_hlo=grad.lower(xs, ws).compile().as_text())


if __name__ == "__main__":
    print(json.dumps(_check(**json.loads(sys.argv[1]))))
