"""Inference API: jitted predictor for image sets, checkpoint loading, large scenes.

`load_predictor` reads a model through `run_dir.load_model`: a training
workdir, an exported model dir (`workdir/models/<stage>`, or one written by
`run_dir.save_model`) or a checkpoint dir.
"""

import functools
import json
import pathlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from earnet_jax import run_dir
from earnet_jax.averaging.options import CaraOptions
from earnet_jax.averaging.sparse import sparse_cara
from earnet_jax.data.intrinsics import resized_intrinsics
from earnet_jax.data.prepare import image_hw
from earnet_jax.data.resize import resize_images
from earnet_jax.models import earnet as model_lib
from earnet_jax.view_pairs import pairs_to_dense


class Prediction(NamedTuple):
    """Predictions for B sets of N images (float32).

    rotations: `[B, N, 3, 3]` world-to-camera absolute rotations (CARA).
    relative_rotations: `[B, N, N, 3, 3]`, entry (i, j) is `R_ij = R_j R_i^T`
        (network output for i < j, its transpose for i > j, identity for i = j).
    confidences: `[B, N, N]` symmetric, zero diagonal.
    ok: `[B]` bool, False where averaging failed (graph apart or not finite).
    """

    rotations: jax.Array
    relative_rotations: jax.Array
    confidences: jax.Array
    ok: jax.Array


def _transpose(r):
    return jnp.swapaxes(r, -1, -2)


def model_input_size(model_config):
    """`((H, W), keep_aspect_ratio)` the model was trained at (from its config)."""
    return image_hw(model_config.image_size), bool(model_config.keep_aspect_ratio)


def fit_input_size(model_config):
    """(H', W') that `pair_fit` reads the images at (`model.fit_image_size`), or None where
    it reads the head's images (no fit, no fit size, or the model's own size)."""
    fit_size = model_config.get("fit_image_size")
    if not model_config.get("pair_fit") or fit_size is None:
        return None
    fit_size = image_hw(fit_size)
    return None if fit_size == model_input_size(model_config)[0] else fit_size


def fit_head_input(model_config):
    """`((H, W), keep_aspect_ratio)` of the head where `pair_fit` reads images at a size of
    its own (`fit_input_size`), else None: what `evaluation.engine.Predictor` takes when
    its batches hold the images at the fit's size."""
    return None if fit_input_size(model_config) is None else model_input_size(model_config)


def to_model_size(images, model_config, size=None):
    """Resizes uint8 images `[..., h, w, 3]` to the model's `[..., H, W, 3]` (float32, 0-255),
    or to `size` (the fit's) the same way."""
    model_size, keep_aspect_ratio = model_input_size(model_config)
    return resize_images(images, size or model_size, keep_aspect_ratio)


def to_model_intrinsics(intrinsics, images_hw, model_config, size=None):
    """K `[..., 3, 3]` of `images_hw` images -> K of the same images at the model's size (or
    `size`), as `to_model_size` resizes (and crops) them
    (`data.intrinsics.resized_intrinsics`)."""
    model_size, keep_aspect_ratio = model_input_size(model_config)
    move = resized_intrinsics(np.eye(3), tuple(images_hw), size or model_size,
                              keep_aspect_ratio)
    return jnp.asarray(move, jnp.float32) @ jnp.asarray(intrinsics, jnp.float32)


def check_intrinsics(intrinsics, shape, model_config):
    """Raises ValueError unless `intrinsics` are finite `shape + (3, 3)` pinhole matrices
    (positive focal lengths, last row (0, 0, 1)) and the model reads them (`pair_fit`,
    `match_intrinsics`)."""
    if not model_lib.reads_intrinsics(model_config):
        raise ValueError("intrinsics are read by model.pair_fit and model.match_intrinsics, "
                         "neither of which this model runs: predict without them")
    k = np.asarray(intrinsics, np.float64)
    if k.shape != (*shape, 3, 3):
        raise ValueError(f"expected intrinsics of shape {(*shape, 3, 3)} (one K per image, "
                         f"in pixels of the images given), got {k.shape}")
    if not np.all(np.isfinite(k)) or np.any(k[..., 0, 0] <= 0) or np.any(k[..., 1, 1] <= 0) \
            or not np.allclose(k[..., 2, :], [0, 0, 1]):
        raise ValueError("intrinsics must be finite pinhole matrices [[fx, s, cx], "
                         "[0, fy, cy], [0, 0, 1]] with fx, fy > 0")


def check_images(images, *, min_images=2):
    """Raises ValueError unless `images` is uint8 `[B, N, H, W, 3]` with N >= min_images."""
    shape, dtype = getattr(images, "shape", None), getattr(images, "dtype", None)
    if shape is None or len(shape) != 5 or shape[-1] != 3:
        raise ValueError(f"expected uint8 RGB image sets [B, N, H, W, 3] (one size within a "
                         f"call), got shape {shape}")
    if dtype != np.uint8:
        raise ValueError(f"expected uint8 images (0-255 RGB), got dtype {dtype}")
    if shape[1] < min_images:
        raise ValueError(f"expected at least {min_images} images per set (N), got N = {shape[1]}")
    if shape[0] < 1 or min(shape[2:4]) < 1:
        raise ValueError(f"expected non-empty image sets, got shape {shape}")


