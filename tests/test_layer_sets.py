"""The two layer sets (models.layers): "flax" is plain Flax / lax (no custom VJP, custom
call or conditional in its jaxpr or compiled HLO), "cpu" gives the same outputs and
gradients on the same variables for both encoders, and "auto" follows the devices."""

import subprocess
import sys
import textwrap

import jax
import jax.extend.core as jax_core
import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from earnet_jax.models import earnet as model_lib
from earnet_jax.models import layers

# Shapes at which every CPU kernel acts: the stem (3 -> 16 channels) and 16-channel
# layer1 go to the direct convolution, layer3's 256 -> 256 3x3 convolutions (4x4 output)
# to Winograd, the strided ones to the scatter VJP, plus BatchNorm and max pooling.
SIZE, N = 64, 3
# The float64 comparison runs smaller: the flax set's grouped (depthwise) convolution is
# slow in float64 on XLA:CPU, and no float64 path depends on the size.
SIZE_F64 = 32
_CUSTOM_PRIMITIVES = ("custom_vjp_call", "custom_vjp_call_jaxpr", "cond", "ffi_call",
                      "custom_partitioning", "custom_call", "optimization_barrier")


def _config(encoder, layer_set, size=SIZE):
    cfg = model_lib.default_model_config()
    cfg.update(encoder=encoder, widths=(16, 32, 256), pfa_width=16, rotation_hidden=16,
               confidence_hidden=(16,), num_bins=12, layers=layer_set,
               image_size=(size, size))
    return cfg


def _variables(net, size=SIZE, compiler_options=None):
    return model_lib.init_variables(net, jax.random.key(0, impl="rbg"), N, (size, size),
                                    compiler_options)


# XLA:CPU's cheapest backend (LLVM) optimisation, as the training tests' subprocesses use,
# for the float32 pass of the agreement test (both sets alike): compiling dominates it.
# Not for the float64 pass: its gradient is ill-conditioned enough that code generation
# alone moves it (measured on efficientnet_lite0: the cpu set's gradient 5.7e-6 between
# levels, and 4.3e-5 from the flax set's compiled by default), and the flax set's grouped
# convolution runs ~10x slower unoptimised.
CHEAP_COMPILE = {"xla_backend_optimization_level": 0}


