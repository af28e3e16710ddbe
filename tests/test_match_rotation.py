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


def test_fitted_rotation_reads_each_images_intrinsics():
    # The same rotating camera with a long lens (1.8 image widths) and an off-centre
    # principal point, each cell's ray from K^-1 of its pixel: with K the fit finds the
    # rotation, with the default centred camera of 0.95 widths it does not.
    (h, w), (height, width) = (15, 20), (120, 160)
    k = np.array([[1.8 * width, 0, 70.0], [0, 1.8 * width, 66.0], [0, 0, 1]])
    rng = np.random.default_rng(0)
    frequencies, phases = rng.normal(scale=12.0, size=(64, 3)), rng.uniform(0, 6.3, 64)
    true = Rotation.from_euler("YXZ", (4.0, -2.0, 3.0), degrees=True).as_matrix()
    y, x = np.meshgrid(np.arange(h) + 0.5, np.arange(w) + 0.5, indexing="ij")
    pixels = np.stack([x * width / w - 0.5, y * height / h - 0.5, np.ones_like(x)], -1)
    rays = pixels.reshape(-1, 3) @ np.linalg.inv(k).T
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    f_i = _sphere_features(rays, frequencies, phases).reshape(1, h, w, 64)
    f_j = _sphere_features(rays @ true, frequencies, phases).reshape(1, h, w, 64)
    q = model_lib.correlation_volume(jnp.asarray(f_i, jnp.float32),
                                     jnp.asarray(f_j, jnp.float32), "cosine")
    pair_k = (jnp.asarray(k[None], jnp.float32),) * 2
    errors = [np.degrees(Rotation.from_matrix(np.asarray(fitted[0]) @ true.T).magnitude())
              for fitted, _ in (match_rotation.fitted_rotations(q, w, 0.95, intrinsics=pair_k,
                                                                image_hw=(height, width)),
                                match_rotation.fitted_rotations(q, w, 0.95))]
    assert errors[0] < 0.3 < 1.0 < errors[1], errors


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
    _check_residual_on_the_fit(out, fit, loss, train_out, rotations)


def _check_residual_on_the_fit(out, fit, loss, train_out, rotations):
    """The head's rotations are its bins' residual on `fit`, and the pretraining loss is
    the cross-entropy of the bins of `R_ij base^T`."""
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


def test_match_base_reads_each_images_intrinsics_in_training_and_at_inference():
    """`match_intrinsics`: the base is the fit with each image's K (`head_intrinsics`, or
    `intrinsics` when the fit reads the head's images), in training steps too; the same
    model without the key ignores K."""
    config = _tiny_match_base_config()
    config.match_intrinsics = True
    model = model_lib.build_model(config)
    fixed = model_lib.build_model(_tiny_match_base_config())
    images = jax.random.uniform(jax.random.PRNGKey(1), (2, 2, 48, 64, 3)) * 255
    rotations = jnp.asarray(Rotation.random(4, random_state=2).as_matrix().reshape(2, 2, 3, 3),
                            jnp.float32)
    k = np.array([[[1.6 * 64, 0, 30.0], [0, 1.6 * 64, 25.0], [0, 0, 1]],
                  [[1.2 * 64, 0, 33.0], [0, 1.2 * 64, 22.0], [0, 0, 1]]])
    k = jnp.asarray(np.broadcast_to(k, (2, 2, 3, 3)), jnp.float32)  # a camera per image
    variables = model_lib.init_variables(model, jax.random.PRNGKey(0), 2, (48, 64),
                                         {"xla_backend_optimization_level": 0})

    @jax.jit
    def run(variables):
        out = model.apply(variables, images, train=False, use_averaging=False,
                          head_intrinsics=k)
        as_fit = model.apply(variables, images, train=False, use_averaging=False,
                             intrinsics=k)
        ignored = fixed.apply(variables, images, train=False, use_averaging=False,
                              head_intrinsics=k)
        plain = fixed.apply(variables, images, train=False, use_averaging=False)
        feats = model.apply(variables, images.reshape(4, 48, 64, 3),
                            method=model_lib.EARNet.encode).reshape(2, 2, 6, 8, -1)
        q = model_lib.correlation_volume(feats[:, 0], feats[:, 1], "cosine")
        fit, _ = match_rotation.fitted_rotations(q, 8, 0.95, intrinsics=(k[:, 0], k[:, 1]),
                                                 image_hw=(48, 64))
        loss, _ = training.stage_loss(model, training.PRETRAIN, variables["params"],
                                      variables["batch_stats"],
                                      dict(images=images, rotations=rotations, intrinsics=k),
                                      jax.random.PRNGKey(3))
        train_out, _ = model.apply(variables, images, train=True, use_averaging=False,
                                   head_intrinsics=k, mutable=["batch_stats"])
        return out, as_fit, ignored, plain, fit, loss, train_out

    out, as_fit, ignored, plain, fit, loss, train_out = run(variables)
    _check_residual_on_the_fit(out, fit, loss, train_out, rotations)
    np.testing.assert_allclose(np.asarray(as_fit.base_rotations), np.asarray(out.base_rotations),
                               atol=1e-6)
    np.testing.assert_array_equal(np.asarray(ignored.base_rotations),
                                  np.asarray(plain.base_rotations))
    assert np.abs(np.asarray(out.base_rotations) - np.asarray(plain.base_rotations)).max() > 1e-3


