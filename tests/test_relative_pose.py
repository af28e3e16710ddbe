"""relative_pose: the translation-direction search against poses of known scenes."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from earnet_jax import geometry
from earnet_jax.models import relative_pose

FOCAL = 150.0  # pixels, a 160 x 120 image


def _scene(rng, rotation, t, count=600, noise=0.3, outliers=0.3):
    """Matched unit rays `[K, 3]` x 2 of random points 1.5-5 units in front of camera i,
    seen by camera j at `x_j = R x_i + t` with pixel noise and a share of random
    matches; and the outlier mask."""
    px = np.stack([rng.uniform(-80, 80, count), rng.uniform(-60, 60, count)], -1)
    points = np.concatenate([px / FOCAL, np.ones((count, 1))], -1) * rng.uniform(
        1.5, 5, count)[:, None]
    moved = points @ rotation.T + t
    px_j = moved[:, :2] / moved[:, 2:] * FOCAL + rng.normal(size=(count, 2)) * noise
    bad = rng.random(count) < outliers
    px_j[bad] = np.stack([rng.uniform(-80, 80, bad.sum()), rng.uniform(-60, 60, bad.sum())], -1)

    def rays(p):
        r = np.concatenate([p / FOCAL, np.ones((count, 1))], -1)
        return r / np.linalg.norm(r, axis=-1, keepdims=True)

    return rays(px), rays(px_j), bad


def _angle_deg(a, b):
    return np.degrees(Rotation.from_matrix(np.asarray(a, np.float64).T @ b).magnitude())


_FIT = jax.jit(jax.vmap(relative_pose.epipolar_rotation, in_axes=(0, 0, 0, 0, None)))


def _cv2_rotation(b_i, b_j):
    """cv2's five-point RANSAC (1 px) and pose recovery on the same matches."""
    k = np.array([[FOCAL, 0, 0], [0, FOCAL, 0], [0, 0, 1]])
    p_i, p_j = (b[:, :2] / b[:, 2:] * FOCAL for b in (b_i, b_j))
    essential, inliers = cv2.findEssentialMat(p_i, p_j, k, method=cv2.RANSAC, prob=0.999,
                                              threshold=1.0)
    return cv2.recoverPose(essential[:3], p_i, p_j, k, mask=inliers)[1]


@pytest.mark.parametrize("baseline", [0.0, 0.05, 0.3, 1.0])
def test_recovers_rotation_of_known_scenes(baseline):
    """Random poses (8 deg rotations, translations of `baseline` against depths 1.5-5,
    30 % random matches, 0.3 px noise), each started 4-10 deg off: every rotation within
    1.2 deg of the truth, their median within 0.5 deg and no more than 0.15 deg above cv2's
    five-point RANSAC on the same matches; with a translation the direction within 5 deg."""
    rng = np.random.default_rng(int(baseline * 100))
    rays_i, rays_j, rotations, directions, starts = [], [], [], [], []
    for _ in range(8):
        rotation = Rotation.from_rotvec(rng.normal(size=3) * np.radians(8 / 3**0.5)).as_matrix()
        t = rng.normal(size=3)
        t = t / np.linalg.norm(t) * baseline
        b_i, b_j, _ = _scene(rng, rotation, t)
        off = rng.normal(size=3)
        off = off / np.linalg.norm(off) * np.radians(rng.uniform(4, 10))
        rays_i.append(b_i)
        rays_j.append(b_j)
        rotations.append(rotation)
        directions.append(t / max(baseline, 1e-12))
        starts.append(Rotation.from_rotvec(off).as_matrix() @ rotation)
    r, d, inliers = _FIT(*(jnp.asarray(np.array(a), jnp.float32) for a in (
        rays_i, rays_j, np.ones((8, 600)), starts)), FOCAL)
    errors = [_angle_deg(a, b) for a, b in zip(np.asarray(r), rotations, strict=True)]
    reference = [_angle_deg(_cv2_rotation(a, b), c)
                 for a, b, c in zip(rays_i, rays_j, rotations, strict=True)]
    assert max(errors) < 1.2 and np.median(errors) < 0.5, errors
    assert np.median(errors) <= np.median(reference) + 0.15, (errors, reference)
    assert np.all(np.asarray(inliers) > 300)  # of ~420 true matches
    if baseline >= 0.3:
        cosines = np.abs(np.sum(np.asarray(d) * np.array(directions), -1))
        assert np.all(cosines > np.cos(np.radians(5))), cosines


