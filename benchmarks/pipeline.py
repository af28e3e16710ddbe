"""Input-pipeline throughput: image sets/s at 256x256 (0 and 2 workers, from a
prepared index and decoding on the fly) and overlap pairs scored per second.

    python benchmarks/pipeline.py [--root DIR] [--out benchmarks/pipeline.json]

Without --root a small synthetic dataset is generated in a temporary folder.
"""

import json
import pathlib
import tempfile
import time

import numpy as np
from absl import app, flags

from earnet_jax.data import make_sets, overlap, pipeline, prepare, scannet, synthetic

flags.DEFINE_string("root", None, "ScanNet-layout root (default: generate synthetic scans).")
flags.DEFINE_string("out", "benchmarks/pipeline.json", "JSON results file.")
flags.DEFINE_integer("image_size", 256, "Square resolution.")
flags.DEFINE_integer("batch_size", 8, "Sets per batch.")
flags.DEFINE_integer("batches", 20, "Timed batches per configuration.")
FLAGS = flags.FLAGS


def _sets_per_second(index_file, num_workers):
    ds = pipeline.make_dataset(index_file, image_size=FLAGS.image_size,
                               batch_size=FLAGS.batch_size, seed=0, train=True,
                               num_workers=num_workers)
    it = iter(ds)
    next(it)  # worker start-up and first decode are not throughput
    start = time.perf_counter()
    for _ in range(FLAGS.batches):
        next(it)
    return FLAGS.batches * FLAGS.batch_size / (time.perf_counter() - start)


def main(argv):
    del argv
    with tempfile.TemporaryDirectory() as tmp:
        root = pathlib.Path(FLAGS.root or tmp)
        if FLAGS.root is None:
            start = time.perf_counter()
            synthetic.generate_dataset(root, num_scans=4, num_frames=100, size=(320, 240), seed=0)
            print(f"generated 4 synthetic scans (320x240) in {time.perf_counter() - start:.1f} s")
        scan = scannet.read_scan(scannet.scan_dir(root, scannet.split_scans(root, "train")[0]))
        clouds = overlap.frame_clouds(scan)
        i, j = np.triu_indices(clouds.num_frames, 1)
        start = time.perf_counter()
        overlap.pair_overlap(clouds, i, j)
        pairs_per_s = len(i) / (time.perf_counter() - start)

        index = make_sets.build_index("scannet", root, "train", root / "sets.npz",
                                      sets_per_scan=20, seed=0)
        prepared = prepare.prepare(index, root / "prepared", FLAGS.image_size)
        rows = [("overlap pairs scored / s (symmetric, 40x30 grid)", pairs_per_s)]
        for name, path in (("prepared", prepared), ("decode JPEG", index)):
            for workers in (0, 2):
                rows.append((f"image sets / s, {name}, {workers} workers",
                             _sets_per_second(path, workers)))
    width = max(len(r[0]) for r in rows)
    print(f"{'measure':<{width}}  value")
    for name, value in rows:
        print(f"{name:<{width}}  {value:10.1f}")
    results = {name: value for name, value in rows}
    results.update(image_size=FLAGS.image_size, batch_size=FLAGS.batch_size, set_size=7)
    pathlib.Path(FLAGS.out).write_text(json.dumps(results, indent=2))
    print(f"wrote {FLAGS.out}")


if __name__ == "__main__":
    app.run(main)
