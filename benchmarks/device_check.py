"""Accelerator check: inference and training throughput of the paper model on one device.

    python benchmarks/device_check.py [--json_out=benchmarks/device_check.json]

Measures on `jax.devices()[0]` (GPU, TPU or CPU; the default backend), each
measurement in its own subprocess so that its peak device memory is its own:

  inference  `EARNet.apply(variables, images, train=False, use_averaging=True)`
             jitted (network + CARA, uint8 images in, rotations out) on B sets of
             N = 7 images at 256x256, B = 1 and 30, in float32 and bfloat16:
             sets/s = B / median s per call.
  training   `training.make_train_step(model, tx, stage, mesh)` with
             `tx = training.make_optimizer(config.<stage>, ...)` (Adam) and
             `training.init_state`, `config` = configs/default.py (the
             paper's shapes; uint8 images in, with per-set colour-jitter factors
             the step applies, as train.py's batches): pretraining on 20 pairs
             of 256x256 images (pairs/s),
             end to end (CARA + alignment loss) on 8 sets of 7 (sets/s); float32,
             then bfloat16.
Each dtype of --dtypes (inference) and --train_dtypes (training), both float32 and
bfloat16 by default, gets its own row of the table.

Layer sets: the timed rows build the model with `layers="auto"`
(`models.layers`), resolved from the device, as train.py and the predictor do:
"flax" (plain Flax / lax) on a GPU or TPU, "cpu" (the XLA:CPU kernels) on a CPU.
First, a check runs the inference model (batch 1, float32, the same variables)
with each layer set of --layers (default "auto" and "flax") and records what each
resolved to, its time, and the largest difference of its outputs from the first
set's: on a GPU both resolve to "flax", so it compares two builds of one set (the
outputs should be identical) and shows that "auto" picks the plain Flax model
there; on a CPU it compares the CPU kernels with plain Flax (equal to rounding).

Model: `models.earnet.default_model_config()`, the full-width ResNet18 paper model
(widths 64/128/256, PFA 512, 360 bins, T = 3); random weights (speed does not
depend on them). bfloat16 is the model's own `dtype` option
(`model_config.dtype = "bfloat16"`: convolutions, dense layers and BatchNorm
compute in bfloat16, parameters and optimiser state stay float32 and are cast
inside, images are normalised in float32 and then cast; logits, rotations,
confidences, CARA and the losses are float32). float32 runs at XLA's default
matmul precision (on NVIDIA Ampere and later that allows TF32 tensor cores) unless
--matmul_precision says otherwise.

Steady state: each function is compiled once (`lower(...).compile()`, compile
time reported apart), run --warmup times untimed, then timed over --iters
calls (each ending in `block_until_ready`), stopping early after
--max_seconds; the figure is the median. Peak device memory is
`device.memory_stats()["peak_bytes_in_use"]` of the worker process (null where
the backend has no memory stats, e.g. CPU); XLA's compile-time memory analysis
(arguments, outputs, temporaries) is recorded too. A measurement whose worker
fails is recorded with its error and the rest go on; a measurement that would
not finish within --budget_s (default 420 s, judged by the slowest earlier one)
is skipped, and a worker still running at --hard_limit_s (470 s) is killed, so the
whole run stays under 8 minutes. Inputs are on the device before timing (no
host-to-device copies in the figures). The JSON is rewritten after every
measurement, so an interrupted run still leaves what it measured.

The paper's own inference figures on an NVIDIA GeForce RTX 2080 Ti (13.2 sets/s
at batch 1, 192.8 at batch 30; N = 7, 256x256) are in the JSON under
"paper_reference" and beside the inference rows: quoted, not measured.

Smoke test on CPU at tiny shapes:

    python benchmarks/device_check.py --image_size=32 --width_scale=0.25 --quick \
        --json_out=/tmp/device_check.json
"""

import json
import os
import pathlib
import signal
import statistics
import sys
import time

import common
import numpy as np
from absl import flags

FLAGS = flags.FLAGS
flags.DEFINE_integer("image_size", 256, "Square image size (paper: 256).")
flags.DEFINE_integer("num_images", 7, "Images per set N for inference and end to end (paper: 7).")
flags.DEFINE_float("width_scale", 1.0, "Scales every width of the model (encoder, PFA, heads); "
                   "1 = the paper model, 0.25 for CPU smoke tests.")
