"""Inference speed and memory: jitted JAX EAR-Net vs the PyTorch module (paper Table 2).

    python benchmarks/inference.py [--image_size=128 --batch_sizes=1 --scene_images=500]
                                   [--layers=auto,flax]

Part 1, image sets of N images: image sets/s for each batch size and, for the
JAX model, each layer set of --layers (`config.model.layers`: "auto", resolved
from the CPU device to "cpu", the XLA:CPU kernels of `earnet_jax.cpu`; "flax",
plain Flax / lax), so that one run shows what the CPU layer set buys beside the
PyTorch baseline on the same machine and load; the table's JAX/PT columns are
per layer set (JAX sets/s over PyTorch's, and the model part alone). Each
measurement is split into
model (encoder + PFA + decoder), averaging (CARA) and total (uint8 in,
Prediction out), plus the encoder / pair-head split of the model time. The
PyTorch module stops at relative rotations, so its averaging time is the JAX
CARA's and its total is model + that. Each (framework, batch size) runs in
its own subprocess (so does each layer set) so that its peak resident memory (`resource.ru_maxrss`,
whole process, includes the framework itself) is its own. PyTorch runs in
eval mode under `torch.inference_mode()` with `torch.set_num_threads(cores)`;
XLA's CPU backend also uses every core. Random weights (speed does not
depend on them).

Part 2, large scene: `predict_scene` on K synthetic images with a banded
view graph (each image linked to the next 10) topped up with random edges
to 10 K edges, for K = scene_images / 2 and scene_images and each layer set
of --scene_layers, each in a subprocess: wall time (compile included), its
sparse CARA part, peak RSS.

Prints a table and a JSON document (also written to --json_out if given).
"""

import json
import os
import statistics
import sys
import time

import common
import numpy as np
from absl import app, flags

FLAGS = flags.FLAGS
flags.DEFINE_integer("num_images", 7, "Images per set (N).")
flags.DEFINE_integer("image_size", 256, "Square image size, multiple of 16.")
flags.DEFINE_list("batch_sizes", ["1", "30"], "Sets per batch.")
flags.DEFINE_list("widths", ["64", "128", "256"], "Encoder widths (paper: 64,128,256).")
flags.DEFINE_integer("repeats", 3, "Timed calls per measurement at batch 1 (median; after one "
                     "warm-up).")
flags.DEFINE_integer("repeats_large", 1, "Timed calls per measurement at batch > 1.")
flags.DEFINE_list("layers", ["auto", "flax"], "Layer sets of the JAX model (config.model.layers: "
                  "auto, flax, cpu), each timed beside the PyTorch module.")
flags.DEFINE_bool("torch", True, "Also time the PyTorch module.")
flags.DEFINE_integer("scene_images", 2000, "Largest K of the large-scene part (0 = skip).")
flags.DEFINE_integer("scene_image_size", 64, "Image size of the large-scene part.")
flags.DEFINE_list("scene_widths", ["16", "32", "64"], "Encoder widths of the large-scene model.")
flags.DEFINE_list("scene_layers", ["auto"], "Layer sets of the large-scene part.")
flags.DEFINE_string("json_out", None, "Also write the JSON results here.")
flags.DEFINE_enum("worker", None, ["jax", "torch", "scene"], "Internal: run one measurement.")
flags.DEFINE_integer("batch", 1, "Internal: batch size of a jax/torch worker.")
flags.DEFINE_string("layer_set", "auto", "Internal: layer set of a jax/scene worker.")


def _timed(fn, repeats):
    """Median seconds of `fn()` over `repeats` calls after one warm-up call."""
    return statistics.median(common.call_times(fn, 1, repeats))


def _model_config(widths, layers="auto"):
    from earnet_jax.models import earnet as model_lib

    cfg = model_lib.default_model_config()
    cfg.widths = tuple(int(w) for w in widths)
    cfg.layers = layers  # models.layers; the PyTorch module ignores it
    cfg.image_size = (FLAGS.image_size, FLAGS.image_size)  # the predictor does not resize
    if cfg.widths != (64, 128, 256):  # shrink the heads with the encoder
        cfg.pfa_width = cfg.rotation_hidden = 2 * cfg.widths[-1]
        cfg.confidence_hidden = (2 * cfg.widths[-1], cfg.widths[-1])
    return cfg


