"""Where the CPU training step loses to PyTorch: the model's convolutions one by one, as
XLA's convolution against the model's own (`convolution.conv_general_dilated`, with
`direct_conv` or `winograd` where they support the shape: the "path" column), the same
convolution written as im2col + one matmul, in bfloat16, and in PyTorch
(`torch.nn.functional.conv2d`, NCHW, `set_num_threads(cores)`), forward and forward +
backward (the gradient with respect to input and kernel), with the machine's 2048^3
matmul rate measured in the same run.

    python benchmarks/convolution.py [--shapes=paper --pairs=42 --images=56 --reps=3]

--shapes=paper is `configs/default.py` (ResNet18 at full width, 256x256, PFA 512),
--shapes=synthetic is `configs/synthetic.py` (quarter width, 80x80, PFA 128): the
encoder's convolutions on --images images and the PFA block's on --pairs image pairs
(the end-to-end batch: 8 sets of 7 give 56 images and 168 pairs; the paper preset's
default of 42 pairs is 2 sets). The variants of one shape are timed in turn,
--reps rounds, and each figure is a median, so load on a shared machine
falls on all of them alike. XLA flags (for example
`XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=individual_convolution`) apply
to the whole run: run the script once per setting to compare them; `common.run`
sets the CPU host settings of train.py (`earnet_jax.cpu.process.tune_cpu_host`)
first. "model f32" is the CPU layer set's convolution: the script loads
`direct_conv.library()` before tracing, as `models.layers` does.
"""

import os
import sys
import time

import common
import jax
import jax.numpy as jnp
import numpy as np
from absl import flags
from jax import lax

from earnet_jax.cpu import convolution, direct_conv

flags.DEFINE_enum("shapes", "paper", ["paper", "synthetic"], "Model whose convolutions run.")
flags.DEFINE_integer("pairs", None, "PFA batch, image pairs (default: paper 42, synthetic 168).")
flags.DEFINE_integer("images", 56, "Encoder batch: images (8 sets of 7).")
flags.DEFINE_integer("reps", 3, "Timed rounds per variant.")
flags.DEFINE_bool("torch", True, "Also time the PyTorch convolution.")
flags.DEFINE_string("json_out", None, "Also write the JSON results here.")
FLAGS = flags.FLAGS

_DN = ("NHWC", "HWIO", "NHWC")


def xla_conv(x, w, stride):
    """XLA's convolution with torchvision's symmetric padding (k // 2)."""
    p = w.shape[0] // 2
    return lax.conv_general_dilated(x, w, (stride, stride), [(p, p)] * 2,
                                    dimension_numbers=_DN)


def model_conv(x, w, stride):
    """The model's convolution, same padding."""
    p = w.shape[0] // 2
    return convolution.conv_general_dilated(x, w, (stride, stride), [(p, p)] * 2,
                                            dimension_numbers=convolution._NHWC)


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
    """(name, batch, spatial size, C_in, C_out, kernel, stride) of the chosen model."""
    b = FLAGS.images
    if FLAGS.shapes == "paper":
        p, size, (w1, w2, w3), pfa = FLAGS.pairs or 42, 256, (64, 128, 256), 512
    else:
        p, size, (w1, w2, w3), pfa = FLAGS.pairs or 168, 80, (16, 32, 64), 128
    s1, s2, s3 = size // 4, size // 8, size // 16  # layer1..3 feature sizes
    q = s3 * s3  # correlation channels
    return [("stem 7x7 s2", b, size, 3, w1, 7, 2), ("layer1 3x3", b, s1, w1, w1, 3, 1),
            ("layer2 3x3 s2", b, s1, w1, w2, 3, 2), ("layer2 3x3", b, s2, w2, w2, 3, 1),
            ("layer2 1x1 s2", b, s1, w1, w2, 1, 2), ("layer3 3x3 s2", b, s2, w2, w3, 3, 2),
            ("layer3 3x3", b, s3, w3, w3, 3, 1), ("PFA conv1 3x3", p, s3, q, pfa, 3, 1),
            ("PFA conv2 3x3", p, s3, pfa, pfa, 3, 1), ("PFA 1x1", p, s3, q, pfa, 1, 1)]