flags.DEFINE_list("batch_sizes", ["1", "30"], "Inference batch sizes, in sets.")
flags.DEFINE_list("dtypes", ["float32", "bfloat16"], "Inference compute dtypes.")
flags.DEFINE_list("train_dtypes", ["float32", "bfloat16"], "Training compute dtypes (all "
                  "float32 rows run before any bfloat16 one).")
flags.DEFINE_list("stages", ["pretrain", "e2e"], "Training stages (empty: no training).")
flags.DEFINE_list("layers", ["auto", "flax"], "Layer sets (config.model.layers) of the agreement "
                  "check run first (empty: no check); the timed rows use 'auto'.")
flags.DEFINE_integer("pretrain_pairs", 20, "Pretraining batch, in pairs (paper: 20).")
flags.DEFINE_integer("e2e_sets", 8, "End-to-end batch, in sets of N (paper: 8).")
flags.DEFINE_integer("warmup", 5, "Untimed calls after compiling.")
flags.DEFINE_integer("iters", 100, "Timed calls per measurement (at most).")
flags.DEFINE_float("max_seconds", 10.0, "Stop timing a measurement after this many seconds "
                   "(at least 2 timed calls).")
flags.DEFINE_bool("quick", False, "Smoke test: 1 warm-up call and 3 timed calls per "
                  "measurement (overrides --warmup / --iters).")
flags.DEFINE_float("budget_s", 420.0, "Skip a measurement that would end after this many "
                   "seconds of the whole run (estimated from the slowest earlier one).")
flags.DEFINE_float("hard_limit_s", 470.0, "Kill a worker still running at this many seconds "
                   "of the whole run (recorded as failed); 0 = never.")
flags.DEFINE_string("matmul_precision", "", "jax_default_matmul_precision for the workers "
                    "(e.g. 'highest' for true float32 on GPUs); empty: XLA's default.")
flags.DEFINE_string("json_out", str(pathlib.Path(__file__).with_name("device_check.json")),
                    "Where the JSON results go (empty: not written).")
flags.DEFINE_enum("worker", None, ["infer", "train", "layers"], "Internal: run one "
                  "measurement.")
flags.DEFINE_integer("batch", 1, "Internal: batch of an inference worker.")
flags.DEFINE_string("dtype", "float32", "Internal: compute dtype of a worker.")
flags.DEFINE_string("stage", "pretrain", "Internal: stage of a training worker.")
# The model's compute dtypes (`model_config.dtype`): each listed one gets its own rows.
DTYPES = ("float32", "bfloat16")
for _name in ("dtypes", "train_dtypes"):
    flags.register_validator(_name, lambda values: set(values) <= set(DTYPES),
                             f"--{_name}: each of {', '.join(DTYPES)}")

# Flags every worker gets from the main process.
_WORKER_FLAGS = ("image_size", "num_images", "width_scale", "pretrain_pairs", "e2e_sets",
                 "warmup", "iters", "max_seconds", "quick", "matmul_precision", "layers")
# Largest difference from the first layer set's outputs, relative to their largest value,
# for the layer sets to agree (two different sets differ by float32 rounding, through the
# whole network; two builds of one set should not differ at all).
AGREE_RTOL = 1e-3

PAPER_REFERENCE = dict(
    label="EAR-Net paper's own figures, quoted, NOT measured here",
    device="NVIDIA GeForce RTX 2080 Ti",
    num_images=7, image_size=256, model="full-width ResNet18 EAR-Net",
    inference_sets_per_s={"1": 13.2, "30": 192.8},
)
PAPER_WIDTHS = dict(widths=(64, 128, 256), pfa_width=512, rotation_hidden=512,
                    confidence_hidden=(512, 256))
BF16_NOTE = ("bfloat16 = the model's own dtype option (model_config.dtype='bfloat16'): convs, "
             "dense layers and BatchNorm compute in bfloat16; params (and Adam state) stay "
             "float32 and are cast inside; images normalised in float32 then cast; logits, "
             "rotations, confidences, CARA and losses in float32. Inputs and params are not "
             "cast by this script.")


def _counts():
    """(warm-up calls, timed calls) from the flags."""
    return (1, 3) if FLAGS.quick else (FLAGS.warmup, FLAGS.iters)