def _loss_fn(net, train=True):
    """Loss of a forward (training: batch statistics, else running averages) with fixed
    random weights on every output, so that the gradient reaches every parameter."""
    rng = np.random.default_rng(1)
    w_logits = jnp.asarray(rng.normal(size=(2, N * (N - 1) // 2, 3, 12)), jnp.float32)
    w_conf = jnp.asarray(rng.normal(size=(2, N * (N - 1) // 2)), jnp.float32)

    def loss(params, batch_stats, images):
        out, updates = net.apply({"params": params, "batch_stats": batch_stats}, images,
                                 train=train, use_averaging=False, mutable=["batch_stats"])
        value = (jnp.sum(out.euler_logits * w_logits) + jnp.sum(out.confidences * w_conf)
                 + jnp.sum(out.relative_rotations))
        return value, (out, updates["batch_stats"])

    return loss


def _images(size=SIZE):
    return jnp.asarray(np.random.default_rng(2).uniform(0, 255, (2, N, size, size, 3)),
                       jnp.float32)


def _primitives(jaxpr):
    names = set()
    for eqn in jaxpr.eqns:
        names.add(eqn.primitive.name)
        for value in eqn.params.values():
            for sub in (value if isinstance(value, (list, tuple)) else [value]):
                if isinstance(sub, jax_core.ClosedJaxpr):
                    names |= _primitives(sub.jaxpr)
                elif isinstance(sub, jax_core.Jaxpr):
                    names |= _primitives(sub)
    return names


@pytest.mark.parametrize("encoder", model_lib.ENCODERS)
def test_flax_layer_set_is_plain_flax(encoder):
    net = model_lib.build_model(_config(encoder, "flax"))
    variables = _variables(net)
    loss = _loss_fn(net)
    grad = jax.grad(loss, has_aux=True)
    args = (variables["params"], variables["batch_stats"], _images())
    for fn in (loss, grad):
        assert not _primitives(jax.make_jaxpr(fn)(*args).jaxpr) & set(_CUSTOM_PRIMITIVES)
    hlo = jax.jit(grad).lower(*args).compile().as_text()
    assert "custom-call" not in hlo and "conditional" not in hlo
    if jax.default_backend() != "cpu":
        return
    # The same check sees the CPU set's kernels (it can fail).
    cpu = _loss_fn(model_lib.build_model(_config(encoder, "cpu")))
    assert "custom_vjp_call" in _primitives(jax.make_jaxpr(cpu)(*args).jaxpr)


def _relative_error(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30)


def _flat(tree):
    return np.concatenate([np.ravel(x) for x in jax.tree.leaves(tree)])


@pytest.mark.cpu_only
@pytest.mark.parametrize("encoder, dtype", [
    *((encoder, dtype) for encoder in model_lib.ENCODERS for dtype in ("float32", "float64")
      if (encoder, dtype) != ("efficientnet_lite0", "float64")),
    # The flax set's float64 depthwise convolution takes minutes on XLA:CPU; the CPU
    # depthwise kernel's float64 values and gradients are checked on their own in
    # tests/test_layers.py.
    pytest.param("efficientnet_lite0", "float64", marks=pytest.mark.slow)])
def test_cpu_and_flax_layer_sets_agree(encoder, dtype, x64):
    """Same variables, same images, the flax set as the reference, each to 1e-5 relative:
    in float32, the outputs and the gradient of all parameters through the inference
    forward (running statistics), which covers the direct and Winograd convolutions and
    their backward passes; in float64, the outputs, updated batch statistics and gradient
    of the training forward (BatchNorm's, max pooling's, the strided convolutions' and
    the depthwise backward passes and the barrier, under batch statistics).

    The training gradient is held to 1e-5 in float64 only: in float32 a ReLU input that
    is zero to rounding can take the other side in one set, which moves every gradient
    upstream of it. Measured on this test's ResNet18: one such flip in layer3_0.bn1 put the
    float32 cpu set 5.8e-4 from a float64 reference and the flax set 7e-7 (on another CPU
    or seed the flip can fall in either set)."""
    results = {}
    size = SIZE if dtype == "float32" else SIZE_F64
    nets = {}
    for name in ("flax", "cpu"):
        cfg = _config(encoder, name, size)
        cfg.dtype = dtype
        nets[name] = model_lib.build_model(cfg)
    options = CHEAP_COMPILE if dtype == "float32" else None
    variables = _variables(nets["flax"], size, options)
    args = jax.tree.map(lambda x, dtype=dtype: x.astype(dtype),
                        (variables["params"], variables["batch_stats"], _images(size)))
    for name, net in nets.items():
        train = dtype == "float64"  # the inference forward in float32 (see above)
        grad, (out, stats) = jax.jit(jax.grad(_loss_fn(net, train), has_aux=True),
                                     compiler_options=options)(*args)
        for k, value in enumerate(v for v in out if v is not None):
            results[name, f"{dtype} output {k}"] = value
        results[name, f"{dtype} gradient"] = grad
        if train:
            results[name, "batch statistics"] = stats
    for key in {k for _, k in results}:
        assert jax.tree.structure(results["cpu", key]) == jax.tree.structure(results["flax", key])
        error = _relative_error(_flat(results["cpu", key]), _flat(results["flax", key]))
        assert error < 1e-5, (key, error)


def test_resolve_follows_the_devices():
    class Device:
        def __init__(self, platform):
            self.platform = platform

    cpu, gpu = Device("cpu"), Device("gpu")
    assert layers.resolve("auto", [cpu, cpu]) == "cpu"
    assert layers.resolve("auto", [gpu]) == "flax"
    assert layers.resolve("flax", [cpu]) == "flax"
    with pytest.raises(ValueError, match="only on CPU devices"):
        layers.resolve("cpu", [gpu])
    with pytest.raises(ValueError, match="unknown layer set"):
        layers.resolve("tpu", [cpu])
    net = model_lib.build_model(ml_collections.ConfigDict(_config("resnet18", "auto")),
                                devices=[gpu])
    assert net.layers == "flax"


@pytest.mark.cpu_only
def test_barrier_adds_no_collective_under_a_mesh(subprocess_env):
    """The CPU set's training forward on 8 CPU devices, batch split on 'data': the compiled
    HLO has the barrier's conditionals and no collective outside BatchNorm's statistics
    (the flax set's forward has the same collectives and no conditional)."""
    script = textwrap.dedent("""
        import re
        import jax, jax.numpy as jnp
        from jax.sharding import NamedSharding, PartitionSpec as P
        from earnet_jax import sharding
        from earnet_jax.models import earnet as model_lib
        mesh = sharding.make_mesh()
        counts = {}
        for name in ("flax", "cpu"):
            cfg = model_lib.default_model_config()
            cfg.update(widths=(64, 64, 64), pfa_width=16, rotation_hidden=16,
                       confidence_hidden=(16,), num_bins=12, layers=name,
                       image_size=(128, 128))
            net = model_lib.build_model(cfg, mesh.devices.flat)
            variables = model_lib.init_variables(net, jax.random.key(0, impl="rbg"), 2,
                                                 (128, 128))
            images = jax.device_put(jnp.zeros((8, 2, 128, 128, 3)),
                                    NamedSharding(mesh, P("data")))
            variables = sharding.replicate(variables, mesh)
            fwd = jax.jit(lambda v, x: net.apply(v, x, train=True, use_averaging=False,
                                                 mutable=["batch_stats"]))
            hlo = fwd.lower(variables, images).compile().as_text()
            ops = re.findall(r"= \\S+ (all-reduce|all-gather|collective-permute|"
                             r"all-to-all|reduce-scatter|conditional)\\(", hlo)
            counts[name] = {op: ops.count(op) for op in set(ops)}
        print(counts["flax"])
        print(counts["cpu"])
    """)
    env = dict(subprocess_env, JAX_NUM_CPU_DEVICES="8")
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                         text=True, check=True).stdout.splitlines()
    flax_ops, cpu_ops = (eval(line) for line in out[-2:])  # noqa: S307 (dict literals we print)
    assert "conditional" not in flax_ops and cpu_ops.get("conditional", 0) >= 4
    cpu_ops.pop("conditional")
    assert cpu_ops == flax_ops
