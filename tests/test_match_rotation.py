"""`models.match_rotation` against scipy's rotations and closed forms, and the residual
that `model.match_base` trains."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from earnet_jax import geometry, losses, training
from earnet_jax.models import earnet as model_lib
from earnet_jax.models import match_rotation


def test_kabsch_matches_scipy_align_vectors():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 30, 3))
    true = Rotation.random(2, random_state=1).as_matrix()
    y = np.einsum("mab,mkb->mka", true, x) + 0.05 * rng.normal(size=x.shape)
    weights = rng.uniform(0.1, 1.0, (2, 30))
    fitted = np.asarray(match_rotation.kabsch(jnp.asarray(x, jnp.float32),
                                              jnp.asarray(y, jnp.float32),
                                              jnp.asarray(weights, jnp.float32)))
    for m in range(2):
        expected, _ = Rotation.align_vectors(y[m], x[m], weights[m])
        np.testing.assert_allclose(fitted[m], expected.as_matrix(), atol=1e-4)


def test_mutual_matches_find_a_sub_cell_shift_of_a_quadratic_peak():
    # Correlation of first-map cell (a, b) with second-map cell (c, d): a bowl whose top
    # sits at (a + 0.3, b - 0.2); parabolas through three samples find it exactly.
    h, w, shift = 6, 8, np.array([0.3, -0.2])
    a, b, c, d = np.meshgrid(*(np.arange(n) for n in (h, w, h, w)), indexing="ij")
    q = -((c - a - shift[0]) ** 2 + (d - b - shift[1]) ** 2).reshape(1, h * w, h * w)
    cells, mutual = match_rotation.mutual_matches(jnp.asarray(q, jnp.float32), w)
    first = np.asarray(match_rotation.cell_grid(h, w))
    inside = np.zeros((h, w), bool)
    inside[1:-1, 1:-1] = True  # the parabola needs a neighbour on both sides
    inside = inside.ravel()
    np.testing.assert_allclose(np.asarray(cells)[0, inside] - first[inside],
                               np.broadcast_to(shift, (inside.sum(), 2)), atol=1e-5)
    assert np.asarray(mutual)[0, inside].all()


def _sphere_features(directions, frequencies, phases):
    """A smooth random field on the sphere: `[..., 3]` world directions -> `[..., C]`."""
    return np.cos(directions @ frequencies.T + phases)


@pytest.mark.parametrize("angles", [(6.0, -3.0, 4.0), (-12.0, 2.0, -8.0)])
def test_fitted_rotation_recovers_a_camera_that_only_rotates(angles):
    # Each camera's features are those of the world directions its cells look along, so
    # the mutual matches of the two maps are the rotation's: the fit must find it to
    # within a fraction of a cell (a 15 x 20 map at focal 0.95 widths: 3 deg a cell).
    h, w, focal = 15, 20, 0.95
    rng = np.random.default_rng(0)
    frequencies, phases = rng.normal(scale=6.0, size=(64, 3)), rng.uniform(0, 6.3, 64)
    true = Rotation.from_euler("YXZ", angles, degrees=True).as_matrix()  # R_ij, R_i = I
    rays = np.asarray(match_rotation.bearings(match_rotation.cell_grid(h, w), h, w, focal))
    f_i = _sphere_features(rays, frequencies, phases).reshape(1, h, w, 64)
    f_j = _sphere_features(rays @ true, frequencies, phases).reshape(1, h, w, 64)  # R_j^T b
    q = model_lib.correlation_volume(jnp.asarray(f_i, jnp.float32),
                                     jnp.asarray(f_j, jnp.float32), "cosine")
    fitted, support = match_rotation.fitted_rotations(q, w, focal)
    error = np.degrees(Rotation.from_matrix(np.asarray(fitted[0]) @ true.T).magnitude())
    assert error < 0.5, error
    assert np.degrees(Rotation.from_matrix(true).magnitude()) > 7
    assert 0.3 < float(support[0]) <= 1.0


def test_refined_matches_are_the_brute_force_window_peaks():
    # Random features, coarse matches anywhere: each fine cell's match is the best cosine
    # within one fine cell of where its coarse match puts it (numpy loops), parabola-placed.
    rng = np.random.default_rng(0)
    h, w, r, c = 3, 4, 2, 5
    f = rng.normal(size=(2, 1, h * r, w * r, c))
    f /= np.linalg.norm(f, axis=-1, keepdims=True)
    second = rng.uniform(0, [h, w], (1, h * w, 2))
    first, matched, valid = (np.asarray(a) for a in match_rotation.refined_matches(
        jnp.asarray(second, jnp.float32), *(jnp.asarray(x, jnp.float32) for x in f),
        radius=1))
    coarse = np.asarray(match_rotation.cell_grid(h, w))
    for k in range(h * w * r * r):
        cell = coarse[k // (r * r)]
        child = np.array(divmod(k % (r * r), r))
        np.testing.assert_array_equal(first[k], np.floor(cell) * r + child + 0.5)
        centre = np.floor(first[k] + (second[0, k // (r * r)] - cell) * r).astype(int)
        q = np.full((3, 3), -2.0)
        for dy in range(3):
            for dx in range(3):
                y, x = centre + (dy - 1, dx - 1)
                if 0 <= y < h * r and 0 <= x < w * r:
                    q[dy, dx] = f[0, 0, int(first[k, 0]), int(first[k, 1])] @ f[1, 0, y, x]
        by, bx = np.unravel_index(np.argmax(q), q.shape)
        offset = []
        for before, after, inside in ((q[by - 1, bx] if by else 0, q[by + 1, bx] if by < 2 else 0,
                                       0 < by < 2),
                                      (q[by, bx - 1] if bx else 0, q[by, bx + 1] if bx < 2 else 0,
                                       0 < bx < 2)):
            curvature = before - 2 * q[by, bx] + after
            offset.append(np.clip(0.5 * (before - after) / curvature, -0.5, 0.5)
                          if inside and abs(curvature) > 1e-9 else 0.0)
        np.testing.assert_allclose(matched[0, k], centre + (by - 1, bx - 1) + 0.5 +
                                   np.array(offset), atol=1e-4)
        assert valid[0, k] == (q[by, bx] > -2)


def test_refined_matches_land_where_the_rotation_sends_each_fine_cell():
    # Features of the world directions each cell looks along, at stride 8 and 2 of a
    # camera that only rotates: each refined match must sit where R sends its fine cell
    # (closed form), to a fraction of a fine cell. Radius 2: the coarse parabola's error
    # reaches a fine cell here.
    h, w, r, focal = 15, 20, 4, 0.95
    rng = np.random.default_rng(1)
    frequencies, phases = rng.normal(scale=6.0, size=(64, 3)), rng.uniform(0, 6.3, 64)
    true = Rotation.from_euler("YXZ", (6.0, -3.0, 4.0), degrees=True).as_matrix()

    def maps(rows, cols):
        rays = np.asarray(match_rotation.bearings(match_rotation.cell_grid(rows, cols),
                                                  rows, cols, focal))
        return [jnp.asarray(_sphere_features(b, frequencies, phases).reshape(1, rows, cols, 64),
                            jnp.float32) for b in (rays, rays @ true)]

    q = model_lib.correlation_volume(*maps(h, w), "cosine").reshape(1, h * w, h * w)
    second, mutual = match_rotation.mutual_matches(q, w)
    fine = [x / jnp.linalg.norm(x, axis=-1, keepdims=True) for x in maps(h * r, w * r)]
    first, matched, valid = (np.asarray(a) for a in
                             match_rotation.refined_matches(second, *fine, radius=2))
    rays = np.asarray(match_rotation.bearings(jnp.asarray(first), h * r, w * r, focal)) @ true.T
    expected = focal * w * r * rays[:, 1::-1] / rays[:, 2:] + np.array([h, w]) * r / 2
    keep = (np.repeat(np.asarray(mutual)[0], r * r) & valid[0]
            & (expected > 1).all(-1) & (expected < np.array([h, w]) * r - 1).all(-1))
    error = np.linalg.norm(matched[0] - expected, axis=-1)[keep]
    assert keep.sum() > 0.5 * keep.size and np.quantile(error, 0.95) < 0.25, (
        keep.sum(), np.quantile(error, 0.95))


def test_fitted_rotation_without_matches_is_the_identity():
    # Constant features: every cell's best match is the first cell, one mutual match.
    f = jnp.ones((2, 15, 20, 8), jnp.float32)
    fitted, support = match_rotation.fitted_rotations(
        model_lib.correlation_volume(f, f, "cosine"), 20, 0.95)
    np.testing.assert_array_equal(np.asarray(fitted), np.broadcast_to(np.eye(3), (2, 3, 3)))
    np.testing.assert_array_equal(np.asarray(support), 0.0)


def _tiny_match_base_config():
    config = model_lib.default_model_config()
    config.update(widths=(4, 8, 16), feature_stride=8, pfa_width=16,
                  rotation_hidden=16, confidence_hidden=(8,), num_bins=36,
                  correlation_layout="displacements", max_displacement=(2, 3),
                  match_base=True, layers="flax")
    return config


def test_match_base_rotations_and_pretraining_targets_are_residuals_on_the_fit():
    model = model_lib.build_model(_tiny_match_base_config())
    images = jax.random.uniform(jax.random.PRNGKey(1), (2, 2, 48, 64, 3)) * 255
    rotations = jnp.asarray(Rotation.random(4, random_state=2).as_matrix().reshape(2, 2, 3, 3),
                            jnp.float32)
    # Initialising compiles threefry initialisers: XLA:CPU's cheapest backend
    # optimisation compiles them in ~1 s instead of ~15 s (the values: last-ulp alike).
    variables = model_lib.init_variables(model, jax.random.PRNGKey(0), 2, (48, 64),
                                         {"xla_backend_optimization_level": 0})

    @jax.jit  # one compile for every output the test reads
    def run(variables):
        out = model.apply(variables, images, train=False, use_averaging=False)
        feats = model.apply(variables, images.reshape(4, 48, 64, 3),
                            method=model_lib.EARNet.encode).reshape(2, 2, 6, 8, -1)
        fit, _ = match_rotation.fitted_rotations(
            model_lib.correlation_volume(feats[:, 0], feats[:, 1], "cosine"), 8, 0.95)
        loss, _ = training.stage_loss(model, training.PRETRAIN, variables["params"],
                                      variables["batch_stats"],
                                      dict(images=images, rotations=rotations),
                                      jax.random.PRNGKey(3))
        train_out, _ = model.apply(variables, images, train=True, use_averaging=False,
                                   mutable=["batch_stats"])
        return out, fit, loss, train_out

    out, fit, loss, train_out = run(variables)
    np.testing.assert_allclose(np.asarray(out.base_rotations[:, 0]), np.asarray(fit),
                               atol=1e-5)
    angles = geometry.expected_angle(out.euler_logits)
    np.testing.assert_allclose(np.asarray(out.relative_rotations),
                               np.asarray(geometry.euler_to_matrix(angles) @ fit[:, None]),
                               atol=1e-5)
    # Pretraining's cross-entropy is on the Euler bins of R_ij base^T.
    rel = np.einsum("bnij,bnkj->bnik", rotations[:, 1:], rotations[:, :1])  # R_j R_i^T
    residual = rel @ np.swapaxes(np.asarray(train_out.base_rotations), -1, -2)
    expected = losses.euler_cross_entropy(train_out.euler_logits, jnp.asarray(residual))
    np.testing.assert_allclose(float(loss), float(jnp.mean(expected)), rtol=1e-5)