def _scaled(value):
    return max(1, int(round(value * FLAGS.width_scale)))


def _model_widths():
    """The paper's widths times --width_scale."""
    return dict(widths=tuple(_scaled(w) for w in PAPER_WIDTHS["widths"]),
                pfa_width=_scaled(PAPER_WIDTHS["pfa_width"]),
                rotation_hidden=_scaled(PAPER_WIDTHS["rotation_hidden"]),
                confidence_hidden=tuple(_scaled(w) for w in PAPER_WIDTHS["confidence_hidden"]))


def _setup_jax():
    import jax

    if FLAGS.matmul_precision:
        jax.config.update("jax_default_matmul_precision", FLAGS.matmul_precision)
    return jax


def _device_info(device, layers=None):
    import jax

    return dict(platform=device.platform, device_kind=device.device_kind, layers=layers,
                device=str(device), num_devices=jax.device_count(), jax_version=jax.__version__,
                jaxlib_version=_jaxlib_version(),
                matmul_precision=str(jax.config.jax_default_matmul_precision))


def _jaxlib_version():
    try:
        import jaxlib

        return jaxlib.__version__
    except (ImportError, AttributeError):
        return None


def _memory(device):
    """Device memory stats of this process: peak / limit bytes, or None where unavailable."""
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - backends without stats raise or return None
        stats = None
    stats = stats or {}
    return dict(peak_bytes_in_use=stats.get("peak_bytes_in_use"),
                bytes_limit=stats.get("bytes_limit"))


def _compiled_info(compiled, compile_s):
    """XLA cost analysis FLOPs and memory analysis of a compiled computation."""
    info = dict(compile_s=compile_s, flops=None, xla_memory=None)
    try:
        analysis = compiled.cost_analysis()
        if isinstance(analysis, dict):
            analysis = [analysis]
        info["flops"] = float(sum(a.get("flops", 0.0) for a in analysis or []))
    except Exception:  # noqa: BLE001 - not every backend implements it
        pass
    try:
        mem = compiled.memory_analysis()
        keys = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes",
                "temp_size_in_bytes", "generated_code_size_in_bytes")
        info["xla_memory"] = {k: getattr(mem, k) for k in keys if hasattr(mem, k)} or None
    except Exception:  # noqa: BLE001
        pass
    return info


def _compile(jitted, *args):
    start = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - start


def _mesh(device):
    """One-axis 'data' mesh over `device` alone (measure one chip even on a multi-chip host)."""
    from jax.sharding import Mesh

    from earnet_jax import sharding as sharding_lib

    return Mesh(np.asarray([device]), (sharding_lib.DATA_AXIS,))


def infer_worker(batch, dtype):
    jax = _setup_jax()

    from earnet_jax.models import earnet as model_lib

    device = jax.devices()[0]
    n, size = FLAGS.num_images, FLAGS.image_size
    cfg = model_lib.default_model_config()
    cfg.update(image_size=(size, size), dtype=dtype, layers="auto", **_model_widths())
    net = model_lib.build_model(cfg, [device])
    # rbg key: threefry initialisers compile slowly; the weights do not matter for speed.
    variables = model_lib.init_variables(net, jax.random.key(0, impl="rbg"), n, (size, size))
    variables = jax.device_put(jax.device_get(variables), device)
    images = np.random.default_rng(0).integers(0, 256, (batch, n, size, size, 3), np.uint8)
    images = jax.device_put(images, device)

    @jax.jit
    def predict(variables, images):
        out = net.apply(variables, images, train=False, use_averaging=True)
        return out.rotations, out.relative_rotations, out.confidences, out.ok

    compiled, compile_s = _compile(predict, variables, images)
    result = dict(_compiled_info(compiled, compile_s),
                  device_info=_device_info(device, net.layers), layers=f"auto -> {net.layers}")
    last = [None]

    def call():
        last[0] = jax.block_until_ready(compiled(variables, images))

    warmup, iters = _counts()
    result["times"] = common.call_times(call, warmup, iters, FLAGS.max_seconds)
    rotations, _, confidences, ok = (np.asarray(x, np.float32) for x in last[0])
    result.update(finite=bool(np.isfinite(rotations).all() and np.isfinite(confidences).all()),
                  ok_fraction=float(ok.mean()), memory=_memory(device))
    return result