def _torch_times(x32, w32, stride):
    """Median forward and forward + backward seconds of the same convolution in PyTorch."""
    import torch

    x = torch.from_numpy(x32).permute(0, 3, 1, 2).contiguous().requires_grad_()
    w = torch.from_numpy(w32).permute(3, 2, 0, 1).contiguous().requires_grad_()
    pad = w32.shape[0] // 2

    def forward():
        with torch.no_grad():
            torch.nn.functional.conv2d(x, w, stride=stride, padding=pad)

    def backward():
        y = torch.nn.functional.conv2d(x, w, stride=stride, padding=pad)
        torch.autograd.grad((y * y).sum(), (x, w))

    forward(), backward()  # warm-up
    return ([_median_time(forward) for _ in range(FLAGS.reps)],
            [_median_time(backward) for _ in range(FLAGS.reps)])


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
    # Builds (or finds in its cache) and registers the native library: until then
    # `direct_conv.supports` is False and "model f32" would be XLA's convolution.
    if direct_conv.library() is None:
        print("direct convolution library unavailable: 'direct' shapes run XLA's",
              file=sys.stderr, flush=True)
    rng = np.random.default_rng(0)
    variants = {"xla f32": (xla_conv, jnp.float32), "model f32": (model_conv, jnp.float32),
                "im2col f32": (im2col_conv, jnp.float32),
                "xla bf16": (xla_conv, jnp.bfloat16)}
    if FLAGS.torch:
        import torch

        torch.set_num_threads(os.cpu_count())
    results = dict(cpu=common.cpu_name(), shapes=FLAGS.shapes, matmul_gflops=_matmul_gflops(),
                   rows=[])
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
        if FLAGS.torch:
            times["torch f32"] = _torch_times(x32, w32, stride)
        reference = fns["xla f32"][0](*fns["xla f32"][2:])
        im2col = fns["im2col f32"][0](*fns["im2col f32"][2:])
        error = float(jnp.max(jnp.abs(im2col - reference)) / jnp.max(jnp.abs(reference)))
        out_hw = (h - 1) // stride + 1
        gflop = 2 * b * out_hw * out_hw * k * k * cin * cout / 1e9
        row = dict(layer=name, batch=b, size=h, c_in=cin, c_out=cout, kernel=k, stride=stride,
                   forward_gflop=gflop, im2col_max_rel_error=error,
                   path=convolution.forward_path(x32.shape, w32.shape, np.float32,
                                                 (stride,) * 2, ((k // 2, k // 2),) * 2))
        for variant, (fwd, both) in times.items():
            row[variant] = dict(forward_s=float(np.median(fwd)), forward_backward_s=float(
                np.median(both)))
        results["rows"].append(row)
        print(f"{name}: done", flush=True)
    common.emit(_table(results), results, FLAGS.json_out)


def _table(results):
    rate = results["matmul_gflops"]
    variants = [v for v in ("xla f32", "model f32", "im2col f32", "xla bf16", "torch f32")
                if v in results["rows"][0]]
    lines = [f"CPU: {results['cpu']}; {results['shapes']} shapes; 2048^3 matmul {rate:.0f} "
             "GFLOP/s (XLA, float32)",
             "milliseconds (GFLOP/s); fwd+bwd = forward + gradients w.r.t. input and kernel "
             "(3x the forward FLOPs); JAX/PT = torch time / model f32 time; path: the model's "
             "forward (direct_conv, winograd or xla)",
             f"{'layer':15} {'path':>8} {'GFLOP':>6} " + " ".join(
                 f"{v + ' fwd':>16} {v + ' fwd+bwd':>18}" for v in variants)
             + ("  JAX/PT fwd, fwd+bwd" if "torch f32" in variants else "")]
    for r in results["rows"]:
        cells = []
        for v in variants:
            f, fb = r[v]["forward_s"], r[v]["forward_backward_s"]
            cells.append(f"{1e3 * f:>8.2f} ({r['forward_gflop'] / f:>5.0f}) "
                         f"{1e3 * fb:>9.2f} ({3 * r['forward_gflop'] / fb:>5.0f})")
        line = (f"{r['layer']:15} {r['path']:>8} "
                f"{r['forward_gflop']:>6.2f} " + " ".join(cells))
        if "torch f32" in variants:
            pt, ours = r["torch f32"], r["model f32"]
            line += (f"  {pt['forward_s'] / ours['forward_s']:5.2f}, "
                     f"{pt['forward_backward_s'] / ours['forward_backward_s']:5.2f}")
        lines.append(line + f"  im2col err {r['im2col_max_rel_error']:.0e}")
    return "\n".join(lines)


if __name__ == "__main__":
    common.run(main)
