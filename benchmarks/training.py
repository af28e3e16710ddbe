"""Training throughput: the jitted JAX train steps vs the PyTorch module, both stages.

    python benchmarks/training.py [--shapes=synthetic,paper --steps=8,2 --layers=auto,flax
                                   --json_out=FILE]

Shapes: "synthetic" is configs/synthetic.py (its model, 80x80 images, its
pretrain / e2e batches and optimisers); "paper" is configs/default.py
(full-width ResNet18 model, 360 bins, 256x256, 20 pairs for pretraining, 8 sets
of 7 end to end); "tiny" (32x32, tiny widths) is only a smoke test.

JAX steps are exactly `training.make_train_step(model, tx, stage, mesh)` with
`tx = training.make_optimizer(config.<stage>, ...)` (Adam), on random
uint8-valued float32 images and `geometry.random_rotations`, compiled once
(`lower(state, batch).compile()`; compile time excluded from the step time and
reported apart), once per layer set of --layers (`config.model.layers`: "auto",
resolved from the CPU devices to "cpu", the XLA:CPU kernels of `earnet_jax.cpu`;
"flax", plain Flax / lax), so that one run shows what the CPU layer set buys
beside the PyTorch baseline on the same machine and load. PyTorch pretraining:
`TorchEARNet` in train mode, `torch.optim.Adam` at the stage's peak learning
rate, the same Euler-bin cross-entropy (integer bins from
`geometry.matrix_to_euler` + `geometry.angle_to_bin` of the relative ground
truth, computed once),
zero_grad / backward / step, `torch.set_num_threads(cores)`. There is no torch
CARA: the PyTorch e2e step trains on a surrogate loss on the relative rotations
and confidences, `mean(conf * ||R_ij - R_ij^gt||_F^2)`, so it does less work than
the JAX e2e step (which runs CARA and the alignment loss, forward and backward).

Each (framework, layer set, stage, shapes) measurement runs in its own subprocess; every
timed quantity is the median over --steps calls after warm-up (2 train steps,
1 call of each split part). The matmul rate (a jitted 2048^3 float32 matmul,
median of 10) is measured in its own subprocess before and after the others;
the larger of the two JAX rates is the reference.

Main table columns:
  framework, stage, shapes   what ran; batch: pairs x 2 images (pretrain) or
                             sets x N images (e2e)
  layers                     the JAX model's layer set, requested -> resolved
  throughput                 pairs/s (pretrain) or sets/s (e2e) = batch / s/step
  s/step                     median seconds of one full train step (update included)
  GFLOP/step                 XLA cost analysis ("flops") of the JAX step, traced
                             with XLA's convolutions for direct_conv's custom
                             calls (which it counts as 0); PyTorch pretrain
                             rows reuse the JAX count of the first --layers set
                             (same network, loss and optimiser), PyTorch e2e
                             rows show "-"
  GFLOP/s, % mm              GFLOP/step / s/step, and its share of the measured
                             JAX matmul rate
  JAX/PT                     on JAX rows, per layer set: JAX throughput / PyTorch
                             throughput
  compile s, RSS MB          JAX compile time of the step; peak resident memory of
                             the worker process (framework included)
E2E split table (s/call): fwd = network forward in train mode without averaging
(PyTorch: under no_grad); fwd+bwd = value_and_grad of the e2e loss (PyTorch:
the surrogate's forward + backward); CARA = `averaging.cara` alone on the
network's outputs (jitted); bwd = fwd+bwd - fwd - CARA (backward of network,
CARA and loss; PyTorch: fwd+bwd - fwd); step = the full train step.

Prints the tables and a JSON document (also written to --json_out if given).
"""

import json
import math
import os
import statistics
import sys
import time

import common
import numpy as np
from absl import app, flags

FLAGS = flags.FLAGS
flags.DEFINE_list("shapes", ["synthetic", "paper"], "Shape presets: synthetic, paper (tiny: "
                  "smoke test).")
