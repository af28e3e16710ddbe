"""Inference API: jitted predictor, checkpoint roundtrip, large-scene predict_scene."""

import cv2
import jax
import numpy as np
import pytest

import earnet_jax
from earnet_jax import geometry, run_dir
from earnet_jax.averaging import dense as averaging
from earnet_jax.data import prepare
from earnet_jax.models import earnet as model_lib
from earnet_jax.view_pairs import pair_indices

N, SIZE = 3, 32


def tiny_config():
    cfg = model_lib.default_model_config()
    cfg.widths = (8, 16, 32)
    cfg.pfa_width = 32
    cfg.rotation_hidden = 32
    cfg.confidence_hidden = (32, 16)
    cfg.image_size = (SIZE, SIZE)
    return cfg


@pytest.fixture(scope="module")
def tiny():
    """(model_config, variables, uint8 images [2, N, SIZE, SIZE, 3])."""
    cfg = tiny_config()
    net = model_lib.build_model(cfg)
    # rbg keys: threefry initialisers cost ~1 s of XLA CPU compile each.
    variables = model_lib.init_variables(net, jax.random.key(0, impl="rbg"), N, (SIZE, SIZE))
    images = np.random.default_rng(0).integers(0, 256, (2, N, SIZE, SIZE, 3), dtype=np.uint8)
    return cfg, variables, images


def test_predict_shapes_and_dense_layout(tiny):
    cfg, variables, images = tiny
    pred = earnet_jax.make_predict_fn(variables, cfg)(images)
    assert isinstance(pred, earnet_jax.Prediction)
    assert pred.rotations.shape == (2, N, 3, 3)
    assert pred.relative_rotations.shape == (2, N, N, 3, 3)
    assert pred.confidences.shape == (2, N, N)
    assert pred.ok.shape == (2,) and bool(pred.ok.all())
    rel = np.asarray(pred.relative_rotations)
    np.testing.assert_allclose(rel[:, 2, 0], np.swapaxes(rel[:, 0, 2], -1, -2), atol=1e-7)
    np.testing.assert_allclose(rel[:, 1, 1], np.broadcast_to(np.eye(3), (2, 3, 3)))
    conf = np.asarray(pred.confidences)
    np.testing.assert_array_equal(conf, np.swapaxes(conf, 1, 2))
    np.testing.assert_array_equal(conf[:, [0, 1, 2], [0, 1, 2]], 0)
    # Same numbers as the model applied to the images (it normalises them itself).
    net = model_lib.build_model(cfg)
    out = jax.jit(lambda v, x: net.apply(v, x, train=False))(variables, images)
    np.testing.assert_allclose(rel[:, 0, 2], out.relative_rotations[:, 1], atol=1e-5)
    np.testing.assert_allclose(pred.rotations, out.rotations, atol=1e-5)


@pytest.mark.parametrize("keep_aspect_ratio", [False, True])
def test_predictor_resizes_camera_images(tiny, keep_aspect_ratio):
    """480x640 camera images give what the network gives on the pixels training data is
    prepared with (`prepare.resize_image`), which are OpenCV's INTER_AREA resize to
    within one grey level."""
    cfg, variables, _ = tiny
    cfg = cfg.copy_and_resolve_references()
    cfg.image_size, cfg.keep_aspect_ratio = (SIZE, 2 * SIZE), keep_aspect_ratio
    net = model_lib.build_model(cfg)
    variables = model_lib.init_variables(net, jax.random.key(1, impl="rbg"), N, (SIZE, 2 * SIZE))
    camera = np.random.default_rng(2).integers(0, 256, (1, N, 480, 640, 3), dtype=np.uint8)
    pred = earnet_jax.make_predict_fn(variables, cfg)(camera)
    # 480x640 -> 32x64: squashed directly, or scaled to 48x64 and centre-cropped.
    target = (64, 48) if keep_aspect_ratio else (64, 32)
    reference = np.stack([cv2.resize(im.astype(np.float32), target,
                                     interpolation=cv2.INTER_AREA) for im in camera[0]])
    if keep_aspect_ratio:
        reference = reference[:, 8:40]
    small = np.stack([prepare.resize_image(im, (SIZE, 2 * SIZE), keep_aspect_ratio)
                      for im in camera[0]]).astype(np.float32)
    assert np.abs(small - reference).max() <= 1.0
    out = jax.jit(lambda v, x: net.apply(v, x, train=False))(variables, small[None])
    np.testing.assert_allclose(pred.relative_rotations[0, 0, 1], out.relative_rotations[0, 0],
                               atol=1e-4)
    np.testing.assert_allclose(pred.confidences[0, 0, 1], out.confidences[0, 0], atol=1e-5)
    assert np.all(np.isfinite(np.asarray(pred.rotations)))


