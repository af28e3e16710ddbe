"""Input-pipeline throughput: image sets/s at the synthetic config's size (80x80) and
the paper's (256x256), from a prepared index (0 and 2 workers), decoding JPEGs on the
fly (0 and 2 workers), and the former host path (float32 + NumPy colour jitter per
set, as the pipeline did before jitter moved into the jitted step) as the baseline
of the same run; plus overlap pairs scored per second.

Rows use the pipeline's read-ahead defaults (`read_threads`, `prefetch_batches` of
configs/default.py) unless they say otherwise: "Grain's default read-ahead" is
`grain.ReadOptions()` (16 threads, 500 batches ahead; its 16 threads start their
batches before the clock does, so with few --batches those rows are upper bounds), and
the "1 read thread" rows decode with one thread per process, so that they show what
worker processes add.
"MB held after a 3 s wait" is the resident memory the process adds while its consumer
waits 3 s after the first batch (what the read-ahead buffers fill).

    python benchmarks/pipeline.py [--root DIR] [--training_json FILE] [--json_out FILE]

Without --root a small synthetic dataset is generated in a temporary folder.
With --training_json (the output of benchmarks/training.py) the table adds
the training step's consumption in sets/s at the same shapes.
"""

import functools
import json
import pathlib
import tempfile
import time

import common
import grain
import numpy as np
from absl import flags

from earnet_jax.data import augment, make_sets, overlap, pipeline, prepare, scannet, synthetic

flags.DEFINE_string("root", None, "ScanNet-layout root (default: generate synthetic scans).")
flags.DEFINE_string("json_out", "benchmarks/pipeline.json", "JSON results file.")
flags.DEFINE_string("training_json", None, "benchmarks/training.py JSON, for consumption.")
flags.DEFINE_list("image_sizes", ["80", "256"], "Square resolutions (synthetic, paper).")
flags.DEFINE_integer("batch_size", 8, "Sets per batch.")
flags.DEFINE_integer("batches", 40, "Timed batches per configuration.")
flags.DEFINE_list("render_size", ["640", "480"], "Size (W, H) of the generated JPEGs.")
FLAGS = flags.FLAGS

SHAPES = {80: "synthetic", 256: "paper"}  # benchmarks/training.py's shape names


def _host_jitter(batch, rng):
    """The former host-side path: float32 copy and one jitter draw per set, in NumPy."""
    images = batch["images"].astype(np.float32)
    factors = rng.uniform(1 - augment.BRIGHTNESS, 1 + augment.BRIGHTNESS, (len(images), 3))
    out = np.empty_like(images)
    for k, (b, c, s) in enumerate(factors):
        x = images[k] * b
        mean = x.mean(axis=(1, 2, 3), keepdims=True)
        x = (x - mean) * c + mean
        grey = (x @ np.array(augment.LUMA, np.float32))[..., None]
        out[k] = np.clip(grey + (x - grey) * s, 0, 255)
    return dict(batch, images=out)


def _train_batches(index_file, size, **options):
    return pipeline.make_dataset(index_file, image_size=size, batch_size=FLAGS.batch_size,
                                 seed=0, train=True, **options)


def _sets_per_second(index_file, size, num_workers, host_jitter=False, **read_ahead):
    it = _train_batches(index_file, size, num_workers=num_workers, **read_ahead)
    if host_jitter:
        it = it.map(functools.partial(_host_jitter, rng=np.random.default_rng(0)))
    it = iter(it)
    for _ in range(1 + 4 * num_workers):  # worker start-up (imports, first decodes) is not
        next(it)                          # throughput: let every worker fill its buffer
    start = time.perf_counter()
    for _ in range(FLAGS.batches):
        next(it)
    sets_per_second = FLAGS.batches * FLAGS.batch_size / (time.perf_counter() - start)
    it.close()  # stop its read-ahead threads and workers before the next measurement
    return sets_per_second


def _resident_mb():
    return int(pathlib.Path("/proc/self/statm").read_text().split()[1]) * 4096 / 2**20