flags.DEFINE_list("steps", ["8", "2"], "Timed steps per shape preset (one value: all presets); "
                  "after 2 warm-up steps.")
flags.DEFINE_list("stages", ["pretrain", "e2e"], "Training stages to time.")
flags.DEFINE_list("layers", ["auto", "flax"], "Layer sets of the JAX steps (config.model.layers: "
                  "auto, flax, cpu), each timed beside the PyTorch module.")
flags.DEFINE_bool("torch", True, "Also time the PyTorch module.")
flags.DEFINE_integer("matmul_n", 2048, "Size of the square float32 matmul giving the machine's "
                     "rate.")
flags.DEFINE_string("json_out", None, "Also write the JSON results here.")
flags.DEFINE_string("profile_dir", None, "Also record one JAX train step per (stage, shapes) "
                    "with jax.profiler into DIR/<shapes>_<stage>_<layers> (open with "
                    "TensorBoard / "
                    "XProf).")
flags.DEFINE_enum("worker", None, ["jax", "torch", "matmul"], "Internal: run one measurement.")
flags.DEFINE_string("shape", "synthetic", "Internal: shape preset of a worker.")
flags.DEFINE_string("stage", "pretrain", "Internal: stage of a worker.")
flags.DEFINE_integer("worker_steps", 2, "Internal: timed steps of a worker.")
flags.DEFINE_string("layer_set", "auto", "Internal: layer set of a jax worker.")

WARMUP_STEPS = 2
MATMUL_REPEATS = 10


def _shape_info(shape):
    from earnet_jax.data import prepare

    config = common.training_config(shape)
    m = config.model
    return dict(image_size=list(prepare.image_hw(config.data.image_size)), widths=list(m.widths),
                pfa_width=m.pfa_width, rotation_hidden=m.rotation_hidden,
                confidence_hidden=list(m.confidence_hidden), num_bins=m.num_bins,
                pretrain_pairs=config.pretrain.batch_size, e2e_sets=config.e2e.batch_size,
                set_size=config.data.set_size,
                pretrain_lr=config.pretrain.learning_rate, e2e_lr=config.e2e.learning_rate)


def _flops(fn, *args):
    """"flops" of XLA's cost analysis of `fn(*args)`, traced with XLA's convolutions in
    place of `direct_conv`'s (a custom call counts 0 flops) and `winograd`'s (which
    multiply less: the model's FLOPs are the convolutions')."""
    from unittest import mock

    import jax

    from earnet_jax.cpu import direct_conv, winograd

    jax.clear_caches()  # trace again, and leave no trace of the swap behind
    with (mock.patch.object(direct_conv, "supports", lambda *args: False),
          mock.patch.object(winograd, "supports", lambda *args: False)):
        analysis = jax.jit(fn).lower(*args).cost_analysis()
    jax.clear_caches()
    if isinstance(analysis, dict):
        analysis = [analysis]
    return float(sum(a.get("flops", 0.0) for a in analysis or []))


def _compile(fn, *args):
    import jax

    start = time.perf_counter()
    jitted = fn if hasattr(fn, "lower") else jax.jit(fn)
    compiled = jitted.lower(*args).compile()
    return compiled, time.perf_counter() - start