def train_worker(stage, dtype):
    jax = _setup_jax()

    from earnet_jax import geometry, training
    from earnet_jax import sharding as sharding_lib
    from earnet_jax.data import augment
    from earnet_jax.models import earnet as model_lib

    device = jax.devices()[0]
    size = FLAGS.image_size
    config = common.load_config("default")
    config.model.update(dtype=dtype, image_size=(size, size), layers="auto", **_model_widths())
    config.data.update(image_size=(size, size), set_size=FLAGS.num_images)
    config.pretrain.batch_size = FLAGS.pretrain_pairs
    config.e2e.batch_size = FLAGS.e2e_sets
    net = model_lib.build_model(config.model, [device])  # the device the mesh holds
    n = 2 if stage == training.PRETRAIN else FLAGS.num_images
    b = config[stage].batch_size
    rng = np.random.default_rng(0)
    host = dict(images=rng.integers(0, 256, (b, n, size, size, 3), np.uint8),
                rotations=np.asarray(geometry.random_rotations(jax.random.PRNGKey(1), (b, n)),
                                     np.float32))
    if config.data.augment:  # as train.py's batches: the step applies the colour jitter
        host["jitter"] = np.stack([augment.draw_factors(rng) for _ in range(b)])
    variables = model_lib.init_variables(net, jax.random.key(0, impl="rbg"), n, (size, size))
    mesh = _mesh(device)
    batch = sharding_lib.global_batch(host, mesh)
    tx = training.make_optimizer(config[stage], config[stage].num_steps)
    state = sharding_lib.replicate(training.init_state(jax.device_get(variables), tx, 0), mesh)
    step, compile_s = _compile(training.make_train_step(net, tx, stage, mesh), state, batch)
    result = dict(_compiled_info(step, compile_s), device_info=_device_info(device, net.layers),
                  augment_in_step="jitter" in host, layers=f"auto -> {net.layers}")
    holder = [state, None]

    def call():  # the state is donated: always step from the latest one
        holder[0], holder[1] = step(holder[0], batch)
        jax.block_until_ready(holder)

    warmup, iters = _counts()
    result["times"] = common.call_times(call, warmup, iters, FLAGS.max_seconds)
    result.update(loss=float(holder[1]["loss"]), finite=bool(holder[1]["finite"]),
                  memory=_memory(device))
    return result


def layers_worker():
    """The inference model (batch 1, float32, one set of variables) built with each layer
    set of --layers: what each resolved to, its time, and its outputs' largest difference
    from the first set's, relative to their largest value."""
    jax = _setup_jax()

    from earnet_jax.models import earnet as model_lib

    device = jax.devices()[0]
    n, size = FLAGS.num_images, FLAGS.image_size
    images = np.random.default_rng(0).integers(0, 256, (1, n, size, size, 3), np.uint8)
    images = jax.device_put(images, device)
    warmup, iters = _counts()
    sets, outputs, variables = [], [], None
    for name in FLAGS.layers:
        cfg = model_lib.default_model_config()
        cfg.update(image_size=(size, size), dtype="float32", layers=name, **_model_widths())
        net = model_lib.build_model(cfg, [device])
        if variables is None:  # every set has the same variables under the same names
            variables = model_lib.init_variables(net, jax.random.key(0, impl="rbg"), n,
                                                 (size, size))
            variables = jax.device_put(jax.device_get(variables), device)

        @jax.jit
        def predict(variables, images, net=net):
            out = net.apply(variables, images, train=False, use_averaging=True)
            return out.relative_rotations, out.confidences, out.rotations

        compiled, compile_s = _compile(predict, variables, images)
        last = [None]

        def call(compiled=compiled, variables=variables, last=last):
            last[0] = jax.block_until_ready(compiled(variables, images))

        times = common.call_times(call, warmup, iters, FLAGS.max_seconds)
        outputs.append([np.asarray(x, np.float32) for x in last[0]])
        sets.append(dict(layers=name, resolved=net.layers, compile_s=compile_s,
                         s_per_iter=statistics.median(times), timed_iters=len(times)))
    names = ("relative_rotations", "confidences", "rotations")
    for entry, out in zip(sets, outputs, strict=True):
        entry["max_rel_difference"] = {
            k: float(np.max(np.abs(a - b)) / max(float(np.max(np.abs(b))), 1e-30))
            for k, a, b in zip(names, out, outputs[0], strict=True)}
    resolved = sorted({entry["resolved"] for entry in sets})
    worst = max(max(entry["max_rel_difference"].values()) for entry in sets)
    if len(resolved) == 1:
        note = (f"on {device.platform} every requested set resolves to {resolved[0]!r}: "
                "two builds of one layer set, expected identical")
    else:
        note = (f"on {device.platform} the sets resolve to {resolved}: different kernels, "
                "expected equal to float32 rounding")
    return dict(sets=sets, resolved=resolved, note=note, max_rel_difference=worst,
                agree=bool(worst <= AGREE_RTOL), rtol=AGREE_RTOL,
                device_info=_device_info(device), memory=_memory(device))


