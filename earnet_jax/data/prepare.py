"""One-off decoding of an index's images at the training resolution.

`prepare(index, out_dir, image_size)` decodes every distinct image of the
index once, resizes it to `image_size x image_size` (plain resize, no crop:
the aspect ratio is not kept, as the network sees square inputs) and stores
all of them in one uint8 `.npy` array `[U, S, S, 3]` that the pipeline reads
memory-mapped, so workers share the page cache instead of decoding JPEGs.
The prepared index is the original index plus `image_idx [S, N]` (row of each
image in the array); `make_dataset` accepts either kind of index.

    python -m earnet_jax.data.prepare --index sets.npz --out DIR --image_size 256
"""

import concurrent.futures
import json
import os
import pathlib

import cv2
import numpy as np
from absl import app, flags

from earnet_jax.data.make_sets import load_index


def load_image(path, image_size):
    """Decodes an image file to RGB uint8 `[S, S, 3]` (INTER_AREA resize)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot decode image {path}")
    bgr = cv2.resize(bgr, (image_size, image_size), interpolation=cv2.INTER_AREA)
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def prepare(index_file, out_dir, image_size, num_threads=None):
    """Writes `images_<S>.npy` and `prepared_<S>.npz` into out_dir. Returns the
    prepared index path. cv2 releases the GIL, so decoding uses threads."""
    index = load_index(index_file)
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    unique, inverse = np.unique(index["image_paths"], return_inverse=True)
    images_file = out_dir / f"images_{image_size}.npy"
    images = np.lib.format.open_memmap(images_file, mode="w+", dtype=np.uint8,
                                       shape=(len(unique), image_size, image_size, 3))

    def work(n):
        images[n] = load_image(unique[n], image_size)

    with concurrent.futures.ThreadPoolExecutor(num_threads or os.cpu_count()) as pool:
        list(pool.map(work, range(len(unique))))
    images.flush()
    meta = dict(index["meta"], image_size=image_size, images_file=images_file.name)
    arrays = {k: v for k, v in index.items() if k != "meta"}
    prepared = out_dir / f"prepared_{image_size}.npz"
    with open(prepared, "wb") as f:
        np.savez(f, **arrays, image_idx=inverse.reshape(index["image_paths"].shape),
                 meta=np.array(json.dumps(meta)))
    return prepared


def main(argv):
    del argv
    cfg = flags.FLAGS
    print(prepare(cfg.index, cfg.out, cfg.image_size))


if __name__ == "__main__":
    flags.DEFINE_string("index", None, "Index file from make_sets.", required=True)
    flags.DEFINE_string("out", None, "Output directory.", required=True)
    flags.DEFINE_integer("image_size", 256, "Square training resolution.")
    app.run(main)