@functools.lru_cache(maxsize=16)
def _jitted_predict(model_config_json):
    """One jitted predictor per model config, so that loading again does not recompile
    (jit compiles once more for each new input shape)."""
    model_config = run_dir.model_config_from(json.loads(model_config_json))
    net = model_lib.build_model(model_config, jax.devices()[:1])  # where jit runs it
    fit_size = fit_input_size(model_config)

    @jax.jit
    def predict(variables, images_uint8, intrinsics=None):
        n = images_uint8.shape[1]
        head_k = None
        if intrinsics is not None:
            images_hw = images_uint8.shape[2:4]
            head_k = to_model_intrinsics(intrinsics, images_hw, model_config)
            intrinsics = to_model_intrinsics(intrinsics, images_hw, model_config, fit_size)
        fit_images = None if fit_size is None else to_model_size(images_uint8, model_config,
                                                                 fit_size)
        out = net.apply(variables, to_model_size(images_uint8, model_config), train=False,
                        intrinsics=intrinsics, fit_images=fit_images, head_intrinsics=head_k)
        rel = pairs_to_dense(out.relative_rotations, n, feature_ndim=2, transpose_fn=_transpose)
        rel = rel + jnp.eye(n)[:, :, None, None] * jnp.eye(3)  # diagonal was zero
        conf = pairs_to_dense(out.confidences, n)
        return Prediction(out.rotations, rel, conf, out.ok)

    return predict


def make_predict_fn(variables, model_config):
    """`predict(images_uint8 [B, N, H, W, 3], intrinsics=None) -> Prediction`, jitted.

    Images may have any size (one size within a call): they are resized
    inside to the model's `image_size`, squashed or scaled and centre-cropped
    as `keep_aspect_ratio` says (`resize`), and for `pair_fit` also to its
    `fit_image_size`. intrinsics: `[B, N, 3, 3]` K in pixels of the images given, moved
    with the resize and crop; `pair_fit` fits each pair with its images' K, and with
    `match_intrinsics` the head's match base does too (None: a centred camera of
    `model.match_focal` image widths). Wrong
    rank, dtype, N < 2 or intrinsics that are not pinhole matrices raise ValueError.
    The variables are passed as a jit argument, not baked in as constants, so
    compilation stays fast for large models.
    """
    predict = _jitted_predict(model_config.to_json(sort_keys=True))
    variables = jax.device_put(variables)

    def checked_predict(images_uint8, intrinsics=None):
        check_images(images_uint8)
        if intrinsics is not None:
            check_intrinsics(intrinsics, images_uint8.shape[:2], model_config)
        return predict(variables, images_uint8, intrinsics)

    return checked_predict


def load_predictor(path):
    """Jitted `predict(images_uint8 [B, N, H, W, 3]) -> Prediction` of the model at `path`
    (a workdir, an exported model dir or a checkpoint dir: `run_dir.load_model`)."""
    model_config, variables = run_dir.load_model(path)
    return make_predict_fn(variables, model_config)


def _host_array(shape, dtype, file=None):
    """An empty host array, or a memory-mapped `.npy` at `file`."""
    if file is None:
        return np.empty(shape, dtype)
    return np.lib.format.open_memmap(file, "w+", dtype, shape)


def _padded(x, size):
    """Pads axis 0 of a numpy array to `size` by repeating its first row."""
    if len(x) == size:
        return x
    return np.concatenate([x, np.repeat(x[:1], size - len(x), axis=0)])


@functools.lru_cache(maxsize=16)
def _jitted_scene_parts(model_config_json):
    """`(encode, decode)` of `predict_scene`, jitted once per model config (and then
    compiled once per batch shape): images -> (features, fine features or None), and
    feature pairs (fine ones too with `pair_fit`) -> (rel, conf), as the model's own
    forward decodes them (`EARNet.__call__`)."""
    model_config = run_dir.model_config_from(json.loads(model_config_json))
    net = model_lib.build_model(model_config, jax.devices()[:1])  # where jit runs it
    fit_size = fit_input_size(model_config)

    @jax.jit
    def encode(variables, images_uint8):
        """-> (features, the fit's features at `fit_size` or None, its fine features)."""
        feats, fine = net.apply(variables, to_model_size(images_uint8, model_config),
                                method=model_lib.EARNet.encode_with_fine)
        if fit_size is None:
            return feats, None, fine
        return feats, *net.apply(variables, to_model_size(images_uint8, model_config, fit_size),
                                 method=model_lib.EARNet.encode_with_fine)

    def decode_pairs(module, f_i, f_j, fit_i, fit_j, fine_i, fine_j, intrinsics, head_k):
        _, rel, conf = module.decode_pairs(f_i, f_j, intrinsics=head_k,
                                           image_hw=model_input_size(model_config)[0])
        if module.pair_fit:
            fit_i, fit_j = (f_i, f_j) if fit_i is None else (fit_i, fit_j)
            rel, conf = module.fit_pairs(fit_i, fit_j, fine_i, fine_j, rel, conf,
                                         fit_size or model_input_size(model_config)[0],
                                         intrinsics)
        return rel, conf

    @jax.jit
    def decode(variables, f_i, f_j, fit_i=None, fit_j=None, fine_i=None, fine_j=None,
               intrinsics=None, head_intrinsics=None):
        return net.apply(variables, f_i, f_j, fit_i, fit_j, fine_i, fine_j, intrinsics,
                         head_intrinsics, method=decode_pairs)

    return encode, decode


