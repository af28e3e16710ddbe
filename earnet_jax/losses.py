"""Training losses: Euler-bin cross-entropy (paper Eq. 8), gauge-aligned rotation loss (Eq. 10)."""

import jax.numpy as jnp
import optax

from earnet_jax import geometry
from earnet_jax.view_pairs import pair_indices


def relative_targets(rotations):
    """Ground-truth relative rotations of all pairs, `R_ij = R_j R_i^T`.

    `[..., N, 3, 3]` world-to-camera -> `[..., P, 3, 3]`, pairs row-major (pairs.pair_indices).
    """
    i, j = pair_indices(rotations.shape[-3])
    return geometry.relative_rotations(rotations, i, j)


def euler_cross_entropy(euler_logits, relative_gt):
    """Paper Eq. 8: sum over (yaw, pitch, roll) of the cross-entropy against one-hot bins.

    euler_logits: `[..., 3, K]`; relative_gt: `[..., 3, 3]`. Returns `[...]`.
    """
    angles = geometry.matrix_to_euler(relative_gt)  # [..., 3]
    labels = geometry.angle_to_bin(angles, euler_logits.shape[-1])
    ce = optax.softmax_cross_entropy_with_integer_labels(euler_logits.astype(jnp.float32), labels)
    return jnp.sum(ce, -1)


def _safe_norm(x, axis):
    """Euclidean norm whose gradient is 0 (not NaN) where `x` is exactly 0."""
    sq = jnp.sum(x * x, axis)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def alignment_loss(pred, gt):
    """Paper Eq. 10: `mean_i ||R_i S* - R^_i||_F` with `S*` from Eq. 9 (geometry.align_rotations).

    pred, gt: `[..., N, 3, 3]` world-to-camera rotations. Returns `[...]`. The
    gradient is finite when the prediction equals the ground truth exactly.
    """
    s = geometry.align_rotations(pred, gt)
    diff = pred @ s[..., None, :, :] - gt
    return jnp.mean(_safe_norm(diff.reshape(*diff.shape[:-2], 9), -1), -1)


def masked_mean(values, mask):
    """Mean of `values [B]` over entries where `mask [B]` is True (0 when none is)."""
    values = jnp.where(mask, values, 0.0)
    return jnp.sum(values) / jnp.maximum(jnp.sum(mask), 1)

