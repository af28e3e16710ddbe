"""SO(3) geometry against scipy's Rotation and finite differences."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads
from scipy.spatial.transform import Rotation

from earnet_jax import geometry


def _rotvecs(rng, n, angle=None):
    axes = rng.normal(size=(n, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0, math.pi, n) if angle is None else np.full(n, angle)
    return (axes * angles[:, None]).astype(np.float32)


@pytest.mark.parametrize("angle", [None, 1e-5, 1e-2, math.pi - 1e-3, math.pi - 0.05, math.pi])
def test_exp_log_match_scipy(angle):
    rng = np.random.default_rng(0)
    v = _rotvecs(rng, 64, angle)
    r = np.asarray(geometry.exp_so3(jnp.asarray(v)))
    np.testing.assert_allclose(r, Rotation.from_rotvec(v).as_matrix(), atol=2e-6)
    v_back = np.asarray(geometry.log_so3(jnp.asarray(r)))
    ref = Rotation.from_matrix(r.astype(np.float64)).as_rotvec()
    # At exactly pi the axis sign is ambiguous: compare the rotations they encode.
    np.testing.assert_allclose(
        Rotation.from_rotvec(v_back).as_matrix(), Rotation.from_rotvec(ref).as_matrix(), atol=1e-5
    )
    np.testing.assert_allclose(np.linalg.norm(v_back, axis=1), np.linalg.norm(ref, axis=1),
                               atol=1e-5)


def test_upper_atan2_matches_numpy():
    rng = np.random.default_rng(3)
    scale = np.exp(rng.uniform(-20, 5, (2, 4096)))
    y = np.abs(rng.normal(size=4096)) * scale[0]
    x = rng.normal(size=4096) * scale[1]
    # The axes, the diagonals and the reduction's edge tan(pi / 8).
    y = np.r_[y, 0, 0, 1, 1, 1, 1, math.sqrt(2) - 1, 0].astype(np.float32)
    x = np.r_[x, 1, -1, 0, 1, -1, 1e-30, 1, 0].astype(np.float32)
    ours = np.asarray(jax.jit(geometry.upper_atan2)(y, x), np.float64)
    ref = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    np.testing.assert_allclose(ours, ref, rtol=3e-7, atol=1e-7)
    assert np.isnan(geometry.upper_atan2(jnp.float32(np.nan), jnp.float32(1.0)))
    y, x = (jnp.asarray(v, jnp.float32) for v in (np.abs(rng.normal(size=64)) + 0.1,
                                                   rng.normal(size=64)))
    check_grads(geometry.upper_atan2, (y, x), order=1, modes=("rev",), atol=1e-2, rtol=1e-2)


def test_hat_vee():
    v = jnp.asarray(np.random.default_rng(1).normal(size=(5, 3)), jnp.float32)
    np.testing.assert_allclose(geometry.hat(v) @ jnp.ones(3), np.cross(v, np.ones(3)), atol=1e-6)
    np.testing.assert_allclose(geometry.vee(geometry.hat(v)), v, atol=1e-6)


@pytest.mark.parametrize("angle", [0.3, 1e-4, 0.0, math.pi - 0.02])
def test_exp_log_gradients(angle):
    rng = np.random.default_rng(2)
    v = jnp.asarray(_rotvecs(rng, 4, angle if angle > 0 else None) * (angle > 0), jnp.float32)
    check_grads(geometry.exp_so3, (v,), order=1, modes=("fwd", "rev"), atol=2e-2, rtol=2e-2)
    grads = jax.grad(lambda x: jnp.sum(geometry.log_so3(geometry.exp_so3(x)) ** 2))(v)
    assert np.all(np.isfinite(grads))
    if 0 < angle < 3.0:
        r = geometry.exp_so3(v)
        check_grads(geometry.log_so3, (r,), order=1, modes=("fwd", "rev"), atol=2e-2, rtol=2e-2)


def test_log_gradient_finite_at_identity_and_pi():
    eye = jnp.eye(3)
    flip = jnp.diag(jnp.array([1.0, -1.0, -1.0]))
    for r in (eye, flip):
        g = jax.grad(lambda m: jnp.sum(geometry.log_so3(m) ** 2))(r)
        assert np.all(np.isfinite(g))


def test_euler_matches_scipy():
    rng = np.random.default_rng(3)
    angles = np.stack([rng.uniform(-math.pi, math.pi, 100), rng.uniform(-1.5, 1.5, 100),
                       rng.uniform(-math.pi, math.pi, 100)], 1).astype(np.float32)
    r = np.asarray(geometry.euler_to_matrix(jnp.asarray(angles)))
    np.testing.assert_allclose(r, Rotation.from_euler("ZYX", angles).as_matrix(), atol=2e-6)
    back = np.asarray(geometry.matrix_to_euler(jnp.asarray(r)))
    np.testing.assert_allclose(back, Rotation.from_matrix(r).as_euler("ZYX"), atol=2e-5)


def test_bins_centred_on_zero_and_decoding():
    centers = np.asarray(geometry.bin_centers(360))
    assert centers[0] == pytest.approx(-math.pi + math.pi / 360)
    # Zero lies strictly inside a bin, not on an edge.
    k = int(geometry.angle_to_bin(jnp.array(0.0)))
    assert centers[k] - math.pi / 360 < 0 < centers[k] + math.pi / 360
    angles = jnp.array([-3.0, -0.7, 0.0, 0.01, 2.5, math.pi])
    bins = np.asarray(geometry.angle_to_bin(angles))
    expected = np.floor((np.mod(np.asarray(angles) + math.pi, 2 * math.pi)) / (2 * math.pi) * 360)
    np.testing.assert_array_equal(bins, np.clip(expected, 0, 359))
    # Sharp logits decode to the bin centre; a symmetric spread around -pi decodes
    # to ~0 with the plain expectation (the wrap-around the windowed decoding avoids).
    logits = 50.0 * jax.nn.one_hot(bins[:4], 360)
    np.testing.assert_allclose(geometry.expected_angle(logits), centers[bins[:4]], atol=1e-4)
    wrap = jnp.zeros(360).at[0].set(20.0).at[359].set(20.0)
    assert abs(float(geometry.expected_angle(wrap))) < 1e-3
    assert abs(abs(float(geometry.expected_angle(wrap, window=2))) - math.pi) < 1e-3


@pytest.mark.parametrize("peak", [100, 359])  # 359: the window wraps around +-pi
def test_windowed_decoding_ignores_the_tail_that_shrinks_the_expectation(peak):
    """Probabilities 0.6 / 0.2 on bins `peak` / `peak + 1` and a flat tail of 0.2:
    the window's closed form is about `c_peak + 0.25 w`; the paper's full expectation is
    about `0.6 c_peak + 0.2 c_peak+1`, pulled toward 0 by the tail."""
    num_bins, width = 360, 2 * math.pi / 360
    centers = np.asarray(geometry.bin_centers(num_bins), np.float64)
    probs = np.full(num_bins, 0.2 / (num_bins - 2))
    probs[peak], probs[(peak + 1) % num_bins] = 0.6, 0.2
    logits = jnp.log(jnp.asarray(probs, jnp.float32))
    # Window of 1: bins peak-1 .. peak+1, tail mass 0.2 / 358 on the first.
    tail = 0.2 / (num_bins - 2)
    shift = (0.2 - tail) / (0.8 + tail)
    expected = np.mod(centers[peak] + shift * width + math.pi, 2 * math.pi) - math.pi
    assert float(geometry.expected_angle(logits, window=1)) == pytest.approx(expected, abs=1e-5)
    if peak == 100:  # away from the wrap the plain expectation shrinks by the tail
        # The tail covers every centre but those two, whose sum is 0 over all bins.
        full = (0.6 - tail) * centers[peak] + (0.2 - tail) * centers[peak + 1]
        assert float(geometry.expected_angle(logits)) == pytest.approx(full, abs=1e-4)
        assert abs(full) < 0.85 * abs(expected)
    # Sharp logits decode to the bin centre with any window.
    one_hot = 50.0 * jax.nn.one_hot(peak, num_bins)
    assert float(geometry.expected_angle(one_hot, window=4)) == pytest.approx(
        centers[peak], abs=1e-5)


def test_projection_matches_scipy_nearest_rotation():
    rng = np.random.default_rng(4)
    r = Rotation.random(20, random_state=5).as_matrix()
    m = (r + 0.05 * rng.normal(size=r.shape)).astype(np.float32)
    proj = np.asarray(geometry.project_to_so3(jnp.asarray(m)))
    # Reference: polar factor via scipy's orthogonal Procrustes rule.
    u, _, vt = np.linalg.svd(m.astype(np.float64))
    d = np.sign(np.linalg.det(u @ vt))
    ref = u @ (np.eye(3) * np.stack([np.ones_like(d), np.ones_like(d), d], 1)[:, None]) @ vt
    np.testing.assert_allclose(proj, ref, atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(proj), 1.0, atol=1e-5)


def test_projection_gradient_finite_on_identical_rotations():
    r = jnp.asarray(Rotation.random(1, random_state=6).as_matrix()[0], jnp.float32)
    stack = jnp.stack([r] * 5)
    g = jax.grad(lambda s: jnp.sum(geometry.chordal_mean(s) * jnp.arange(9.0).reshape(3, 3)))(stack)
    assert np.all(np.isfinite(g))
    m = jnp.asarray(Rotation.random(1, random_state=7).as_matrix()[0] * 2.0
                    + 0.1 * np.random.default_rng(8).normal(size=(3, 3)), jnp.float32)
    check_grads(geometry.project_to_so3, (m,), order=1, modes=("fwd", "rev"), atol=1e-2, rtol=1e-2)


def test_chordal_mean_near_scipy_mean():
    base = Rotation.random(1, random_state=9)
    noise = Rotation.from_rotvec(np.random.default_rng(10).normal(scale=0.2, size=(30, 3)))
    rots = (base * noise).as_matrix().astype(np.float32)
    ref = Rotation.from_matrix(rots).mean().as_matrix()  # scipy: Markley's quaternion mean
    c = np.asarray(geometry.chordal_mean(jnp.asarray(rots)))
    assert np.degrees(Rotation.from_matrix(c.T @ ref).magnitude()) < 0.5


def test_alignment_recovers_gauge_and_has_safe_gradient():
    gt = jnp.asarray(Rotation.random(7, random_state=11).as_matrix(), jnp.float32)
    gauge = jnp.asarray(Rotation.random(1, random_state=12).as_matrix()[0], jnp.float32)
    pred = gt @ gauge.T
    s = geometry.align_rotations(pred, gt)
    np.testing.assert_allclose(s, gauge, atol=1e-5)
    assert float(jnp.max(geometry.aligned_errors(pred, gt))) < 1e-3
    # Gradient at an exact match (all R_i^T R^_i equal) must be finite.
    g = jax.grad(lambda p: jnp.sum((p @ geometry.align_rotations(p, gt) - gt) ** 2))(pred)
    assert np.all(np.isfinite(g))
    noisy = geometry.exp_so3(jnp.asarray(
        np.random.default_rng(13).normal(scale=0.1, size=(7, 3)), jnp.float32)) @ pred
    check_grads(lambda p: geometry.align_rotations(p, gt), (noisy,), order=1,
                modes=("fwd", "rev"), atol=1e-2, rtol=1e-2)


def test_geodesic_angle_matches_scipy():
    a = Rotation.random(50, random_state=14)
    b = Rotation.random(50, random_state=15)
    ang = geometry.geodesic_angle(jnp.asarray(a.as_matrix(), jnp.float32),
                                  jnp.asarray(b.as_matrix(), jnp.float32))
    np.testing.assert_allclose(ang, (a.inv() * b).magnitude(), atol=1e-5)
    g = jax.grad(lambda r: geometry.geodesic_angle(r, r))(jnp.eye(3))
    assert np.all(np.isfinite(g))


def test_relative_rotations_convention():
    r = Rotation.random(4, random_state=16).as_matrix().astype(np.float32)
    i, j = np.array([0, 1]), np.array([2, 3])
    rel = np.asarray(geometry.relative_rotations(jnp.asarray(r), i, j))
    np.testing.assert_allclose(rel[1], r[3] @ r[1].T, atol=1e-6)


def test_batched_and_vmapped():
    v = jnp.asarray(np.random.default_rng(17).normal(size=(2, 3, 3)), jnp.float32)
    direct = geometry.log_so3(geometry.exp_so3(v))
    mapped = jax.vmap(jax.vmap(lambda x: geometry.log_so3(geometry.exp_so3(x))))(v)
    np.testing.assert_allclose(direct, mapped, atol=1e-6)
    assert jax.jit(geometry.exp_so3)(v).shape == (2, 3, 3, 3)
