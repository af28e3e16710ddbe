"""The CPU layer set's layers (`models.layers`, "cpu": the XLA:CPU kernels of
`earnet_jax.cpu`) against the flax set's (plain Flax / lax) one by one, forward +
backward at the paper's pretraining shapes (40 images of 256x256, full-width
ResNet18): where `benchmarks/step_ablation.py` gives a layer's share of the whole
train step, this shows the layer alone, with its numerical difference.

    python benchmarks/layers.py [--images=40 --reps=5 --json_out=FILE]

Rows: max pooling (`pooling.max_pool` vs `nn.max_pool`), BatchNorm + ReLU
(`batch_norm.BatchNorm` vs `nn.BatchNorm`), the kernel gradient of a convolution whose
input is BatchNorm + residual + ReLU (with and without `barrier.barrier` on that
input; its token, as a BatchNorm scale in the model, is an argument of the jitted
function so that XLA cannot fold the barrier's predicate), and strided convolutions
(`convolution.conv_general_dilated` vs `lax.conv_general_dilated`). "ours" is the
CPU set's field (`layers._cpu_layer_set()`, which also loads the direct
convolution's library, so that `direct_conv` runs where it supports the shape),
"flax" is `layers.FLAX`'s. The two variants of a row are timed in turn, --reps
rounds, medians; the largest difference of their outputs and gradients (relative
to the largest value of each) is printed beside them.
"""

import common
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

from earnet_jax.cpu import convolution
from earnet_jax.models import layers

flags.DEFINE_integer("images", 40, "Encoder batch (20 pairs of the paper's pretraining).")
flags.DEFINE_integer("reps", 5, "Timed rounds per variant.")
flags.DEFINE_string("json_out", None, "Also write the JSON results here.")
FLAGS = flags.FLAGS

_NHWC = convolution._NHWC


def _bn_relu(module):
    def fn(x, params):
        y, _ = module.apply({"params": params, "batch_stats": {
            "mean": jnp.zeros(x.shape[-1]), "var": jnp.ones(x.shape[-1])}}, x,
            mutable=["batch_stats"])
        return nn.relu(y)
    return fn


def _cases(m):
    """name -> (shapes of the arguments, {variant: fn(*args)}), both variants differentiable
    in every argument."""
    cpu, flax = layers._cpu_layer_set(), layers.FLAX
    pad = ((1, 1), (1, 1))
    bn = dict(use_running_average=False, momentum=0.9, epsilon=1e-5)

    def residual_input_kernel_grad(layer_set):
        def fn(z1, z2, w, token):
            # A BasicBlock output (two normalised convolution outputs, added, ReLU) feeding
            # the next convolution, behind the set's barrier (the flax set's is none).
            x = nn.relu((z1 - z1.mean()) * 0.5 + (z2 - z2.mean()) * 2.0)
            x = layer_set.barrier(x, token)
            return jax.lax.conv_general_dilated(x, w, (1, 1), pad, dimension_numbers=_NHWC)
        return fn

    def strided(conv, stride, k):
        p = k // 2
        return lambda x, w: conv(x, w, (stride, stride), ((p, p), (p, p)),
                                 dimension_numbers=_NHWC)

    return {
        "max pool 3x3 s2, stem": ([(m, 128, 128, 64)], {
            "flax": lambda x: flax.max_pool(x, (3, 3), (2, 2), pad),
            "ours": lambda x: cpu.max_pool(x, (3, 3), (2, 2), pad)}),
        "BatchNorm+ReLU, stem": ([(m, 128, 128, 64), {"scale": (64,), "bias": (64,)}], {
            "flax": _bn_relu(flax.batch_norm(**bn)), "ours": _bn_relu(cpu.batch_norm(**bn))}),
        "BatchNorm+ReLU, layer1": ([(m, 64, 64, 64), {"scale": (64,), "bias": (64,)}], {
            "flax": _bn_relu(flax.batch_norm(**bn)), "ours": _bn_relu(cpu.batch_norm(**bn))}),
        "conv kernel grad, layer1 input": ([(m, 64, 64, 64), (m, 64, 64, 64), (3, 3, 64, 64),
                                            (64,)], {
            "flax": residual_input_kernel_grad(flax), "ours": residual_input_kernel_grad(cpu)}),
        "conv 3x3 s2, layer2": ([(m, 64, 64, 64), (3, 3, 64, 128)], {
            "flax": strided(flax.conv_general_dilated, 2, 3),
            "ours": strided(cpu.conv_general_dilated, 2, 3)}),
        "conv 1x1 s2, layer2": ([(m, 64, 64, 64), (1, 1, 64, 128)], {
            "flax": strided(flax.conv_general_dilated, 2, 1),
            "ours": strided(cpu.conv_general_dilated, 2, 1)}),
        "conv 3x3 s2, layer3": ([(m, 32, 32, 128), (3, 3, 128, 256)], {
            "flax": strided(flax.conv_general_dilated, 2, 3),
            "ours": strided(cpu.conv_general_dilated, 2, 3)}),
    }


def _arguments(shapes, key):
    leaves, tree = jax.tree.flatten(shapes, is_leaf=lambda s: isinstance(s, tuple))
    keys = jax.random.split(key, len(leaves))
    values = [jax.random.normal(k, s) for k, s in zip(keys, leaves, strict=True)]
    return jax.tree.unflatten(tree, values)


def _forward_backward(fn, args, out_grad):
    """Jitted forward + gradient of every argument, the output's cotangent fixed."""
    def both(*args):
        out, vjp = jax.vjp(fn, *args)
        return out, vjp(out_grad)
    return jax.jit(both)


def main(argv):
    del argv
    results = dict(cpu=common.cpu_name(), images=FLAGS.images, reps=FLAGS.reps, rows=[])
    for name, (shapes, variants) in _cases(FLAGS.images).items():
        args = _arguments(shapes, jax.random.key(0))
        out_grad = jax.random.normal(jax.random.key(1), jax.eval_shape(
            variants["flax"], *args).shape)
        compiled = {v: _forward_backward(fn, args, out_grad) for v, fn in variants.items()}
        outputs = {v: jax.block_until_ready(f(*args)) for v, f in compiled.items()}
        difference = max(float(jnp.max(jnp.abs(a - b)) / jnp.max(jnp.abs(a))) for a, b in zip(
            jax.tree.leaves(outputs["flax"]), jax.tree.leaves(outputs["ours"]), strict=True))
        times = {v: [] for v in compiled}
        for _ in range(FLAGS.reps):
            for v, f in compiled.items():
                times[v] += common.call_times(
                    lambda f=f, args=args: jax.block_until_ready(f(*args)), 0, 1)
        row = dict(layer=name, max_rel_difference=difference,
                   **{f"{v}_s": float(np.median(t)) for v, t in times.items()})
        results["rows"].append(row)
        print(f"{name}: done", flush=True)
    common.emit(_table(results), results, FLAGS.json_out)


def _table(results):
    lines = [f"CPU: {results['cpu']}; forward + backward seconds, median of {results['reps']}; "
             "'flax' = the flax layer set's, 'ours' = the cpu layer set's (models.layers)",
             f"{'layer':32} {'flax s':>8} {'ours s':>8} {'speed-up':>9} {'rel diff':>11}"]
    for r in results["rows"]:
        lines.append(f"{r['layer']:32} {r['flax_s']:>8.3f} {r['ours_s']:>8.3f} "
                     f"{r['flax_s'] / r['ours_s']:>8.2f}x {r['max_rel_difference']:>11.1e}")
    return "\n".join(lines)


if __name__ == "__main__":
    common.run(main)