def _read_ahead_growth_mb(index_file, size, seconds=3.0, **read_ahead):
    """Resident memory added while the consumer waits `seconds` after its first batch:
    what the read-ahead buffers hold."""
    it = iter(_train_batches(index_file, size, **read_ahead))
    next(it)
    before = _resident_mb()
    time.sleep(seconds)
    held = _resident_mb() - before
    it.close()
    return held


def _training_consumption(size):
    """Training sets/s (e2e) and pairs/s (pretraining) at `size`, from --training_json."""
    if not FLAGS.training_json or size not in SHAPES:
        return {}
    results = json.loads(pathlib.Path(FLAGS.training_json).read_text())
    return {f"JAX {r['stage']} step consumes ({r['throughput_unit']})": r["throughput"]
            for r in results["rows"] if r["framework"] == "jax" and r["shapes"] == SHAPES[size]}


def main(argv):
    del argv
    results = dict(batch_size=FLAGS.batch_size, set_size=7, rows={})
    with tempfile.TemporaryDirectory() as tmp:
        root = pathlib.Path(FLAGS.root or tmp)
        if FLAGS.root is None:
            start = time.perf_counter()
            render = tuple(map(int, FLAGS.render_size))
            synthetic.generate_dataset(root, num_scans=4, num_frames=100, size=render, seed=0)
            print(f"generated 4 synthetic scans ({render[0]}x{render[1]}) in "
                  f"{time.perf_counter() - start:.1f} s")
        scan = scannet.read_scan(scannet.scan_dir(root, scannet.split_scans(root, "train")[0]))
        clouds = overlap.frame_clouds(scan)
        i, j = np.triu_indices(clouds.num_frames, 1)
        start = time.perf_counter()
        overlap.pair_overlap(clouds, i, j)
        results["overlap pairs scored / s (symmetric, 40x30 grid)"] = len(i) / (
            time.perf_counter() - start)

        index = make_sets.build_index("scannet", root, "train", root / "sets.npz",
                                      sets_per_scan=20, seed=0)
        grain_options = grain.ReadOptions()  # Grain's defaults, for comparison
        grain_read_ahead = dict(read_threads=grain_options.num_threads,
                                prefetch_batches=grain_options.prefetch_buffer_size)
        for size in map(int, FLAGS.image_sizes):
            prepared = prepare.prepare(index, root / f"prepared_{size}", size)
            rows = {"prepared, host float32 + NumPy jitter (former path), 0 workers":
                    _sets_per_second(prepared, size, 0, host_jitter=True)}
            for name, path in (("prepared", prepared), ("decode JPEG", index)):
                for workers in (0, 2):
                    rows[f"{name}, {workers} workers"] = _sets_per_second(path, size, workers)
                rows[f"{name}, Grain's default read-ahead, 0 workers"] = _sets_per_second(
                    path, size, 0, **grain_read_ahead)
            for workers in (0, 1, 2):
                rows[f"decode JPEG, 1 read thread, {workers} workers"] = _sets_per_second(
                    index, size, workers, read_threads=1)
            rows["prepared, 0 workers / former path"] = (
                rows["prepared, 0 workers"]
                / rows["prepared, host float32 + NumPy jitter (former path), 0 workers"])
            rows["prepared, MB held after a 3 s wait"] = _read_ahead_growth_mb(prepared, size)
            rows["prepared, MB held after a 3 s wait, Grain's default read-ahead"] = (
                _read_ahead_growth_mb(prepared, size, **grain_read_ahead))
            rows.update(_training_consumption(size))
            results["rows"][f"{size}x{size}"] = rows
    overlap_key = "overlap pairs scored / s (symmetric, 40x30 grid)"
    lines = [f"{overlap_key}: {results[overlap_key]:.0f}"]
    for size, rows in results["rows"].items():
        width = max(len(k) for k in rows)
        lines += ["", f"image sets / s at {size} (batches of {FLAGS.batch_size} sets of 7)",
                  f"{'path':<{width}}  value"]
        lines += [f"{k:<{width}}  {v:10.1f}" for k, v in rows.items()]
    common.emit("\n".join(lines), results, FLAGS.json_out)


if __name__ == "__main__":
    common.run(main)
