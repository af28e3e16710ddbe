"""Pair indexing of an N-image set: the P = N(N-1)/2 edges (i, j), i < j, row-major."""

import jax.numpy as jnp
import numpy as np


def pair_indices(num_images):
    """Edges of the complete graph, row-major: (0,1), (0,2), ..., (N-2,N-1).

    Returns two int32 numpy arrays `i, j` of shape `[P]`: static, so that they
    can index inside jitted code.
    """
    i, j = np.triu_indices(num_images, k=1)
    return i.astype(np.int32), j.astype(np.int32)


def num_pairs(num_images):
    return num_images * (num_images - 1) // 2


def pairs_to_dense(values, num_images, feature_ndim=0, transpose_fn=None):
    """Scatters per-pair values `[..., P, *F]` into `[..., N, N, *F]`.

    `feature_ndim` is len(F). Entry (i, j) holds the value of pair (i, j);
    entry (j, i) holds `transpose_fn(value)` (e.g. `R_ij^T` for rotations) or
    the same value. The diagonal is zero.
    """
    i, j = pair_indices(num_images)
    p_axis = values.ndim - 1 - feature_ndim
    batch_shape, feat_shape = values.shape[:p_axis], values.shape[p_axis + 1:]
    moved = jnp.moveaxis(values, p_axis, 0)  # [P, ..., *F]
    lower = moved if transpose_fn is None else transpose_fn(moved)
    dense = jnp.zeros((num_images, num_images, *batch_shape, *feat_shape), values.dtype)
    dense = dense.at[i, j].set(moved).at[j, i].set(lower)
    return jnp.moveaxis(dense, (0, 1), (p_axis, p_axis + 1))