def test_predictors_move_each_images_intrinsics_to_the_match_base():
    """`make_predict_fn` and `predict_scene` give a `match_intrinsics` model the K of the
    images given (96x128) moved to the head's 48x64 (squashed: x' + 0.5 = (x + 0.5) / 2),
    and the pairs' rotations follow K; a model that reads no K refuses it."""
    import earnet_jax
    from earnet_jax.data import resize

    config = _tiny_match_base_config()
    config.update(match_intrinsics=True, image_size=(48, 64))
    model = model_lib.build_model(config)
    variables = model_lib.init_variables(model, jax.random.PRNGKey(0), 2, (48, 64),
                                         {"xla_backend_optimization_level": 0})
    images = np.asarray(jax.random.uniform(jax.random.PRNGKey(4), (1, 3, 96, 128, 3)) * 255,
                        np.uint8)
    k = np.array([[1.7 * 128, 0, 60.0], [0, 1.7 * 128, 50.0], [0, 0, 1]])
    moved = np.array([[0.5, 0, -0.25], [0, 0.5, -0.25], [0, 0, 1]]) @ k

    @jax.jit
    def heads(variables):  # with the moved K, and with the default camera
        return [model.apply(variables, resize.resize_images(images, (48, 64)), train=False,
                            use_averaging=False, head_intrinsics=head_k).relative_rotations[0]
                for head_k in (np.broadcast_to(moved, (1, 3, 3, 3)), None)]

    head, plain = (np.asarray(x) for x in heads(variables))
    assert np.abs(head - plain).max() > 1e-3
    with_k = earnet_jax.make_predict_fn(variables, config)(images,
                                                           np.broadcast_to(k, (1, 3, 3, 3)))
    for (i, j), rel in zip([(0, 1), (0, 2), (1, 2)], head, strict=True):
        np.testing.assert_allclose(np.asarray(with_k.relative_rotations[0, i, j]), rel,
                                   atol=1e-5)
    _, rel, _, _ = earnet_jax.predict_scene(variables, config, images[0],
                                            np.array([[0, 1], [1, 2]]), edge_batch=2,
                                            intrinsics=np.stack([k] * 3))
    np.testing.assert_allclose(rel, np.asarray(with_k.relative_rotations[0, [0, 1], [1, 2]]),
                               atol=1e-5)
    config.match_intrinsics = False
    with pytest.raises(ValueError, match="neither"):
        earnet_jax.make_predict_fn(variables, config)(images, np.broadcast_to(k, (1, 3, 3, 3)))