def test_predictor_rejects_bad_inputs(tiny):
    cfg, variables, images = tiny
    predict = earnet_jax.make_predict_fn(variables, cfg)
    with pytest.raises(ValueError, match=r"\[B, N, H, W, 3\].*shape \(3, 32, 32, 3\)"):
        predict(images[0])
    with pytest.raises(ValueError, match="uint8.*float32"):
        predict(images.astype(np.float32))
    with pytest.raises(ValueError, match="at least 2 images.*N = 1"):
        predict(images[:, :1])
    with pytest.raises(ValueError, match=r"\[B, N, H, W, 3\]"):
        predict(images[..., :1])


def test_load_predictor_roundtrip(tiny, tmp_path):
    cfg, variables, images = tiny
    cfg = cfg.copy_and_resolve_references()
    cfg.decoding_window = 2  # non-default settings must survive the JSON
    cfg.confidence_scale = 500.0
    run_dir.save_model(tmp_path / "model", variables, cfg)
    loaded_cfg, loaded = run_dir.load_model(tmp_path / "model")
    assert loaded_cfg.confidence_scale == 500.0 and loaded_cfg.widths == (8, 16, 32)
    assert loaded_cfg.decoding_window == 2
    # The model decodes its own logits with the window.
    out = model_lib.build_model(loaded_cfg).apply(loaded, images, train=False)
    windowed = geometry.euler_to_matrix(geometry.expected_angle(out.euler_logits, window=2))
    np.testing.assert_allclose(out.relative_rotations, windowed, atol=1e-5)
    full = geometry.euler_to_matrix(geometry.expected_angle(out.euler_logits))
    assert np.abs(np.asarray(out.relative_rotations) - np.asarray(full)).max() > 1e-3
    jax.tree.map(np.testing.assert_array_equal, loaded, variables)
    expected = earnet_jax.make_predict_fn(variables, cfg)(images)
    got = earnet_jax.load_predictor(tmp_path / "model")(images)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), got, expected)


def test_load_predictor_reads_config_from_parent(tiny, tmp_path):
    cfg, variables, images = tiny
    run_dir.save_model(tmp_path / "model", variables, cfg)
    (tmp_path / "model" / "config.json").rename(tmp_path / "config.json")
    pred = earnet_jax.load_predictor(tmp_path / "model")(images)
    assert pred.rotations.shape == (2, N, 3, 3)
    with pytest.raises(FileNotFoundError, match="config.json"):
        earnet_jax.load_predictor(tmp_path / "model" / "missing")


def test_predict_scene_matches_set_predictor(tiny):
    cfg, variables, _ = tiny
    k = 7
    scene = np.random.default_rng(1).integers(0, 256, (k, SIZE, SIZE, 3), dtype=np.uint8)
    i, j = np.triu_indices(k, 1)
    edges = np.stack([i, j], 1)  # 21 edges: batches of 8 exercise the padded last batch
    # No CARA options given: the scene path must take T from the model config.
    rot, rel, conf, ok = earnet_jax.predict_scene(variables, cfg, lambda index: scene[index],
                                                  edges, num_images=k, image_batch=4,
                                                  edge_batch=8)
    assert ok and rot.shape == (k, 3, 3) and rel.shape == (21, 3, 3) and conf.shape == (21,)
    pred = earnet_jax.make_predict_fn(variables, cfg)(scene[None])
    np.testing.assert_allclose(rel, np.asarray(pred.relative_rotations)[0, i, j], atol=1e-5)
    np.testing.assert_allclose(conf, np.asarray(pred.confidences)[0, i, j], atol=1e-6)
    # Same graph, inputs and iterations: dense and sparse (CG) CARA agree up to gauge.
    dense = np.asarray(pred.rotations[0])
    gauge = rot[0].T @ dense[0]
    np.testing.assert_allclose(rot @ gauge, dense, atol=2e-3)


def test_predict_scene_takes_the_models_number_of_iterations(tiny):
    cfg, variables, _ = tiny
    cfg = cfg.copy_and_resolve_references()
    cfg.num_iterations = 1
    scene = np.random.default_rng(3).integers(0, 256, (6, SIZE, SIZE, 3), dtype=np.uint8)
    edges = np.stack(np.triu_indices(6, 1), 1)
    default, *_ = earnet_jax.predict_scene(variables, cfg, scene, edges)
    one, *_ = earnet_jax.predict_scene(variables, cfg, scene, edges, num_iterations=1)
    ten, *_ = earnet_jax.predict_scene(variables, cfg, scene, edges, num_iterations=10)
    np.testing.assert_array_equal(default, one)
    assert np.abs(ten - one).max() > 1e-3