def _resolved(layers):
    """The layer set `layers` names on the device a jitted call runs on ("auto" -> "cpu")."""
    import jax

    from earnet_jax.models import layers as layers_lib

    return layers_lib.resolve(layers, jax.devices()[:1])


def _variables(cfg, num_images, size):
    import jax

    from earnet_jax.models import earnet as model_lib

    net = model_lib.build_model(cfg, jax.devices()[:1])  # where jit runs it, as the predictor
    # rbg keys: threefry initialisers are slow to compile on CPU, weights are irrelevant here.
    return net, model_lib.init_variables(net, jax.random.key(0, impl="rbg"), num_images,
                                         (size, size))


def _images(batch, n, size):
    return np.random.default_rng(0).integers(0, 256, (batch, n, size, size, 3), dtype=np.uint8)


def jax_worker(batch, layers):
    import jax

    from earnet_jax import inference
    from earnet_jax.averaging import dense as averaging
    from earnet_jax.models import earnet as model_lib
    from earnet_jax.view_pairs import pair_indices

    n, size = FLAGS.num_images, FLAGS.image_size
    cfg = _model_config(FLAGS.widths, layers)  # the predictor builds its model from it too
    net, variables = _variables(cfg, n, size)
    images = _images(batch, n, size)
    x = jax.device_put(images.astype(np.float32))  # the model normalises inside
    model = jax.jit(lambda v, x: net.apply(v, x, train=False, use_averaging=False))
    out = model(variables, x)
    cara = jax.jit(lambda r, c: averaging.cara(r, c, num_iterations=cfg.num_iterations))
    encode = jax.jit(lambda v, x: net.apply(v, x, method=model_lib.EARNet.encode))
    feats = encode(variables, x.reshape(-1, size, size, 3))
    i, j = pair_indices(n)
    fi = feats.reshape(batch, n, *feats.shape[1:])[:, i].reshape(-1, *feats.shape[1:])
    fj = feats.reshape(batch, n, *feats.shape[1:])[:, j].reshape(-1, *feats.shape[1:])
    decode = jax.jit(lambda v, a, b: net.apply(v, a, b, method=model_lib.EARNet.decode_pairs))
    predict = inference.make_predict_fn(variables, cfg)
    block = jax.block_until_ready
    r = FLAGS.repeats if batch == 1 else FLAGS.repeats_large
    return dict(
        model_s=_timed(lambda: block(model(variables, x)), r),
        averaging_s=_timed(lambda: block(cara(out.relative_rotations, out.confidences)), r),
        total_s=_timed(lambda: block(predict(images)), r),
        encoder_s=_timed(lambda: block(encode(variables, x.reshape(-1, size, size, 3))), r),
        pair_head_s=_timed(lambda: block(decode(variables, fi, fj)), r),
        layers_resolved=_resolved(layers),
    )


def torch_worker(batch):
    import jax
    import torch

    from earnet_jax.averaging import dense as averaging
    from earnet_jax.models import earnet as model_lib
    from earnet_jax.torch import modules as torch_model

    torch.set_num_threads(os.cpu_count())
    n, size = FLAGS.num_images, FLAGS.image_size
    cfg = _model_config(FLAGS.widths)
    module = torch_model.build_torch_model(
        cfg, model_lib.pfa_input_channels(cfg, (size, size))).eval()
    x = torch.from_numpy(_images(batch, n, size).astype(np.float32)).permute(0, 1, 4, 2, 3)
    x = x.contiguous()
    flat = x.flatten(0, 1)
    i, j = np.triu_indices(n, 1)
    r = FLAGS.repeats if batch == 1 else FLAGS.repeats_large
    with torch.inference_mode():
        _, rel, conf = module(x)
        feats = module.encode(flat)
        fi = feats.reshape(batch, n, *feats.shape[1:])[:, i].flatten(0, 1)
        fj = feats.reshape(batch, n, *feats.shape[1:])[:, j].flatten(0, 1)
        model_s = _timed(lambda: module(x), r)
        encoder_s = _timed(lambda: module.encode(flat), r)
        pair_head_s = _timed(lambda: module.decode_pairs(fi, fj), r)
    cara = jax.jit(lambda r, c: averaging.cara(r, c, num_iterations=cfg.num_iterations))
    rel, conf = jax.device_put(rel.numpy()), jax.device_put(conf.numpy())
    averaging_s = _timed(lambda: jax.block_until_ready(cara(rel, conf)), r)
    return dict(model_s=model_s, averaging_s=averaging_s, total_s=model_s + averaging_s,
                encoder_s=encoder_s, pair_head_s=pair_head_s,
                torch_threads=torch.get_num_threads())


