"""Losses: Euler-bin cross-entropy (Eq. 8) and the gauge-aligned rotation loss (Eq. 10)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from earnet_jax import geometry, losses


def test_relative_targets_order_and_convention():
    r = geometry.random_rotations(jax.random.PRNGKey(0), (2, 4))
    rel = losses.relative_targets(r)  # pairs (0,1), (0,2), (0,3), (1,2), ...
    assert rel.shape == (2, 6, 3, 3)
    np.testing.assert_allclose(rel[:, 3], r[:, 2] @ r[:, 1].swapaxes(-1, -2), atol=1e-6)


def test_cross_entropy_sums_three_angles_against_one_hot_bins():
    angles = jnp.array([[0.3, -0.2, 1.0]])  # yaw, pitch, roll
    rel = geometry.euler_to_matrix(angles)
    logits = jax.random.normal(jax.random.PRNGKey(1), (1, 3, 360))
    labels = geometry.angle_to_bin(angles)
    expected = sum(optax.softmax_cross_entropy_with_integer_labels(logits[:, k], labels[:, k])
                   for k in range(3))
    np.testing.assert_allclose(losses.euler_cross_entropy(logits, rel), expected, rtol=1e-5)
    peaked = 50.0 * jax.nn.one_hot(labels, 360)
    assert float(losses.euler_cross_entropy(peaked, rel)[0]) < 1e-3


def test_alignment_loss_is_gauge_invariant_and_zero_at_truth():
    key1, key2, key3 = jax.random.split(jax.random.PRNGKey(2), 3)
    gt = geometry.random_rotations(key1, (3, 7))
    gauge = geometry.random_rotations(key2, (3,))
    pred = gt @ gauge[:, None].swapaxes(-1, -2)
    np.testing.assert_allclose(losses.alignment_loss(pred, gt), 0.0, atol=1e-5)
    noisy = geometry.exp_so3(0.1 * jax.random.normal(key3, (3, 7, 3))) @ gt
    assert np.all(np.asarray(losses.alignment_loss(noisy, gt)) > 0.01)
    np.testing.assert_allclose(losses.alignment_loss(noisy @ gauge[:, None], gt),
                               losses.alignment_loss(noisy, gt), rtol=1e-4)


def test_alignment_loss_gradient_finite_at_exact_match():
    gt = geometry.random_rotations(jax.random.PRNGKey(3), (7,))
    grad = jax.grad(lambda p: losses.alignment_loss(p, gt))(gt)
    assert np.all(np.isfinite(np.asarray(grad)))


def test_masked_mean_ignores_failed_sets():
    values = jnp.array([1.0, 3.0, jnp.nan])
    mask = jnp.array([True, True, False])
    assert float(losses.masked_mean(values, mask)) == 2.0
    assert float(losses.masked_mean(values, jnp.zeros(3, bool))) == 0.0