def jax_worker(shape, stage, steps, layers):
    from functools import partial

    import jax

    from earnet_jax import training
    from earnet_jax.averaging import dense as averaging

    config = common.training_config(shape)
    net, step_fn, state, batch, variables = common.train_step_setup(shape, stage, layers)
    step, compile_s = _compile(step_fn, state, batch)
    result = dict(compile_s=compile_s, layers_resolved=net.layers)
    holder = [state, None]

    def train_step():
        holder[0], holder[1] = step(holder[0], batch)
        jax.block_until_ready(holder)

    result["step_times"] = common.call_times(train_step, WARMUP_STEPS, steps)
    if FLAGS.profile_dir:  # after the timings, so that tracing does not slow them
        trace_dir = os.path.join(FLAGS.profile_dir, f"{shape}_{stage}_{layers}")
        with jax.profiler.trace(trace_dir):
            train_step()
        result["profile"] = trace_dir
    result["loss"] = float(holder[1]["loss"])
    result["finite"] = bool(holder[1]["finite"])
    if stage == training.E2E:
        def forward(variables, images):
            return net.apply(variables, images, train=True, use_averaging=False,
                             mutable=["batch_stats"])

        loss_grad = jax.value_and_grad(partial(training.stage_loss, net, training.E2E),
                                       has_aux=True)
        rng = jax.random.PRNGKey(0)
        fwd, fwd_compile_s = _compile(forward, variables, batch["images"])
        fwd_bwd, fwd_bwd_compile_s = _compile(loss_grad, variables["params"],
                                              variables["batch_stats"], batch, rng)
        out, _ = fwd(variables, batch["images"])
        cara, cara_compile_s = _compile(
            partial(averaging.cara, num_iterations=config.model.num_iterations),
            out.relative_rotations, out.confidences)
        block = jax.block_until_ready
        result.update(
            split_compile_s=fwd_compile_s + fwd_bwd_compile_s + cara_compile_s,
            forward_times=common.call_times(
                lambda: block(fwd(variables, batch["images"])), 1, steps),
            forward_backward_times=common.call_times(lambda: block(fwd_bwd(
                variables["params"], variables["batch_stats"], batch, rng)), 1, steps),
            cara_times=common.call_times(
                lambda: block(cara(out.relative_rotations, out.confidences)), 1, max(steps, 5)))
        result.update(
            forward_flops=_flops(forward, variables, batch["images"]),
            forward_backward_flops=_flops(loss_grad, variables["params"],
                                          variables["batch_stats"], batch, rng),
            cara_flops=_flops(partial(averaging.cara, num_iterations=config.model.num_iterations),
                              out.relative_rotations, out.confidences))
    result["flops"] = _flops(step_fn, holder[0], batch)  # after the timings: it retraces
    return result


def torch_worker(shape, stage, steps):
    import torch
    import torch.nn.functional as F

    from earnet_jax import geometry, losses
    from earnet_jax.data import prepare
    from earnet_jax.models import earnet as model_lib
    from earnet_jax.torch import modules as torch_model

    torch.set_num_threads(os.cpu_count())
    torch.manual_seed(0)
    config = common.training_config(shape)
    h, w = prepare.image_hw(config.data.image_size)
    module = torch_model.build_torch_model(
        config.model, model_lib.pfa_input_channels(config.model, (h, w)))
    module.train()
    optimizer = torch.optim.Adam(module.parameters(), lr=config[stage].learning_rate)
    host = common.random_batch(config, stage)
    x = torch.from_numpy(host["images"]).permute(0, 1, 4, 2, 3).contiguous()
    relative_gt = losses.relative_targets(host["rotations"])  # [B, P, 3, 3], outside timing
    num_bins = config.model.num_bins
    if stage == "pretrain":
        labels = geometry.angle_to_bin(geometry.matrix_to_euler(relative_gt), num_bins)
        labels = torch.from_numpy(np.asarray(labels, np.int64).reshape(-1))
        num_pairs = labels.numel() // 3

        def loss_fn():  # mean over pairs of the sum over (yaw, pitch, roll): losses.py
            logits, _, _ = module(x)
            return F.cross_entropy(logits.reshape(-1, num_bins), labels,
                                   reduction="sum") / num_pairs
    else:
        gt = torch.from_numpy(np.array(relative_gt, np.float32))  # writable copy

        def loss_fn():  # surrogate: no torch CARA
            _, rel, conf = module(x)
            return (conf * (rel - gt).square().sum((-2, -1))).mean()

    last = [None]

    def train_step():
        optimizer.zero_grad(set_to_none=True)
        loss = loss_fn()
        loss.backward()
        optimizer.step()
        last[0] = loss

    result = dict(step_times=common.call_times(train_step, WARMUP_STEPS, steps),
                  torch_threads=torch.get_num_threads())
    result["loss"] = float(last[0].detach())
    result["finite"] = bool(math.isfinite(result["loss"]))
    if stage == "e2e":
        def forward():
            with torch.no_grad():
                module(x)

        def forward_backward():
            optimizer.zero_grad(set_to_none=True)
            loss_fn().backward()

        result.update(forward_times=common.call_times(forward, 1, steps),
                      forward_backward_times=common.call_times(forward_backward, 1, steps))
    return result


