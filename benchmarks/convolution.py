"""Where the CPU training step loses to PyTorch: the paper model's convolutions one by one,
as XLA's convolution against the same convolution written as im2col + one matmul, forward
and forward + backward (the gradient with respect to input and kernel), float32 and
bfloat16, with the machine's 2048^3 matmul rate measured in the same run.

    python benchmarks/convolution.py [--pairs=42 --images=56 --reps=3 --json_out=FILE]

Shapes are those of `configs/default.py` (ResNet18 at full width, 256x256, PFA
512): the encoder's 3x3 / 1x1 convolutions on --images images and the PFA
block's on --pairs image pairs. The variants of one shape are timed in turn,
--reps rounds, and each figure is a median, so load on a shared machine
falls on all of them alike. XLA flags (for example
`XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=individual_convolution`) apply
to the whole run: run the script once per setting to compare them.
"""

import time

import common
import jax
import jax.numpy as jnp
import numpy as np
from absl import flags
from jax import lax

import earnet_jax  # noqa: F401  (its XLA:CPU flags, set before the first computation)

flags.DEFINE_integer("pairs", 42, "PFA batch: image pairs (2 sets of 7 give 42).")
flags.DEFINE_integer("images", 56, "Encoder batch: images (8 sets of 7).")
flags.DEFINE_integer("reps", 3, "Timed rounds per variant.")
flags.DEFINE_string("json_out", None, "Also write the JSON results here.")
FLAGS = flags.FLAGS

_DN = ("NHWC", "HWIO", "NHWC")


def xla_conv(x, w, stride):
    """XLA's convolution with torchvision's symmetric padding (k // 2)."""
    p = w.shape[0] // 2
    return lax.conv_general_dilated(x, w, (stride, stride), [(p, p)] * 2,
                                    dimension_numbers=_DN)


def im2col_conv(x, w, stride):
    """The same convolution as k^2 strided slices concatenated on channels and one matmul
    `[M, k*k*C_in] @ [k*k*C_in, C_out]` (its gradient: two matmuls and slice adjoints)."""
    k = w.shape[0]
    p = k // 2
    x = jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))
    oh, ow = (x.shape[1] - k) // stride + 1, (x.shape[2] - k) // stride + 1
    cols = [x[:, i:i + stride * (oh - 1) + 1:stride, j:j + stride * (ow - 1) + 1:stride]
            for i in range(k) for j in range(k)]
    patches = cols[0] if k == 1 else jnp.concatenate(cols, -1)
    return jnp.einsum("bhwk,ko->bhwo", patches, w.reshape(-1, w.shape[-1]))


def _shapes():
    """(name, batch, spatial size, C_in, C_out, kernel, stride) of the paper model."""
    b, p = FLAGS.images, FLAGS.pairs
    return [("layer1 3x3", b, 64, 64, 64, 3, 1), ("layer2 3x3 s2", b, 64, 64, 128, 3, 2),
            ("layer2 3x3", b, 32, 128, 128, 3, 1), ("layer2 1x1 s2", b, 64, 64, 128, 1, 2),
            ("layer3 3x3 s2", b, 32, 128, 256, 3, 2), ("layer3 3x3", b, 16, 256, 256, 3, 1),
            ("PFA conv1 3x3", p, 16, 256, 512, 3, 1), ("PFA conv2 3x3", p, 16, 512, 512, 3, 1),
            ("PFA 1x1", p, 16, 256, 512, 1, 1)]


def _median_time(fn, *args):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - start


def _matmul_gflops():
    a = jnp.ones((2048, 2048), jnp.float32)
    mm = jax.jit(lambda a: a @ a)
    jax.block_until_ready(mm(a))
    return 2 * 2048 ** 3 / np.median([_median_time(mm, a) for _ in range(5)]) / 1e9


def main(argv):
    del argv
    rng = np.random.default_rng(0)
    variants = {"xla f32": (xla_conv, jnp.float32), "im2col f32": (im2col_conv, jnp.float32),
                "xla bf16": (xla_conv, jnp.bfloat16)}
    results = dict(cpu=common.cpu_name(), matmul_gflops=_matmul_gflops(), rows=[])
    for name, b, h, cin, cout, k, stride in _shapes():
        x32 = rng.random((b, h, h, cin), np.float32)
        w32 = (0.01 * rng.standard_normal((k, k, cin, cout))).astype(np.float32)
        fns, times = {}, {}
        for variant, (conv, dtype) in variants.items():
            x, w = jnp.asarray(x32, dtype), jnp.asarray(w32, dtype)
            forward = jax.jit(lambda x, w, conv=conv, s=stride: conv(x, w, s))
            backward = jax.jit(jax.grad(
                lambda x, w, conv=conv, s=stride: jnp.sum(conv(x, w, s).astype(jnp.float32) ** 2),
                (0, 1)))
            fns[variant] = (forward, backward, x, w)
            for fn in (forward, backward):  # compile outside the timings
                jax.block_until_ready(fn(x, w))
            times[variant] = ([], [])
        for _ in range(FLAGS.reps):
            for variant, (forward, backward, x, w) in fns.items():
                times[variant][0].append(_median_time(forward, x, w))
                times[variant][1].append(_median_time(backward, x, w))
        reference = fns["xla f32"][0](*fns["xla f32"][2:])
        im2col = fns["im2col f32"][0](*fns["im2col f32"][2:])
        error = float(jnp.max(jnp.abs(im2col - reference)) / jnp.max(jnp.abs(reference)))
        out_hw = (h - 1) // stride + 1
        gflop = 2 * b * out_hw * out_hw * k * k * cin * cout / 1e9
        row = dict(layer=name, batch=b, size=h, c_in=cin, c_out=cout, kernel=k, stride=stride,
                   forward_gflop=gflop, im2col_max_rel_error=error)
        for variant, (fwd, both) in times.items():
            row[variant] = dict(forward_s=float(np.median(fwd)), forward_backward_s=float(
                np.median(both)))
        results["rows"].append(row)
        print(f"{name}: done", flush=True)
    common.emit(_table(results), results, FLAGS.json_out)


def _table(results):
    rate = results["matmul_gflops"]
    lines = [f"CPU: {results['cpu']}; 2048^3 matmul {rate:.0f} GFLOP/s (XLA, float32)",
             "seconds (GFLOP/s); fwd+bwd = forward + gradients w.r.t. input and kernel "
             "(3x the forward FLOPs)",
             f"{'layer':15} {'GFLOP':>6} " + " ".join(
                 f"{v + ' fwd':>18} {v + ' fwd+bwd':>20}" for v in ("xla f32", "im2col f32",
                                                                     "xla bf16"))]
    for r in results["rows"]:
        cells = []
        for v in ("xla f32", "im2col f32", "xla bf16"):
            f, fb = r[v]["forward_s"], r[v]["forward_backward_s"]
            cells.append(f"{f:>9.3f} ({r['forward_gflop'] / f:>5.0f}) "
                         f"{fb:>11.3f} ({3 * r['forward_gflop'] / fb:>5.0f})")
        lines.append(f"{r['layer']:15} {r['forward_gflop']:>6.1f} " + " ".join(cells)
                     + f"  im2col err {r['im2col_max_rel_error']:.0e}")
    return "\n".join(lines)


if __name__ == "__main__":
    common.run(main)