def _measurements():
    """(kind, worker flags, row fields) in run order: the layer-set check, inference, then
    training in float32, then training in bfloat16."""
    out = []
    if FLAGS.layers:
        out.append(("layers", {}, dict(kind="layers check", dtype="float32", batch=1,
                                       images_per_item=FLAGS.num_images, unit="sets/s")))
    for dtype in FLAGS.dtypes:
        for batch in (int(b) for b in FLAGS.batch_sizes):
            out.append(("infer", dict(batch=batch, dtype=dtype),
                        dict(kind="inference", dtype=dtype, batch=batch,
                             images_per_item=FLAGS.num_images, unit="sets/s")))
    for dtype in FLAGS.train_dtypes:
        for stage in FLAGS.stages:
            pretrain = stage == "pretrain"
            batch = FLAGS.pretrain_pairs if pretrain else FLAGS.e2e_sets
            out.append(("train", dict(stage=stage, dtype=dtype),
                        dict(kind=f"train {stage}", dtype=dtype, batch=batch,
                             images_per_item=2 if pretrain else FLAGS.num_images,
                             unit="pairs/s" if pretrain else "sets/s")))
    return out


def _row(fields, worker, paper_shapes):
    times = worker.pop("times")
    worker.pop("device_info", None)
    s = statistics.median(times)
    row = dict(fields, status="ok", timed_iters=len(times), s_per_iter=s,
               s_per_iter_min=min(times), s_per_iter_mean=statistics.fmean(times),
               throughput=fields["batch"] / s,
               images_per_s=fields["batch"] * fields["images_per_item"] / s, **worker)
    row["tflops_per_s"] = None if not row.get("flops") else row["flops"] / s / 1e12
    ref = PAPER_REFERENCE["inference_sets_per_s"].get(str(fields["batch"]))
    if fields["kind"] == "inference" and ref is not None:
        row["paper_2080ti_sets_per_s"] = ref
        row["measured_over_paper_2080ti"] = row["throughput"] / ref if paper_shapes else None
    return row


def _fmt(value, spec, width):
    return f"{'-':>{width}}" if value is None else f"{value:>{width}{spec}}"


