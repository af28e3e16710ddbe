"""Dense CARA against independent references (numpy lstsq of the paper's B, W; scipy)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from earnet_jax import geometry
from earnet_jax import view_pairs as pairs
from earnet_jax.averaging import dense as averaging
from earnet_jax.averaging import sparse as sparse_averaging


def _scene(seed, n, noise_deg=0.0, batch=()):
    """Ground truth `[*batch, N, 3, 3]` and relative rotations with rotvec noise N(0, s^2 I)."""
    rng = np.random.default_rng(seed)
    gt = Rotation.random(int(np.prod(batch)) * n, random_state=rng).as_matrix()
    gt = gt.reshape(*batch, n, 3, 3)
    i, j = pairs.pair_indices(n)
    rel = gt[..., j, :, :] @ np.swapaxes(gt[..., i, :, :], -1, -2)
    noise = Rotation.from_rotvec(rng.normal(0, np.radians(noise_deg), (rel.size // 9, 3)))
    rel = noise.as_matrix().reshape(rel.shape) @ rel
    return gt, rel, rng


def _errors_deg(pred, gt):
    """Per-camera error after chordal alignment, via scipy. `[N, 3, 3] x 2 -> [N]`."""
    s = Rotation.from_matrix(np.swapaxes(pred, -1, -2) @ gt).mean().as_matrix()
    return Rotation.from_matrix(np.swapaxes(pred @ s, -1, -2) @ gt).magnitude() * 180 / np.pi


def _perturb(rotations, rng, deg):
    """`R_i exp(w_i)`, w_i ~ N(0, deg^2 I)."""
    w = Rotation.from_rotvec(rng.normal(0, np.radians(deg), (rotations.shape[0], 3)))
    return rotations @ w.as_matrix()


@pytest.mark.parametrize("robust", [None, "gm"])
def test_one_cao_step_matches_stacked_least_squares(x64, robust):
    n = 5
    gt, rel, rng = _scene(0, n, noise_deg=3.0)
    conf = rng.uniform(0.1, 1.0, rel.shape[0])
    init = _perturb(gt, rng, 10.0)
    out = averaging.cara(jnp.asarray(rel), jnp.asarray(conf), init=jnp.asarray(init),
                         num_iterations=1, robust=robust, ridge=0.0).rotations

    i, j = pairs.pair_indices(n)
    db = Rotation.from_matrix(np.swapaxes(init[j], -1, -2) @ rel @ init[i]).as_rotvec()  # [P, 3]
    w = conf.copy()
    if robust == "gm":
        a_sq = np.radians(5.0) ** 2
        w *= (a_sq / (a_sq + np.sum(db**2, -1))) ** 2
    big_b = np.zeros((3 * len(i), 3 * n))  # Eq. 6: -I at block i, +I at block j
    for e, (a, b) in enumerate(zip(i, j, strict=True)):
        big_b[3 * e:3 * e + 3, 3 * a:3 * a + 3] = -np.eye(3)
        big_b[3 * e:3 * e + 3, 3 * b:3 * b + 3] = np.eye(3)
    sqrt_w = np.sqrt(np.repeat(w, 3))  # Eq. 8, W = diag(c_e I_3)
    dv = np.linalg.lstsq(sqrt_w[:, None] * big_b, sqrt_w * db.ravel(), rcond=None)[0]
    # lstsq gives the minimum-norm (mean-free) update, the gauge cara fixes.
    expected = init @ Rotation.from_rotvec(dv.reshape(n, 3)).as_matrix()
    np.testing.assert_allclose(np.asarray(out), expected, atol=1e-9)


def _random_tree_start(gt, rel, rng):
    """Chains exact relative rotations along a random spanning tree (numpy)."""
    n = gt.shape[0]
    dense = {}
    for e, (a, b) in enumerate(zip(*pairs.pair_indices(n), strict=True)):
        dense[a, b], dense[b, a] = rel[e], rel[e].T
    order = rng.permutation(n)
    start = np.zeros_like(gt)
    start[order[0]] = np.eye(3)
    for k in range(1, n):
        v, p = order[k], order[rng.integers(k)]
        start[v] = dense[p, v] @ start[p]  # R_v = R_pv R_p
    return start


def test_exact_recovery_from_spanning_tree_starts(x64):
    n = 6
    gt, rel, rng = _scene(1, n)
    for _ in range(3):
        conf = rng.uniform(0, 1, rel.shape[0])
        res = averaging.cara(jnp.asarray(rel), jnp.asarray(conf))
        assert bool(res.ok)
        assert _errors_deg(np.asarray(res.rotations), gt).max() < 1e-4
        start = _random_tree_start(gt, rel, rng)
        res = averaging.cara(jnp.asarray(rel), jnp.asarray(conf), init=jnp.asarray(start))
        assert _errors_deg(np.asarray(res.rotations), gt).max() < 1e-4
    # A start 20 deg off converges back to the exact solution.
    res = averaging.cara(jnp.asarray(rel), jnp.asarray(conf),
                         init=jnp.asarray(_perturb(gt, rng, 20.0)), num_iterations=8)
    assert _errors_deg(np.asarray(res.rotations), gt).max() < 1e-4


@pytest.mark.parametrize("robust", [None, pytest.param("cauchy", marks=pytest.mark.slow)])
def test_gradients(x64, robust):
    n = 4
    _, rel, rng = _scene(2, n, noise_deg=5.0)
    conf = jnp.asarray(rng.uniform(0.2, 1.0, rel.shape[0]))
    rel = jnp.asarray(rel)
    v = jnp.asarray(rng.normal(0, 0.05, (rel.shape[0], 3)))

    @jax.jit
    def f(v, conf):
        return averaging.cara(geometry.exp_so3(v) @ rel, conf, num_iterations=2,
                              robust=robust).rotations

    check_grads(f, (v, conf), order=1, modes=("fwd", "rev"))


def test_oracle_confidences_reject_outliers():
    n, sets, noise = 7, 64, 2.0
    gt, rel, rng = _scene(3, n, noise_deg=noise, batch=(sets,))
    p = rel.shape[1]
    outlier = np.zeros((sets, p), bool)
    for s in range(sets):
        outlier[s, rng.choice(p, int(0.3 * p), replace=False)] = True
    rel[outlier] = Rotation.random(int(outlier.sum()), random_state=rng).as_matrix()
    rel, oracle = jnp.asarray(rel, jnp.float32), jnp.asarray(~outlier, jnp.float32)
    errors = {}
    for weighting in ("confidence", "uniform"):
        res = averaging.cara(rel, oracle, weighting=weighting)
        errors[weighting] = np.concatenate(
            [_errors_deg(np.asarray(r, np.float64), g) for r, g in zip(res.rotations, gt,
                                                                         strict=True)])
    # Sets where the inliers do not connect every image cannot be recovered.
    assert errors["confidence"].mean() < 2 * noise
    assert errors["uniform"].mean() > 2 * noise


def test_degenerate_graphs_are_flagged_and_finite():
    n = 6
    _, rel, _ = _scene(4, n, noise_deg=2.0)
    i, j = pairs.pair_indices(n)
    cut = jnp.asarray(((i < 3) == (j < 3)).astype(np.float32))  # two triangles, no link
    rel = jnp.asarray(rel, jnp.float32)
    conf = jnp.stack([cut, jnp.zeros_like(cut)])
    for robust in (None, "gm"):
        res = averaging.cara(jnp.stack([rel, rel]), conf, robust=robust)
        assert not bool(jnp.any(res.ok))
        assert bool(jnp.all(jnp.isfinite(res.rotations)))
    assert bool(averaging.cara(rel, cut, weighting="uniform").ok)


def test_batch_shapes_random_init_and_classical():
    n = 5
    gt, rel, rng = _scene(5, n, noise_deg=1.0, batch=(2, 3))
    conf = jnp.asarray(rng.uniform(0.5, 1, rel.shape[:-2]), jnp.float32)
    res = averaging.cara(jnp.asarray(rel, jnp.float32), conf)
    assert res.rotations.shape == (2, 3, n, 3, 3) and res.ok.shape == (2, 3)
    res = averaging.cara(jnp.asarray(rel, jnp.float32), conf, init="random",
                         key=jax.random.key(0), num_iterations=10)
    assert bool(jnp.all(res.ok))
    with pytest.raises(ValueError):
        averaging.cara(jnp.asarray(rel), conf, init="random")
    # The classical averager on every complete graph of the batch.
    i, j = pairs.pair_indices(n)
    classical = [sparse_averaging.classical_robust_averaging_edges(i, j, r, np.ones(len(i)), n)
                 for r in rel.reshape(-1, len(i), 3, 3)]
    assert all(c.ok for c in classical)
    err = [_errors_deg(c.rotations, g) for c, g in zip(classical, gt.reshape(-1, n, 3, 3),
                                                         strict=True)]
    assert np.mean(err) < 2.0
