"""What each CPU-speed layer gives the whole JAX train step: the step compiled with the
model as it is, and with each layer swapped back for the Flax / lax version it replaced
(and with all of them swapped back), in one process, the variants' steps interleaved.

    python benchmarks/step_ablation.py [--shape=paper --stage=pretrain --rounds=5 --json_out=F]

Variants: "model" (as it is); "flax max_pool" (`nn.max_pool` for `pooling.max_pool`);
"flax BatchNorm" (`nn.BatchNorm` for `batch_norm.BatchNorm`); "no materialize"
(identity for `materialize`); "lax strided conv" (`lax.conv_general_dilated` for
`convolution.conv_general_dilated`, the stem included); "XLA small convs" (XLA's
convolutions for `direct_conv`'s); "XLA 3x3 convs" (XLA's convolutions for
`winograd`'s); "all Flax / lax" (all six); "materialize all
sizes" (`materialize` also below its `MIN_ELEMENTS`); "BatchNorm column sums" (the
statistics as plain column sums of `[R, C]`, not `batch_norm._channel_sum`'s rows). Each is
`training.make_train_step` of the shape preset (benchmarks/common.py), traced with
the swap in place. Every round times one step of each variant, in a new random order;
the table
gives the median and the minimum over rounds, and each variant's first loss (equal
to rounding: the swaps change no value).
"""

import contextlib

import common
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from earnet_jax.cpu import barrier as materialize_lib
from earnet_jax.cpu import batch_norm, convolution, direct_conv, pooling, winograd
from earnet_jax.models import earnet as model_lib

flags.DEFINE_enum("shape", "paper", ["paper", "synthetic", "tiny"], "Shape preset.")
flags.DEFINE_enum("stage", "pretrain", ["pretrain", "e2e"], "Training stage.")
flags.DEFINE_list("variants", None, "Variants to time (default: all); 'model' is always timed.")
flags.DEFINE_integer("rounds", 5, "Timed rounds (one step of each variant per round).")
flags.DEFINE_string("json_out", None, "Also write the JSON results here.")
FLAGS = flags.FLAGS


def _flax_max_pool(x, window, strides, padding):
    return nn.max_pool(x, window, strides=strides, padding=padding)


# variant -> [(module, attribute, replacement)]
_SWAPS = {
    "flax max_pool": [(pooling, "max_pool", _flax_max_pool)],
    "flax BatchNorm": [(batch_norm, "BatchNorm", nn.BatchNorm)],
    "no materialize": [(model_lib, "materialize", lambda x: x)],
    "lax strided conv": [(convolution, "conv_general_dilated", jax.lax.conv_general_dilated)],
    "XLA small convs": [(direct_conv, "supports", lambda *args: False)],
    "XLA 3x3 convs": [(winograd, "supports", lambda *args: False)],
}
_SWAPS["all Flax / lax"] = [swap for swaps in _SWAPS.values() for swap in swaps]
# Not a Flax version: `materialize` on every activation, small ones included.
_SWAPS["materialize all sizes"] = [(materialize_lib, "MIN_ELEMENTS", 0)]
_SWAPS["BatchNorm column sums"] = [
    (batch_norm, "_channel_sum", lambda x: jnp.sum(x.reshape(-1, x.shape[-1]), axis=0))]
VARIANTS = ["model", *_SWAPS]


@contextlib.contextmanager
def _swapped(variant):
    saved = [(module, name, getattr(module, name)) for module, name, _ in _SWAPS.get(variant, [])]
    try:
        for module, name, replacement in _SWAPS.get(variant, []):
            setattr(module, name, replacement)
        yield
    finally:
        for module, name, original in saved:
            setattr(module, name, original)


def main(argv):
    del argv
    unknown = set(FLAGS.variants or []) - set(VARIANTS)
    if unknown:
        raise app.UsageError(f"unknown variants {sorted(unknown)}; valid: {VARIANTS}")
    variants = ["model", *[v for v in VARIANTS[1:] if v in (FLAGS.variants or VARIANTS)]]
    steps = {}
    for variant in variants:
        with _swapped(variant):  # the swaps act while the step is traced
            _, step_fn, state, batch, _ = common.train_step_setup(FLAGS.shape, FLAGS.stage)
            step = step_fn.lower(state, batch).compile()
        state, metrics = step(state, batch)  # warm-up
        steps[variant] = dict(step=step, state=state, batch=batch, loss=float(metrics["loss"]),
                              times=[])
        print(f"compiled {variant}", flush=True)
    order = np.random.default_rng(0)
    for round_index in range(FLAGS.rounds):
        # A new order each round: the step timed first in a round ran 1.13x slower.
        for variant in order.permutation(variants):
            entry = steps[variant]
            def call(entry=entry):  # the state is donated: always step from the latest one
                entry["state"], _ = entry["step"](entry["state"], entry["batch"])
                jax.block_until_ready(entry["state"])
            # One more untimed step each in the first round: later steps reuse buffers.
            entry["times"] += common.call_times(call, int(round_index == 0), 1)
    results = dict(cpu=common.cpu_name(), host_memory=common.host_memory_setting(),
                   shape=FLAGS.shape, stage=FLAGS.stage,
                   rounds=FLAGS.rounds, rows=[
                       dict(variant=v, median_s=float(np.median(e["times"])),
                            min_s=float(np.min(e["times"])), first_loss=e["loss"],
                            times=e["times"]) for v, e in steps.items()])
    common.emit(_table(results), results, FLAGS.json_out)


def _table(results):
    base = results["rows"][0]["median_s"]
    lines = [f"CPU: {results['cpu']}; {results['stage']} step, {results['shape']} shapes, "
             f"{results['rounds']} interleaved rounds; {results['host_memory']}",
             f"{'variant':22} {'median s':>9} {'min s':>7} {'vs model':>9} {'first loss':>11}"]
    for r in results["rows"]:
        lines.append(f"{r['variant']:22} {r['median_s']:>9.3f} {r['min_s']:>7.3f} "
                     f"{r['median_s'] / base:>8.2f}x {r['first_loss']:>11.5f}")
    return "\n".join(lines)


if __name__ == "__main__":
    common.run(main)