def _table(results):
    dev = results.get("device") or {}
    lines = [f"Device check on {dev.get('device_kind', '?')} ({dev.get('platform', '?')}), "
             f"jax {results['jax_version']}, {results['image_size']}x{results['image_size']}, "
             f"N={results['num_images']}, widths {results['model']['widths']}"
             f"{'' if results['paper_shapes'] else ' (NOT the paper shapes)'}; "
             f"median s/iter, compile and warm-up excluded",
             f"{'measurement':15} {'dtype':8} {'batch':>5} {'iters':>5} {'s/iter':>9} "
             f"{'throughput':>17} {'images/s':>9} {'TFLOP/s':>8} {'compile s':>9} "
             f"{'peak MiB':>9} {'XLA MiB':>8} {'2080Ti*':>8} {'x2080Ti':>7}"]
    for r in results["rows"]:
        if r["status"] != "ok":
            lines.append(f"{r['kind']:15} {r['dtype']:8} {r['batch']:>5} {r['status']}: "
                         f"{r.get('error', '')[-200:]}")
            continue
        if r["kind"] == "layers check":
            continue  # its own lines below
        peak = r["memory"]["peak_bytes_in_use"]
        xla = r.get("xla_memory") or {}
        xla_bytes = (None if "temp_size_in_bytes" not in xla else
                     xla.get("argument_size_in_bytes", 0) + xla.get("output_size_in_bytes", 0)
                     - xla.get("alias_size_in_bytes", 0) + xla["temp_size_in_bytes"])
        lines.append(
            f"{r['kind']:15} {r['dtype']:8} {r['batch']:>5} {r['timed_iters']:>5} "
            f"{r['s_per_iter']:>9.4f} {r['throughput']:>9.2f} {r['unit']:<7} "
            f"{r['images_per_s']:>9.1f} {_fmt(r['tflops_per_s'], '.2f', 8)} "
            f"{r['compile_s']:>9.1f} {_fmt(None if peak is None else peak / 2**20, '.0f', 9)} "
            f"{_fmt(None if xla_bytes is None else xla_bytes / 2**20, '.1f', 8)} "
            f"{_fmt(r.get('paper_2080ti_sets_per_s'), '.1f', 8)} "
            f"{_fmt(r.get('measured_over_paper_2080ti'), '.2f', 7)}")
    lines += _layers_lines(results["rows"])
    ref = results["paper_reference"]
    lines.append(f"* {ref['label']}: {ref['device']}, inference N={ref['num_images']} at "
                 f"{ref['image_size']}x{ref['image_size']}: "
                 + ", ".join(f"{v} sets/s at batch {k}"
                             for k, v in ref["inference_sets_per_s"].items())
                 + (". x2080Ti = measured / paper." if results["paper_shapes"] else
                    ". x2080Ti not computed: these are not the paper's shapes."))
    lines.append("peak MiB: device.memory_stats() peak_bytes_in_use of the worker (- where the "
                 "backend has none); XLA MiB: compiled arguments + outputs - aliased + temps. "
                 "Pretraining throughput is in pairs (a pair is its set, N = 2).")
    lines.append(f"bf16: {results['bf16']}")
    lines.append(f"Wall time {results['wall_s']:.0f} s (budget {results['budget_s']:.0f} s).")
    return "\n".join(lines)


def _layers_lines(rows):
    """The layer-set check's lines of the table."""
    out = []
    for r in rows:
        if r["kind"] != "layers check" or r["status"] != "ok":
            continue
        first = r["sets"][0]["layers"]
        out.append(f"Layer sets, inference batch 1 float32: {r['note']}; agree (max rel "
                   f"difference from {first!r} <= {r['rtol']:g}): {r['agree']}")
        for entry in r["sets"]:
            diff = ", ".join(f"{k} {v:.1e}" for k, v in entry["max_rel_difference"].items())
            out.append(f"  {entry['layers']:>5} -> {entry['resolved']:5} "
                       f"{entry['s_per_iter']:>9.4f} s/iter ({entry['timed_iters']} iters), "
                       f"compile {entry['compile_s']:.1f} s; rel difference: {diff}")
    return out


class _HardLimit(Exception):
    pass


def _alarm(signum, frame):
    del signum, frame
    raise _HardLimit()


def _summary(rows):
    """Throughput (and peak device bytes) by measurement, for quick reading of the JSON."""
    out = dict(inference_sets_per_s={}, train_pretrain_pairs_per_s={}, train_e2e_sets_per_s={},
               peak_bytes_in_use={})
    for r in rows:
        if r["kind"] == "layers check":
            if r["status"] == "ok":
                out["layers_agree"] = r["agree"]
                out["layers_resolved"] = {e["layers"]: e["resolved"] for e in r["sets"]}
            continue
        if r["status"] != "ok":
            continue
        name = ("inference_sets_per_s" if r["kind"] == "inference"
                else f"{r['kind'].replace(' ', '_')}_{r['unit'].split('/')[0]}_per_s")
        out[name].setdefault(r["dtype"], {})[str(r["batch"])] = r["throughput"]
        out["peak_bytes_in_use"][f"{r['kind']} {r['dtype']} batch {r['batch']}"] = (
            r["memory"]["peak_bytes_in_use"])
    return out


def _write(results):
    if FLAGS.json_out:
        with open(FLAGS.json_out, "w") as f:
            json.dump(results, f, indent=2)