def _scene_edges(k, num_edges, rng):
    """Banded graph (i, i + d), d = 1..10, topped up with random pairs to `num_edges` (at
    most all K (K - 1) / 2 pairs: small K would never reach 10 K edges)."""
    num_edges = min(num_edges, k * (k - 1) // 2)
    band = [(i, i + d) for d in range(1, 11) for i in range(k - d)]
    edges = set(band[:num_edges])
    while len(edges) < num_edges:
        a, b = sorted(rng.choice(k, 2, replace=False))
        edges.add((int(a), int(b)))
    return np.array(sorted(edges), np.int32)


def scene_worker(k, layers):
    from earnet_jax import inference
    from earnet_jax.averaging.options import CaraOptions
    from earnet_jax.averaging.sparse import sparse_cara

    size = FLAGS.scene_image_size
    cfg = _model_config(FLAGS.scene_widths, layers)
    cfg.image_size = (size, size)
    _, variables = _variables(cfg, 2, size)
    edges = _scene_edges(k, 10 * k, np.random.default_rng(0))

    def image(index):  # synthetic, generated on demand: images never all in memory
        return np.random.default_rng(index).integers(0, 256, (size, size, 3), dtype=np.uint8)

    start = time.perf_counter()
    rot, rel, conf, ok = inference.predict_scene(variables, cfg, image, edges, num_images=k)
    total_s = time.perf_counter() - start
    start = time.perf_counter()
    sparse_cara(edges[:, 0], edges[:, 1], rel, conf, k, CaraOptions.from_model_config(cfg))
    averaging_s = time.perf_counter() - start
    return dict(images=k, edges=len(edges), total_s=total_s, averaging_s=averaging_s,
                ok=ok, finite=bool(np.isfinite(rot).all()), layers_resolved=_resolved(layers))


def _run_worker(kind, **flag_values):
    argv = [f"--{name}={FLAGS[name].value}"
            for name in ("num_images", "image_size", "repeats", "repeats_large",
                         "scene_image_size")]
    argv += [f"--widths={','.join(FLAGS.widths)}",
             f"--scene_widths={','.join(FLAGS.scene_widths)}"]
    argv += [f"--{k}={v}" for k, v in flag_values.items()]
    return common.run_worker(__file__, kind, argv)


def _fmt(value, width):
    return f"{'-':>{width}}" if value is None else f"{value:>{width}.2f}"


def _table(results):
    n = results["num_images"]
    lines = [f"Image sets of N={n} at {results['image_size']}x{results['image_size']}, "
             f"widths {results['widths']}, {results['cores']} cores "
             f"(torch threads = cores), median of {results['repeats']} calls at batch 1, "
             f"{results['repeats_large']} above; {results['host_memory']}",
             "layers: the JAX model's layer set (requested -> resolved); JAX/PT: JAX sets/s "
             "over PyTorch's at the same batch, model JAX/PT: the same for the model part",
             f"{'framework':9} {'layers':12} {'batch':>5} {'sets/s':>8} {'model s':>9} "
             f"{'avg s':>8} {'total s':>9} {'encoder s':>10} {'pairs s':>9} "
             f"{'peak RSS MB':>12} {'JAX/PT':>7} {'model JAX/PT':>12}"]
    for row in results["sets"]:
        lines.append(f"{row['framework']:9} {common.layers_cell(row):12} {row['batch']:>5} "
                     f"{row['sets_per_s']:>8.2f} "
                     f"{row['model_s']:>9.3f} {row['averaging_s']:>8.4f} {row['total_s']:>9.3f} "
                     f"{row['encoder_s']:>10.3f} {row['pair_head_s']:>9.3f} "
                     f"{row['peak_rss_mb']:>12.0f} {_fmt(row.get('jax_over_torch'), 7)} "
                     f"{_fmt(row.get('model_jax_over_torch'), 12)}")
    if results["scene"]:
        lines.append(f"Large scene, {results['scene_image_size']}px images, widths "
                     f"{results['scene_widths']}, predict_scene (compile included)")
        lines.append(f"{'layers':12} {'images':>7} {'edges':>7} {'total s':>9} "
                     f"{'sparse CARA s':>14} {'peak RSS MB':>12} {'ok':>4}")
        for row in results["scene"]:
            lines.append(f"{common.layers_cell(row):12} {row['images']:>7} {row['edges']:>7} "
                         f"{row['total_s']:>9.2f} "
                         f"{row['averaging_s']:>14.2f} {row['peak_rss_mb']:>12.0f} "
                         f"{str(row['ok']):>4}")
    return "\n".join(lines)


def main(argv):
    del argv
    if FLAGS.worker:
        if FLAGS.worker == "jax":
            result = jax_worker(FLAGS.batch, FLAGS.layer_set)
        elif FLAGS.worker == "torch":
            result = torch_worker(FLAGS.batch)
        else:
            result = scene_worker(FLAGS.scene_images, FLAGS.layer_set)
        print(json.dumps(dict(result, peak_rss_mb=common.peak_rss_mb())))
        return

    from earnet_jax.models import layers as layers_lib  # no backend started here

    unknown = (set(FLAGS.layers) | set(FLAGS.scene_layers)) - set(layers_lib.LAYER_SETS)
    if unknown or not FLAGS.layers:
        raise app.UsageError(f"--layers / --scene_layers: unknown {sorted(unknown)} or none; "
                             f"valid: {layers_lib.LAYER_SETS}")
    results = dict(num_images=FLAGS.num_images, image_size=FLAGS.image_size,
                   widths=[int(w) for w in FLAGS.widths], cores=os.cpu_count(),
                   host_memory=common.host_memory_setting(),
                   repeats=FLAGS.repeats, repeats_large=FLAGS.repeats_large,
                   memory="peak ru_maxrss of a fresh process, MB",
                   scene_image_size=FLAGS.scene_image_size,
                   scene_widths=[int(w) for w in FLAGS.scene_widths],
                   layers=list(FLAGS.layers), scene_layers=list(FLAGS.scene_layers),
                   sets=[], scene=[])
    runs = [("jax", layers) for layers in FLAGS.layers] + ([("torch", None)] if FLAGS.torch
                                                           else [])
    for batch in (int(b) for b in FLAGS.batch_sizes):
        rows = []
        for framework, layers in runs:
            extra = {} if layers is None else dict(layer_set=layers)
            row = _run_worker(framework, batch=batch, **extra)
            row.update(framework=framework, layers=layers, batch=batch,
                       sets_per_s=batch / row["total_s"])
            rows.append(row)
            print(f"done {framework} {layers or ''} batch {batch}", file=sys.stderr, flush=True)
        torch_row = next((r for r in rows if r["framework"] == "torch"), None)
        for row in rows:
            if torch_row is not None and row["framework"] == "jax":
                row["jax_over_torch"] = row["sets_per_s"] / torch_row["sets_per_s"]
                row["model_jax_over_torch"] = torch_row["model_s"] / row["model_s"]
        results["sets"] += rows
    if FLAGS.scene_images:
        for layers in FLAGS.scene_layers:
            for k in (FLAGS.scene_images // 2, FLAGS.scene_images):
                row = _run_worker("scene", scene_images=k, layer_set=layers)
                results["scene"].append(dict(row, layers=layers))
                print(f"done scene {layers} K={k}", file=sys.stderr, flush=True)
    common.emit(_table(results), results, FLAGS.json_out)


if __name__ == "__main__":
    common.run(main)
