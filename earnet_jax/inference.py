"""Inference API: jitted predictor for image sets, checkpoint loading, large scenes.

Checkpoint layout (as written by training, `checkpointing.export_variables`):
an orbax CheckpointManager directory whose item "state" holds
`{"params", "batch_stats"}`, with `config.json` (the run config, model
settings under "model") in that directory or its parent.
"""

import functools
import json
import pathlib
from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from earnet_jax import checkpointing
from earnet_jax import model as model_lib
from earnet_jax.normalization import normalize_images
from earnet_jax.pairs import pairs_to_dense
from earnet_jax.sparse_averaging import sparse_cara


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


@functools.lru_cache(maxsize=16)
def _jitted_predict(model_config_json):
    """One jitted predictor per model config, so that loading again does not recompile."""
    net = model_lib.build_model(_model_config_from(json.loads(model_config_json)))

    @jax.jit
    def predict(variables, images_uint8):
        n = images_uint8.shape[1]
        out = net.apply(variables, normalize_images(images_uint8), train=False)
        rel = pairs_to_dense(out.relative_rotations, n, feature_ndim=2, transpose_fn=_transpose)
        rel = rel + jnp.eye(n)[:, :, None, None] * jnp.eye(3)  # diagonal was zero
        conf = pairs_to_dense(out.confidences, n)
        return Prediction(out.rotations, rel, conf, out.ok)

    return predict


def make_predict_fn(variables, model_config):
    """`predict(images_uint8 [B, N, H, W, 3]) -> Prediction`, jitted.

    H, W must be the image size the variables were trained at (the PFA's
    input width is (H/16)(W/16)). The variables are passed as a jit argument,
    not baked in as constants, so compilation stays fast for large models.
    """
    predict = _jitted_predict(model_config.to_json(sort_keys=True))
    return functools.partial(predict, jax.device_put(variables))


def _model_config_from(config):
    """Model ConfigDict from a run config (key "model") or a bare model config,
    defaults filled in; JSON lists become tuples again."""
    data = config.to_dict() if isinstance(config, ml_collections.ConfigDict) else dict(config)
    data = data.get("model", data)
    cfg = model_lib.default_model_config()
    for key, value in data.items():
        cfg[key] = tuple(value) if isinstance(value, list) else value
    return cfg


def load_variables_and_config(checkpoint_dir):
    """`({"params", "batch_stats"}, model_config)` of the latest step in `checkpoint_dir`."""
    directory = pathlib.Path(checkpoint_dir)
    for candidate in (directory, directory.parent):
        if (candidate / checkpointing.CONFIG_FILE).is_file():
            config = checkpointing.read_config(candidate)
            break
    else:
        raise FileNotFoundError(
            f"no {checkpointing.CONFIG_FILE} in {directory} or {directory.parent}")
    variables = checkpointing.load_variables(directory)
    variables = {k: variables[k] for k in ("params", "batch_stats")}
    return variables, _model_config_from(config)


def load_predictor(checkpoint_dir):
    """Jitted `predict(images_uint8 [B, N, H, W, 3]) -> Prediction` from a checkpoint."""
    variables, model_config = load_variables_and_config(checkpoint_dir)
    return make_predict_fn(variables, model_config)


def save_inference_checkpoint(directory, variables, model_config, step=0):
    """Writes `variables` and `{"model": model_config}` in the layout `load_predictor` reads."""
    config = ml_collections.ConfigDict({"model": model_config.to_dict()})
    variables = {k: variables[k] for k in ("params", "batch_stats")}
    checkpointing.export_variables(directory, variables, config, step)


def _padded(x, size):
    """Pads axis 0 of a numpy array to `size` by repeating its first row."""
    if len(x) == size:
        return x
    return np.concatenate([x, np.repeat(x[:1], size - len(x), axis=0)])


def predict_scene(variables, model_config, images, edges, *, num_images=None, image_batch=64,
                  edge_batch=256, feature_file=None, **averaging_kwargs):
    """Absolute rotations of a large scene from its view graph (paper Sec. 3.5).

    images: uint8 `[K, H, W, 3]` array, or a callable `k -> [H, W, 3]` uint8
        (then `num_images=K` is required), so that images can stay on disk.
    edges: int `[E, 2]`, edge (i, j) predicts `R_ij = R_j R_i^T`.
    Features of all K images are computed in batches of `image_batch` and
    kept on the host (numpy, or a memory-mapped `.npy` at `feature_file`);
    the pair head runs over `edge_batch` edges at a time. Last batches are
    padded, so each part compiles once and device memory does not grow with
    K or E. `averaging_kwargs` go to `sparse_cara`.

    Returns numpy `(rotations [K, 3, 3], relative_rotations [E, 3, 3],
    confidences [E], ok)`.
    """
    net = model_lib.build_model(model_config)
    if callable(images):
        if num_images is None:
            raise ValueError("num_images is required when images is a callable")
        load, k = images, num_images
    else:
        load, k = (lambda index: images[index]), len(images)
    edges = np.asarray(edges, np.int32).reshape(-1, 2)
    variables = jax.device_put(variables)

    @jax.jit
    def encode(variables, images_uint8):
        return net.apply(variables, normalize_images(images_uint8), method=model_lib.EARNet.encode)

    @jax.jit
    def decode(variables, f_i, f_j):
        _, rel, conf = net.apply(variables, f_i, f_j, method=model_lib.EARNet.decode_pairs)
        return rel, conf

    features = None
    for start in range(0, k, image_batch):
        stop = min(start + image_batch, k)
        batch = np.stack([np.asarray(load(index), np.uint8) for index in range(start, stop)])
        feats = np.asarray(encode(variables, _padded(batch, image_batch)))[:stop - start]
        if features is None:
            shape, dtype = (k, *feats.shape[1:]), feats.dtype
            features = (np.empty(shape, dtype) if feature_file is None else
                        np.lib.format.open_memmap(feature_file, "w+", dtype, shape))
        features[start:stop] = feats

    rel = np.empty((len(edges), 3, 3), np.float32)
    conf = np.empty((len(edges),), np.float32)
    for start in range(0, len(edges), edge_batch):
        chunk = _padded(edges[start:start + edge_batch], edge_batch)
        r, c = decode(variables, features[chunk[:, 0]], features[chunk[:, 1]])
        stop = min(start + edge_batch, len(edges))
        rel[start:stop] = np.asarray(r)[:stop - start]
        conf[start:stop] = np.asarray(c)[:stop - start]

    result = sparse_cara(edges[:, 0], edges[:, 1], rel, conf, k, **averaging_kwargs)
    return np.asarray(result.rotations), rel, conf, bool(result.ok)