def main(argv):
    del argv
    if FLAGS.worker:
        if FLAGS.worker == "infer":
            result = infer_worker(FLAGS.batch, FLAGS.dtype)
        elif FLAGS.worker == "layers":
            result = layers_worker()
        else:
            result = train_worker(FLAGS.stage, FLAGS.dtype)
        print(json.dumps(dict(result, peak_rss_mb=common.peak_rss_mb())))
        return

    # The main process must not touch the device (a GPU process preallocates most of its
    # memory): only the workers do. Importing jax does not start a backend.
    import jax

    wall_start = time.perf_counter()
    widths = _model_widths()
    paper_shapes = FLAGS.image_size == 256 and FLAGS.num_images == 7 and widths == PAPER_WIDTHS
    warmup, iters = _counts()
    results = dict(
        jax_version=jax.__version__, device=None, image_size=FLAGS.image_size,
        num_images=FLAGS.num_images, paper_shapes=paper_shapes,
        model=dict(encoder="resnet18", num_bins=360, num_iterations=3,
                   width_scale=FLAGS.width_scale,
                   **{k: list(v) if isinstance(v, tuple) else v for k, v in widths.items()}),
        training=dict(pretrain_pairs=FLAGS.pretrain_pairs, e2e_sets=FLAGS.e2e_sets,
                      config="configs/default.py (Adam, constant lr)"),
        timing=dict(warmup=warmup, iters=iters, max_seconds=FLAGS.max_seconds,
                    statistic="median seconds per call, each call ending in block_until_ready; "
                              "compile (reported apart) and warm-up excluded"),
        memory=("peak_bytes_in_use: device.memory_stats() of the measurement's own worker "
                "process (null where the backend has none); xla_memory: compile-time "
                "memory analysis of the compiled function"),
        bf16=BF16_NOTE, paper_reference=PAPER_REFERENCE, budget_s=FLAGS.budget_s,
        host=dict(cores=os.cpu_count(), python=sys.version.split()[0]), rows=[])
    worker_argv = [FLAGS[name].serialize() for name in _WORKER_FLAGS]
    slowest = {}
    if FLAGS.hard_limit_s > 0:
        signal.signal(signal.SIGALRM, _alarm)
    for kind, worker_flags, fields in _measurements():
        elapsed = time.perf_counter() - wall_start
        estimate = slowest.get(kind, max(slowest.values(), default=0.0))
        past_hard_limit = 0 < FLAGS.hard_limit_s <= elapsed + 1
        if past_hard_limit or elapsed + estimate > FLAGS.budget_s:
            results["rows"].append(dict(fields, status="skipped", error=(
                f"budget: {elapsed:.0f} s elapsed + ~{estimate:.0f} s > {FLAGS.budget_s:.0f} s"
                f" or past the hard limit {FLAGS.hard_limit_s:.0f} s")))
            print(f"skipped {fields['kind']} {fields['dtype']} batch {fields['batch']}",
                  file=sys.stderr, flush=True)
            continue
        start = time.perf_counter()
        if FLAGS.hard_limit_s > 0:  # subprocess.run kills the worker when the alarm raises
            signal.alarm(max(1, int(FLAGS.hard_limit_s - elapsed)))
        try:
            worker = common.run_worker(__file__, kind, worker_argv + [
                f"--{k}={v}" for k, v in worker_flags.items()])
            if kind == "layers":
                worker.pop("device_info", None)
                row = dict(fields, status="ok", **worker)
            else:
                results["device"] = results["device"] or worker.get("device_info")
                row = _row(fields, worker, paper_shapes)
        except (RuntimeError, ValueError, KeyError) as e:  # failed worker or bad output
            row = dict(fields, status="failed", error=str(e)[-3000:])
        except _HardLimit:
            row = dict(fields, status="failed", error=(
                f"killed at the hard limit ({FLAGS.hard_limit_s:.0f} s of the run)"))
        finally:
            signal.alarm(0)
        row["worker_wall_s"] = time.perf_counter() - start
        slowest[kind] = max(slowest.get(kind, 0.0), row["worker_wall_s"])
        results["rows"].append(row)
        results["wall_s"] = time.perf_counter() - wall_start
        results["summary"] = _summary(results["rows"])
        _write(results)
        print(f"done {fields['kind']} {fields['dtype']} batch {fields['batch']}: {row['status']} "
              f"({row['worker_wall_s']:.0f} s)", file=sys.stderr, flush=True)
    results["wall_s"] = time.perf_counter() - wall_start
    results["summary"] = _summary(results["rows"])
    common.emit(_table(results), results, FLAGS.json_out or None)


if __name__ == "__main__":
    common.run(main)