def predict_scene(variables, model_config, images, edges, *, num_images=None, image_batch=64,
                  edge_batch=256, feature_file=None, intrinsics=None, **averaging_kwargs):
    """Absolute rotations of a large scene from its view graph (paper Sec. 3.5).

    images: uint8 `[K, H, W, 3]` array, or a callable `k -> [H, W, 3]` uint8
        (then `num_images=K` is required), so that images can stay on disk;
        any one size, resized inside as in `make_predict_fn`.
    edges: int `[E, 2]`, edge (i, j) predicts `R_ij = R_j R_i^T`.
    Features of all K images are computed in batches of `image_batch` and
    kept on the host (numpy, or a memory-mapped `.npy` at `feature_file`; with
    `model.pair_fit` also the stride-2 features its matches are refined on, at
    `<feature_file stem>_fine.npy`, 60 x 80 x 16 float32 per 120 x 160 image, and with
    `model.fit_image_size` the fit's own features at `<stem>_fit.npy`); the pair
    head (and the fit) runs over `edge_batch` edges at a time. Last batches are
    padded, so each part compiles once per model config and batch size, and
    device memory does not grow with K or E. The averaging is `sparse_cara`
    with the model's own CARA options (`CaraOptions.from_model_config`: T =
    `num_iterations`, as in the dense path); `averaging_kwargs` override them
    or set `cg_tol` and `cg_maxiter`. intrinsics: `[K, 3, 3]` K of the images in their
    pixels, as for `make_predict_fn` (read by `pair_fit` and `match_intrinsics`).

    Returns numpy `(rotations [K, 3, 3], relative_rotations [E, 3, 3],
    confidences [E], ok)`.
    """
    options = CaraOptions.from_model_config(model_config)
    encode, decode = _jitted_scene_parts(model_config.to_json(sort_keys=True))
    if callable(images):
        if num_images is None:
            raise ValueError("num_images is required when images is a callable")
        load, k = images, num_images
    else:
        load, k = (lambda index: images[index]), len(images)
    edges = np.asarray(edges, np.int32).reshape(-1, 2)
    variables = jax.device_put(variables)
    head_k = None
    if intrinsics is not None:
        check_intrinsics(intrinsics, (k,), model_config)
        images_hw = np.shape(load(0))[:2]
        head_k = np.asarray(to_model_intrinsics(intrinsics, images_hw, model_config))
        intrinsics = np.asarray(to_model_intrinsics(intrinsics, images_hw, model_config,
                                                    fit_input_size(model_config)))

    files = (feature_file,) + ((None,) * 2 if feature_file is None else tuple(
        pathlib.Path(feature_file).with_name(f"{pathlib.Path(feature_file).stem}_{kind}.npy")
        for kind in ("fit", "fine")))
    stores = None  # features, the fit's features, fine features (None where absent)
    for start in range(0, k, image_batch):
        stop = min(start + image_batch, k)
        batch = np.stack([np.asarray(load(index), np.uint8) for index in range(start, stop)])
        parts = jax.device_get(encode(variables, _padded(batch, image_batch)))
        if stores is None:
            stores = [None if x is None else _host_array((k, *x.shape[1:]), x.dtype, file)
                      for x, file in zip(parts, files, strict=True)]
        for store, x in zip(stores, parts, strict=True):
            if store is not None:
                store[start:stop] = x[:stop - start]

    rel = np.empty((len(edges), 3, 3), np.float32)
    conf = np.empty((len(edges),), np.float32)
    for start in range(0, len(edges), edge_batch):
        chunk = _padded(edges[start:start + edge_batch], edge_batch)
        pair_k, head_pair_k = ((None, None) if intrinsics is None else tuple(
            (x[chunk[:, 0]], x[chunk[:, 1]]) for x in (intrinsics, head_k)))
        r, c = decode(variables, *(None if x is None else x[chunk[:, side]]
                                   for x in stores for side in (0, 1)), intrinsics=pair_k,
                      head_intrinsics=head_pair_k)
        stop = min(start + edge_batch, len(edges))
        rel[start:stop] = np.asarray(r)[:stop - start]
        conf[start:stop] = np.asarray(c)[:stop - start]

    result = sparse_cara(edges[:, 0], edges[:, 1], rel, conf, k, options, **averaging_kwargs)
    return np.asarray(result.rotations), rel, conf, bool(result.ok)