def matmul_worker():
    import jax
    import jax.numpy as jnp
    import torch

    n = FLAGS.matmul_n
    a, b = jax.random.normal(jax.random.PRNGKey(0), (2, n, n), jnp.float32)
    matmul = jax.jit(jnp.matmul)
    jax_s = statistics.median(common.call_times(lambda: matmul(a, b).block_until_ready(), 2,
                                     MATMUL_REPEATS))
    torch.set_num_threads(os.cpu_count())
    ta, tb = torch.from_numpy(np.asarray(a)), torch.from_numpy(np.asarray(b))
    torch_s = statistics.median(common.call_times(lambda: torch.mm(ta, tb), 2, MATMUL_REPEATS))
    flop = 2 * n**3
    return dict(jax_gflops=flop / jax_s / 1e9, torch_gflops=flop / torch_s / 1e9)


def _run_worker(kind, **flag_values):
    return common.run_worker(__file__, kind, [f"--{k}={v}" for k, v in flag_values.items()])


def _fmt(value, spec, width):
    return f"{'-':>{width}}" if value is None else f"{value:>{width}{spec}}"


def _table(results):
    mm = results["matmul"]
    lines = [f"Training throughput on {results['cpu']} ({results['cores']} cores, torch "
             f"threads = cores), 1-min load average {results['load_average_start']:.2f} at start, "
             f"{results['load_average_end']:.2f} at end; "
             f"median of the timed steps (compile and {WARMUP_STEPS} warm-up steps excluded); "
             f"{results['host_memory']}",
             f"Matmul {mm['n']}^3 float32: JAX {mm['jax_gflops_start']:.1f} / "
             f"{mm['jax_gflops_end']:.1f} GFLOP/s (before / after), reference "
             f"{mm['reference_gflops']:.1f}; PyTorch {mm['torch_gflops_start']:.1f} / "
             f"{mm['torch_gflops_end']:.1f}",
             f"{'framework':9} {'layers':10} {'stage':8} {'shapes':9} {'batch':>6} {'steps':>5} "
             f"{'throughput':>15} {'s/step':>8} {'GFLOP/step':>10} {'GFLOP/s':>8} {'% mm':>6} "
             f"{'JAX/PT':>7} {'compile s':>9} {'RSS MB':>7}"]
    for r in results["rows"]:
        unit = "pairs/s" if r["stage"] == "pretrain" else "sets/s"
        lines.append(
            f"{r['framework']:9} {common.layers_cell(r):10} {r['stage']:8} {r['shapes']:9} "
            f"{r['batch']:>6} "
            f"{r['steps']:>5} {r['throughput']:>7.2f} {unit:<7} {r['s_per_step']:>8.3f} "
            f"{_fmt(r['gflop_per_step'], '.1f', 10)} {_fmt(r['achieved_gflops'], '.1f', 8)} "
            f"{_fmt(r['percent_of_matmul'], '.1f', 6)} {_fmt(r.get('jax_over_torch'), '.2f', 7)} "
            f"{_fmt(r.get('compile_s'), '.1f', 9)} {r['peak_rss_mb']:>7.0f}")
    split = [r for r in results["rows"] if r["stage"] == "e2e"]
    if split:
        lines.append("E2E split, s/call (bwd = fwd+bwd - fwd - CARA; PyTorch: surrogate loss, "
                     "no CARA)")
        lines.append(f"{'framework':9} {'layers':10} {'shapes':9} {'fwd':>8} {'bwd':>8} "
                     f"{'CARA':>8} {'fwd+bwd':>8} {'step':>8} {'fwd GFLOP':>10} {'fwd JAX/PT':>10}")
        for r in split:
            lines.append(
                f"{r['framework']:9} {common.layers_cell(r):10} {r['shapes']:9} "
                f"{r['forward_s']:>8.3f} "
                f"{r['backward_s']:>8.3f} {_fmt(r.get('cara_s'), '.4f', 8)} "
                f"{r['forward_backward_s']:>8.3f} {r['s_per_step']:>8.3f} "
                f"{_fmt(r.get('forward_gflop'), '.1f', 10)} "
                f"{_fmt(r.get('forward_jax_over_torch'), '.2f', 10)}")
    lines += ["Notes:"] + [f"  {note}" for note in results["notes"]]
    return "\n".join(lines)