def test_fitted_rotations_inlier_shares_of_known_matches():
    """`fitted_rotations` on stride-2 cell matches of known scenes (0.3 px noise, a known
    share of random matches) gives each pair's share of true matches as its inlier share
    (within 0.03: a random match lies within 1 px of its epipolar line about 1 % of the
    time), the rotation within 0.5 deg; a pair with fewer than MIN_MATCHES valid matches
    keeps its start with share 0."""
    from earnet_jax.models import match_rotation

    rng = np.random.default_rng(7)
    h, w, width, focal = 60, 80, 160, 0.95  # a 120 x 160 image's stride-2 map
    first = np.asarray(match_rotation.cell_grid(h, w))
    px_i = (first[:, ::-1] - [w / 2, h / 2]) * (width / w)  # (x, y) pixels, centred
    f_px = focal * width
    seconds, valids, rotations, starts, shares = [], [], [], [], []
    for outliers in (0.1, 0.3, 0.5, 0.3):
        rotation = Rotation.from_rotvec(rng.normal(size=3) * np.radians(5)).as_matrix()
        t = rng.normal(size=3)
        points = np.concatenate([px_i / f_px, np.ones((h * w, 1))], -1) * rng.uniform(
            1.5, 5, h * w)[:, None]
        moved = points @ rotation.T + 0.3 * t / np.linalg.norm(t)
        px_j = moved[:, :2] / moved[:, 2:] * f_px + rng.normal(size=(h * w, 2)) * 0.3
        bad = rng.random(h * w) < outliers
        px_j[bad] = rng.uniform([-80, -60], [80, 60], (bad.sum(), 2))
        second = px_j[:, ::-1] / (width / w) + [h / 2, w / 2]
        valid = np.all((second >= 0) & (second <= [h, w]), -1)
        seconds.append(second)
        valids.append(valid)
        rotations.append(rotation)
        starts.append(Rotation.from_rotvec(rng.normal(size=3) * 0.05).as_matrix() @ rotation)
        shares.append(1 - bad[valid].mean())
    valids[-1][:] = False
    valids[-1][:match_rotation.MIN_MATCHES - 1] = True
    fitted, got = relative_pose.fitted_rotations(
        *(jnp.asarray(np.array(a), jnp.float32) for a in (first, seconds)),
        jnp.asarray(np.array(valids)), jnp.asarray(np.array(starts), jnp.float32), (h, w),
        focal, width, max_matches=h * w)
    fitted, got = np.asarray(fitted), np.asarray(got)
    np.testing.assert_allclose(got[:3], shares[:3], atol=0.03)
    assert max(_angle_deg(a, b) for a, b in zip(fitted[:3], rotations, strict=False)) < 0.5
    assert got[3] == 0
    np.testing.assert_allclose(fitted[3], starts[3], atol=1e-6)


def test_sampson_distance_and_gradients():
    """The Sampson distance against the textbook formula on the pixel coordinates of
    E's epipolar lines, and its gradients against autodiff of the residual."""
    rng = np.random.default_rng(3)
    rotation = Rotation.from_rotvec([0.05, -0.1, 0.02]).as_matrix()
    t = np.array([0.6, -0.2, 0.3]) / np.linalg.norm([0.6, -0.2, 0.3])
    b_i, b_j, _ = _scene(rng, rotation, 0.5 * t, count=50, noise=2.0, outliers=0.0)
    r, grad_w, grad_t = relative_pose.sampson_pixels(
        jnp.asarray(rotation, jnp.float32), jnp.asarray(t, jnp.float32),
        jnp.asarray(b_i, jnp.float32), jnp.asarray(b_j, jnp.float32), FOCAL)
    # Textbook: d = x_j^T F x_i / sqrt((F x_i)_1^2 + (F x_i)_2^2 + (F^T x_j)_1^2 + ...) on
    # pixel coordinates, F = K^-T E K^-1 with E = [t]x R.
    k = np.array([[FOCAL, 0, 0], [0, FOCAL, 0], [0, 0, 1]])
    skew = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    e = skew @ rotation
    f = np.linalg.inv(k).T @ e @ np.linalg.inv(k)
    p_i = (b_i / b_i[:, 2:]) @ k.T
    p_j = (b_j / b_j[:, 2:]) @ k.T
    fx, ftx = p_i @ f.T, p_j @ f
    want = np.sum(p_j * fx, -1) / np.sqrt(fx[:, 0]**2 + fx[:, 1]**2 + ftx[:, 0]**2 + ftx[:, 1]**2)
    np.testing.assert_allclose(np.asarray(r), want, rtol=1e-3, atol=1e-4)

    def residual(w, tt):
        g = jnp.einsum("ab,kb->ka", geometry.exp_so3(w) @ jnp.asarray(rotation), b_i)
        return jnp.einsum("a,ka->k", tt, jnp.cross(g, b_j))

    with jax.enable_x64(True):
        zero, tt = jnp.zeros(3, jnp.float64), jnp.asarray(t, jnp.float64)
        dw, dt = jax.jacfwd(residual, argnums=(0, 1))(zero, tt)
        scale = np.asarray(r) / np.asarray(residual(zero, tt))  # pixels per residual
    np.testing.assert_allclose(np.asarray(grad_w), np.asarray(dw) * scale[:, None], rtol=1e-3,
                               atol=1e-3)
    np.testing.assert_allclose(np.asarray(grad_t), np.asarray(dt) * scale[:, None], rtol=1e-3,
                               atol=1e-3)
