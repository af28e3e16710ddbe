"""What each layer of the CPU layer set gives the whole JAX train step: the step compiled
with `layers="cpu"` as it is, and with each layer swapped back for the flax set's
(and with all of them swapped back), in one process, the variants' steps interleaved.

    python benchmarks/step_ablation.py [--shape=paper --stage=pretrain --rounds=5 --json_out=F]

Why: `benchmarks/training.py --layers=cpu,flax` gives the whole difference between
the two layer sets; this splits it by layer, to show which kernels of
`earnet_jax.cpu` pay for themselves.

Variants, each a `models.layers.LayerSet`: "model" (the CPU set,
`layers._cpu_layer_set()`); "flax max_pool", "flax BatchNorm", "no barrier",
"lax strided conv" (the stem included) and "flax depthwise" (the CPU set with that
one field taken from `layers.FLAX`: `max_pool`, `batch_norm`, `barrier`,
`conv_general_dilated`, `depthwise_conv`; only the EfficientNet-Lite0 encoder has
depthwise convolutions, so with ResNet18 "flax depthwise" is the model); "all Flax /
lax" (`layers.FLAX` itself). The CPU set's functions are captured when it is made,
so these swap the set: `layers._cpu_layer_set`, which `layers.layer_set("cpu")`
looks up when the model is traced, returns the variant while the step is built and
compiled. Variants inside the CPU set's kernels patch the module globals those read
at trace time: "XLA small convs" (`direct_conv.supports` -> False: XLA's
convolutions for `direct_conv`'s), "XLA 3x3 convs" (`winograd.supports` -> False),
"barrier all sizes" (`barrier.MIN_ELEMENTS` = 0: the barrier on small activations
too) and "BatchNorm column sums" (the statistics as plain column sums of `[R, C]`,
not `batch_norm._channel_sum`'s rows). Each is `training.make_train_step` of the
shape preset (benchmarks/common.py) with `config.model.layers = "cpu"`. Every round
times one step of each variant, in a new random order; the table gives the median
and the minimum over rounds, each variant's first loss (equal to rounding: the swaps
change no value), and whether its lowered step is the model's (a swap that changed
nothing at these shapes, such as "flax depthwise" with ResNet18, or a barrier below
`MIN_ELEMENTS` in the tiny preset).
"""

import contextlib
import dataclasses
import hashlib

import common
import jax
import jax.numpy as jnp
import numpy as np
from absl import app, flags

from earnet_jax.cpu import barrier, batch_norm, direct_conv, winograd
from earnet_jax.models import layers

flags.DEFINE_enum("shape", "paper", ["paper", "synthetic", "tiny"], "Shape preset.")
flags.DEFINE_enum("stage", "pretrain", ["pretrain", "e2e"], "Training stage.")
flags.DEFINE_list("variants", None, "Variants to time (default: all); 'model' is always timed.")
flags.DEFINE_integer("rounds", 5, "Timed rounds (one step of each variant per round).")
flags.DEFINE_string("json_out", None, "Also write the JSON results here.")
FLAGS = flags.FLAGS

# variant -> the LayerSet field taken from layers.FLAX into the CPU set.
_FLAX_FIELDS = {
    "flax max_pool": "max_pool",
    "flax BatchNorm": "batch_norm",
    "no barrier": "barrier",
    "lax strided conv": "conv_general_dilated",
    "flax depthwise": "depthwise_conv",
}
# variant -> [(module, attribute, replacement)]: globals the CPU kernels read when traced.
_PATCHES = {
    "XLA small convs": [(direct_conv, "supports", lambda *args: False)],
    "XLA 3x3 convs": [(winograd, "supports", lambda *args: False)],
    # Not a Flax version: the barrier on every activation, small ones included.
    "barrier all sizes": [(barrier, "MIN_ELEMENTS", 0)],
    "BatchNorm column sums": [
        (batch_norm, "_channel_sum", lambda x: jnp.sum(x.reshape(-1, x.shape[-1]), axis=0))],
}
VARIANTS = ["model", *_FLAX_FIELDS, "all Flax / lax", *_PATCHES]


def _layer_set(variant):
    """The LayerSet the model is traced with under `variant`."""
    cpu = layers._cpu_layer_set()
    if variant == "all Flax / lax":
        return layers.FLAX
    if variant in _FLAX_FIELDS:
        field = _FLAX_FIELDS[variant]
        return dataclasses.replace(cpu, **{field: getattr(layers.FLAX, field)})
    return cpu


@contextlib.contextmanager
def _swapped(variant):
    """`layers.layer_set("cpu")` gives `variant`'s set, and its patches are in place."""
    variant_set = _layer_set(variant)  # made before the swap: the cached CPU set
    patches = [(layers, "_cpu_layer_set", lambda: variant_set), *_PATCHES.get(variant, [])]
    saved = [(module, name, getattr(module, name)) for module, name, _ in patches]
    try:
        for module, name, replacement in patches:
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
        jax.clear_caches()  # no trace of another variant is reused
        with _swapped(variant):  # the swaps act while the step is traced
            net, step_fn, state, batch, _ = common.train_step_setup(FLAGS.shape, FLAGS.stage,
                                                                    layers="cpu")
            assert net.layers == "cpu", net.layers
            lowered = step_fn.lower(state, batch)
            step = lowered.compile()
        state, metrics = step(state, batch)  # warm-up
        steps[variant] = dict(step=step, state=state, batch=batch, loss=float(metrics["loss"]),
                              hlo=hashlib.sha256(lowered.as_text().encode()).hexdigest(),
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
                            same_program_as_model=e["hlo"] == steps["model"]["hlo"],
                            times=e["times"]) for v, e in steps.items()])
    common.emit(_table(results), results, FLAGS.json_out)


def _table(results):
    base = results["rows"][0]["median_s"]
    lines = [f"CPU: {results['cpu']}; {results['stage']} step, {results['shape']} shapes, "
             f"{results['rounds']} interleaved rounds; {results['host_memory']}",
             "same program: the variant's lowered step equals the model's (the swap changed "
             "nothing at these shapes)",
             f"{'variant':22} {'median s':>9} {'min s':>7} {'vs model':>9} {'first loss':>11} "
             f"{'same program':>12}"]
    for r in results["rows"]:
        lines.append(f"{r['variant']:22} {r['median_s']:>9.3f} {r['min_s']:>7.3f} "
                     f"{r['median_s'] / base:>8.2f}x {r['first_loss']:>11.5f} "
                     f"{'-' if r['variant'] == 'model' else str(r['same_program_as_model']):>12}")
    return "\n".join(lines)


if __name__ == "__main__":
    common.run(main)