def _aligned(rotations, reference):
    """`rotations [N, 3, 3]` moved into the gauge of `reference` by camera 0 (R_i -> R_i S)."""
    return rotations @ (rotations[0].T @ reference[0])


def test_predict_scene_agrees_with_the_models_cara(tiny):
    """The large-scene path (sparse CARA) runs the model's own CARA: same T, same result."""
    cfg, variables, _ = tiny
    cfg = cfg.copy_and_resolve_references()
    cfg.num_iterations = 2  # not any solver's default
    net = model_lib.build_model(cfg)
    k = 6
    scene = np.random.default_rng(5).integers(0, 256, (k, SIZE, SIZE, 3), dtype=np.uint8)
    rot, _, _, ok = earnet_jax.predict_scene(variables, cfg, scene,
                                             np.stack(np.triu_indices(k, 1), 1))
    out = jax.jit(lambda v, x: net.apply(v, x, train=False))(variables, scene[None])
    dense = np.asarray(out.rotations[0])
    assert ok and bool(out.ok[0])
    np.testing.assert_allclose(_aligned(rot, dense), dense, atol=1e-4)
    # Another T moves the rotations by far more than the tolerance.
    ten = averaging.cara(out.relative_rotations[0], out.confidences[0], num_iterations=10)
    assert np.abs(_aligned(np.asarray(ten.rotations), dense) - dense).max() > 1e-3


def test_predict_scene_compiles_once(tiny):
    """A second call with an equal model config and the same shapes traces and compiles
    nothing (encoder, pair head and sparse CARA are all cached)."""
    cfg, variables, _ = tiny
    scene = np.random.default_rng(6).integers(0, 256, (5, SIZE, SIZE, 3), dtype=np.uint8)
    edges = np.array([[0, 1], [1, 2], [2, 3], [3, 4], [0, 4], [1, 3]])
    first = earnet_jax.predict_scene(variables, cfg, scene, edges, image_batch=4, edge_batch=4)
    events = []

    def listener(event, seconds, **_):
        if event.startswith("/jax/core/compile/"):
            events.append(event)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        second = earnet_jax.predict_scene(variables, cfg.copy_and_resolve_references(),
                                          scene[::-1].copy(), edges, image_batch=4,
                                          edge_batch=4)
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    assert events == []
    assert not np.array_equal(first[1], second[1])  # it did run, on other images


def test_predict_scene_callable_needs_num_images(tiny):
    cfg, variables, _ = tiny
    with pytest.raises(ValueError, match="num_images"):
        earnet_jax.predict_scene(variables, cfg, lambda index: None, np.zeros((1, 2)))


def test_symmetric_pairs_average_both_directions_and_ignore_image_order(tiny):
    """Reference (inference): the plain model on the set and on the reversed set, whose
    pair (a, b) reads the original pair (N-1-b, N-1-a) backwards, combined by the SVD
    projection (`geometry.project_to_so3`, checked against numpy in test_geometry.py)."""
    cfg, variables, images = tiny
    plain = model_lib.build_model(cfg)
    cfg = cfg.copy_and_resolve_references()
    cfg.symmetric_pairs = True
    symmetric = model_lib.build_model(cfg)
    apply = jax.jit(lambda net, x: net.apply(variables, x, train=False), static_argnums=0)
    forward, backward = apply(plain, images), apply(plain, images[:, ::-1])
    pairs = list(zip(*(k.tolist() for k in pair_indices(N)), strict=True))
    mirror = np.array([pairs.index((N - 1 - b, N - 1 - a)) for a, b in pairs])
    rel_back = np.swapaxes(np.asarray(backward.relative_rotations)[:, mirror], -1, -2)
    expected = np.asarray(geometry.project_to_so3(forward.relative_rotations + rel_back))
    expected_conf = 0.5 * (np.asarray(forward.confidences)
                           + np.asarray(backward.confidences)[:, mirror])
    out = apply(symmetric, images)
    np.testing.assert_allclose(out.relative_rotations, expected, atol=1e-5)
    np.testing.assert_allclose(out.confidences, expected_conf, atol=1e-6)
    np.testing.assert_array_equal(out.euler_logits, forward.euler_logits)
    assert np.abs(np.asarray(forward.relative_rotations) - expected).max() > 1e-3
    # Training steps read each pair once: the option changes nothing there.
    train = jax.jit(lambda net, x: net.apply(variables, x, train=True, mutable=["batch_stats"]),
                    static_argnums=0)
    jax.tree.map(np.testing.assert_array_equal, train(symmetric, images), train(plain, images))
    # The reversed set gets the same pair estimates, transposed.
    out_reversed = apply(symmetric, images[:, ::-1])
    np.testing.assert_allclose(
        np.swapaxes(np.asarray(out_reversed.relative_rotations)[:, mirror], -1, -2),
        out.relative_rotations, atol=1e-5)
