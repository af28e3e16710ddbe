"""One-off decoding of an index's images at the training resolution.

`prepare(index, out_dir, image_size)` decodes every distinct image of the
index once, resizes it to `image_size` (an int S for S x S, or `(H, W)`; see
`resize_image` for the two ways of fitting another aspect ratio) and stores
all of them in one uint8 `.npy` array `[U, H, W, 3]` that the pipeline reads
memory-mapped, so workers share the page cache instead of decoding JPEGs.
The prepared index is the original index plus `image_idx [S, N]` (row of each
image in the array), its `intrinsics` (where the index has them) moved to the
prepared images' grid (`data.intrinsics.resized_intrinsics`); `make_dataset`
accepts either kind of index.

    python -m earnet_jax.data.prepare --index sets.npz --out DIR --image_size 120x160 \
        --keep_aspect_ratio
"""

import concurrent.futures
import json
import os
import pathlib

import cv2
import numpy as np
from absl import app, flags

from earnet_jax.data import intrinsics, resize
from earnet_jax.data.make_sets import load_index


def image_hw(image_size):
    """`(H, W)` of an image size given as an int S (square) or a pair `(H, W)`."""
    if isinstance(image_size, int | np.integer):
        return int(image_size), int(image_size)
    h, w = (int(v) for v in image_size)
    return h, w


def parse_image_size(text):
    """`"S"` -> `(S, S)`, `"HxW"` -> `(H, W)` (the CLIs' --image_size)."""
    h, _, w = text.partition("x")
    return int(h), int(w or h)


def size_tag(image_size, keep_aspect_ratio=False):
    """File-name tag of a resolution: `120x160`, `120x160_crop` when the aspect ratio is kept."""
    h, w = image_hw(image_size)
    return f"{h}x{w}" + ("_crop" if keep_aspect_ratio else "")


def resize_image(rgb, image_size, keep_aspect_ratio=False):
    """uint8 `[h, w, 3]` -> `[H, W, 3]`: OpenCV's INTER_AREA by `data.resize.resize_uint8`,
    the predictor's resize (`data.resize.resize_images`) to the bit.

    keep_aspect_ratio False: plain resize (the image is squashed to H x W).
    True: scaled by one factor until it covers H x W, then centre-cropped, so
    that pixels stay square; cropping moves the principal point but leaves
    every camera rotation unchanged.
    """
    return resize.resize_uint8(rgb, image_hw(image_size), keep_aspect_ratio)


def decode_image(path):
    """Decodes an image file to RGB uint8 `[h, w, 3]` at its own size."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError(f"cannot decode image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_image(path, image_size, keep_aspect_ratio=False):
    """Decodes an image file to RGB uint8 `[H, W, 3]` (see `resize_image`)."""
    return resize_image(decode_image(path), image_size, keep_aspect_ratio)


def prepare(index_file, out_dir, image_size, keep_aspect_ratio=False, num_threads=None):
    """Writes `images_<tag>.npy` and `prepared_<tag>.npz` (`size_tag`) into out_dir.
    Returns the prepared index path."""
    index = load_index(index_file)
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    tag = size_tag(image_size, keep_aspect_ratio)
    images_file = out_dir / f"images_{tag}.npy"
    arrays = decode_images(index, images_file, image_size, keep_aspect_ratio, num_threads)
    meta = dict(index["meta"], image_size=list(image_hw(image_size)),
                keep_aspect_ratio=bool(keep_aspect_ratio), images_file=images_file.name)
    prepared = out_dir / f"prepared_{tag}.npz"
    with open(prepared, "wb") as f:
        np.savez(f, **arrays, meta=np.array(json.dumps(meta)))
    return prepared


def decode_images(index, images_file, image_size, keep_aspect_ratio=False, num_threads=None):
    """Decodes every distinct image of `index` (a `load_index` dict) once into the uint8
    `.npy` array `images_file` `[U, H, W, 3]`; returns the index's arrays (not `meta`)
    plus `image_idx` `[S, N]`, with `intrinsics` moved to the resized grid. cv2
    releases the GIL, so decoding uses threads."""
    unique, inverse = np.unique(index["image_paths"], return_inverse=True)
    images = np.lib.format.open_memmap(images_file, mode="w+", dtype=np.uint8,
                                       shape=(len(unique), *image_hw(image_size), 3))
    source_hw = np.zeros((len(unique), 2), np.int64)

    def work(n):
        rgb = decode_image(unique[n])
        source_hw[n] = rgb.shape[:2]
        images[n] = resize_image(rgb, image_size, keep_aspect_ratio)

    with concurrent.futures.ThreadPoolExecutor(num_threads or os.cpu_count()) as pool:
        list(pool.map(work, range(len(unique))))
    images.flush()
    arrays = {k: v for k, v in index.items() if k != "meta"}
    if "intrinsics" in index:  # indexes made before intrinsics existed have none
        hw = source_hw[inverse].reshape(*index["image_paths"].shape, 2)
        k = arrays["intrinsics"] = index["intrinsics"].copy()
        for size in np.unique(hw.reshape(-1, 2), axis=0):
            at = np.all(hw == size, -1)
            k[at] = intrinsics.resized_intrinsics(k[at], size, image_hw(image_size),
                                                  keep_aspect_ratio)
    arrays["image_idx"] = inverse.reshape(index["image_paths"].shape)
    return arrays


def main(argv):
    del argv
    cfg = flags.FLAGS
    print(prepare(cfg.index, cfg.out, parse_image_size(cfg.image_size), cfg.keep_aspect_ratio))


if __name__ == "__main__":
    flags.DEFINE_string("index", None, "Index file from make_sets.", required=True)
    flags.DEFINE_string("out", None, "Output directory.", required=True)
    flags.DEFINE_string("image_size", "256", "Training resolution: S (square) or HxW.")
    flags.DEFINE_bool("keep_aspect_ratio", False, "Scale and centre-crop instead of squashing.")
    app.run(main)