def _row(framework, layers, stage, shape, info, steps, worker):
    median = statistics.median
    n = 2 if stage == "pretrain" else info["set_size"]
    b = info["pretrain_pairs"] if stage == "pretrain" else info["e2e_sets"]
    s_step = median(worker["step_times"])
    row = dict(framework=framework, layers=layers, stage=stage, shapes=shape, batch=f"{b}x{n}",
               steps=steps,
               s_per_step=s_step, throughput=b / s_step,
               throughput_unit="pairs/s" if stage == "pretrain" else "sets/s",
               gflop_per_step=worker["flops"] / 1e9 if "flops" in worker else None, **worker)
    if stage == "e2e":
        row["forward_s"] = median(worker["forward_times"])
        row["forward_backward_s"] = median(worker["forward_backward_times"])
        if "cara_times" in worker:
            row["cara_s"] = median(worker["cara_times"])
            row["forward_gflop"] = worker["forward_flops"] / 1e9
        row["backward_s"] = row["forward_backward_s"] - row["forward_s"] - row.get("cara_s", 0.0)
    return row


def main(argv):
    del argv
    if FLAGS.worker:
        if FLAGS.worker == "jax":
            result = jax_worker(FLAGS.shape, FLAGS.stage, FLAGS.worker_steps, FLAGS.layer_set)
        elif FLAGS.worker == "torch":
            result = torch_worker(FLAGS.shape, FLAGS.stage, FLAGS.worker_steps)
        else:
            result = matmul_worker()
        print(json.dumps(dict(result, peak_rss_mb=common.peak_rss_mb())))
        return

    steps = [int(s) for s in FLAGS.steps]
    if len(steps) == 1:
        steps *= len(FLAGS.shapes)
    if len(steps) != len(FLAGS.shapes):
        raise app.UsageError("--steps needs one value, or one per --shapes entry")
    from earnet_jax.models import layers as layers_lib  # no backend started here

    unknown = set(FLAGS.layers) - set(layers_lib.LAYER_SETS)
    if unknown or not FLAGS.layers:
        raise app.UsageError(f"--layers: unknown {sorted(unknown)} or none; valid: "
                             f"{layers_lib.LAYER_SETS}")
    runs = [("jax", layers) for layers in FLAGS.layers] + ([("torch", None)] if FLAGS.torch
                                                           else [])
    wall_start = time.perf_counter()
    results = dict(cpu=common.cpu_name(), cores=os.cpu_count(),
                   host_memory=common.host_memory_setting(),
                   load_average_start=os.getloadavg()[0], warmup_steps=WARMUP_STEPS,
                   layers=list(FLAGS.layers),
                   shapes={shape: _shape_info(shape) for shape in FLAGS.shapes}, rows=[])
    mm_start = _run_worker("matmul", matmul_n=FLAGS.matmul_n)
    print("done matmul (before)", file=sys.stderr, flush=True)
    for shape, shape_steps in zip(FLAGS.shapes, steps, strict=True):
        info = results["shapes"][shape]
        for stage in FLAGS.stages:
            for framework, layers in runs:
                start = time.perf_counter()
                extra = {} if layers is None else dict(layer_set=layers)
                if FLAGS.profile_dir and framework == "jax":
                    extra["profile_dir"] = FLAGS.profile_dir
                worker = _run_worker(framework, shape=shape, stage=stage,
                                     worker_steps=shape_steps, **extra)
                worker["worker_wall_s"] = time.perf_counter() - start
                results["rows"].append(_row(framework, layers, stage, shape, info, shape_steps,
                                            worker))
                print(f"done {framework} {layers or ''} {stage} {shape} "
                      f"({worker['worker_wall_s']:.0f} s)", file=sys.stderr, flush=True)
    mm_end = _run_worker("matmul", matmul_n=FLAGS.matmul_n)
    reference = max(mm_start["jax_gflops"], mm_end["jax_gflops"])
    results["matmul"] = dict(
        n=FLAGS.matmul_n, dtype="float32", repeats=MATMUL_REPEATS,
        jax_gflops_start=mm_start["jax_gflops"], jax_gflops_end=mm_end["jax_gflops"],
        torch_gflops_start=mm_start["torch_gflops"], torch_gflops_end=mm_end["torch_gflops"],
        reference_gflops=reference)
    rows = results["rows"]
    jax_rows = [r for r in rows if r["framework"] == "jax"]
    for r in rows:
        if r["framework"] == "torch" and r["stage"] == "pretrain":
            jax_row = next((j for j in jax_rows if (j["stage"], j["shapes"], j["layers"])
                            == (r["stage"], r["shapes"], FLAGS.layers[0])), None)
            r["gflop_per_step"] = jax_row["gflop_per_step"] if jax_row else None
        gflop = r["gflop_per_step"]
        r["achieved_gflops"] = None if gflop is None else gflop / r["s_per_step"]
        r["percent_of_matmul"] = (None if gflop is None
                                  else 100 * r["achieved_gflops"] / reference)
    for r in rows:
        if r["framework"] != "torch":
            continue
        for jax_row in jax_rows:  # one ratio per layer set
            if (jax_row["stage"], jax_row["shapes"]) != (r["stage"], r["shapes"]):
                continue
            jax_row["jax_over_torch"] = jax_row["throughput"] / r["throughput"]
            if r["stage"] == "e2e":
                jax_row["forward_jax_over_torch"] = r["forward_s"] / jax_row["forward_s"]
    results["notes"] = [
        "PyTorch pretrain GFLOP = the XLA count of the JAX step with layer set "
        f"{FLAGS.layers[0]!r} (same network, loss, Adam).",
        "layers: the JAX model's layer set (config.model.layers, requested -> resolved); "
        "JAX/PT is per layer set.",
        "PyTorch e2e: no torch CARA; its step trains a surrogate loss "
        "mean(conf * ||R_ij - R_ij^gt||_F^2) on the relative rotations and confidences "
        "(less work than the JAX e2e step: no CARA forward/backward, no alignment loss), "
        "so e2e JAX/PT understates JAX; 'fwd JAX/PT' compares the network forward alone.",
        "JAX optimiser: training.make_optimizer(config.<stage>) (synthetic: cosine "
        "schedule); PyTorch: Adam at the stage's peak learning rate.",
    ]
    results["wall_s"] = time.perf_counter() - wall_start
    results["load_average_end"] = os.getloadavg()[0]
    common.emit(_table(results), results, FLAGS.json_out)


if __name__ == "__main__":
    common.run(main)
