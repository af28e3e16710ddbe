"""Metrics against a scipy-Rotation reference."""

import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from earnet_jax.evaluation import metrics


def _reference_errors_deg(pred, gt):
    """scipy: S* = chordal mean of pred_i^T gt_i, error = angle of (pred_i S*)^T gt_i."""
    s = Rotation.from_matrix(np.swapaxes(pred, -1, -2) @ gt).mean()
    return (Rotation.from_matrix(pred) * s).inv().__mul__(Rotation.from_matrix(gt)).magnitude()


def test_rotation_errors_match_scipy():
    rng = np.random.default_rng(0)
    gt = Rotation.random(2 * 7, random_state=rng).as_matrix().reshape(2, 7, 3, 3)
    gauge = Rotation.random(random_state=rng).as_matrix()
    noise = Rotation.from_rotvec(rng.normal(0, 0.1, (14, 3))).as_matrix().reshape(2, 7, 3, 3)
    pred = gt @ noise @ gauge.T  # a different gauge per set is removed by the alignment
    got = np.asarray(metrics.rotation_errors_deg(jnp.asarray(pred), jnp.asarray(gt)))
    assert got.shape == (2, 7)
    for b in range(2):
        np.testing.assert_allclose(got[b], np.degrees(_reference_errors_deg(pred[b], gt[b])),
                                   atol=2e-3)
    exact = np.asarray(metrics.rotation_errors_deg(jnp.asarray(gt @ gauge), jnp.asarray(gt)))
    assert np.all(exact < 1e-2)


def test_accumulator_counts_failures_and_excludes_their_errors():
    acc = metrics.ErrorAccumulator()
    acc.add(np.array([[1.0, 2.0, 30.0], [4.0, np.nan, 1.0]]), np.array([True, True]))
    acc.add(np.array([[5.0, 5.0, 5.0], [100.0, 100.0, 100.0]]), np.array([True, False]))
    s = acc.summary()
    kept = np.array([1.0, 2.0, 30.0, 5.0, 5.0, 5.0])
    assert s["ns"] == 2 and s["nt"] == 4
    np.testing.assert_allclose(s["mean"], kept.mean())
    np.testing.assert_allclose(s["median"], np.median(kept))
    np.testing.assert_allclose(s["acc10"], 5 / 6)
    empty = metrics.ErrorAccumulator().summary()
    assert empty["nt"] == 0 and np.isnan(empty["mean"])
