"""Inference API: jitted predictor, checkpoint roundtrip, large-scene predict_scene."""

import jax
import numpy as np
import pytest

import earnet_jax
from earnet_jax import inference
from earnet_jax import model as model_lib
from earnet_jax.normalization import normalize_images

N, SIZE = 3, 32


def tiny_config():
    cfg = model_lib.default_model_config()
    cfg.widths = (8, 16, 32)
    cfg.pfa_width = 32
    cfg.rotation_hidden = 32
    cfg.confidence_hidden = (32, 16)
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
    # Same numbers as the model applied to the normalised images.
    net = model_lib.build_model(cfg)
    out = jax.jit(lambda v, x: net.apply(v, x, train=False))(
        variables, normalize_images(images))
    np.testing.assert_allclose(rel[:, 0, 2], out.relative_rotations[:, 1], atol=1e-5)
    np.testing.assert_allclose(pred.rotations, out.rotations, atol=1e-5)


def test_load_predictor_roundtrip(tiny, tmp_path):
    cfg, variables, images = tiny
    cfg = cfg.copy_and_resolve_references()
    cfg.circular_decoding = True  # a non-default setting must survive the JSON
    inference.save_inference_checkpoint(tmp_path / "model", variables, cfg)
    loaded, loaded_cfg = inference.load_variables_and_config(tmp_path / "model")
    assert loaded_cfg.circular_decoding and loaded_cfg.widths == (8, 16, 32)
    jax.tree.map(np.testing.assert_array_equal, loaded, variables)
    expected = earnet_jax.make_predict_fn(variables, cfg)(images)
    got = earnet_jax.load_predictor(tmp_path / "model")(images)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-6), got, expected)


def test_load_predictor_reads_config_from_parent(tiny, tmp_path):
    cfg, variables, images = tiny
    inference.save_inference_checkpoint(tmp_path / "model", variables, cfg)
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
    rot, rel, conf, ok = earnet_jax.predict_scene(variables, cfg, lambda index: scene[index],
                                                  edges, num_images=k, image_batch=4,
                                                  edge_batch=8, num_iterations=cfg.num_iterations)
    assert ok and rot.shape == (k, 3, 3) and rel.shape == (21, 3, 3) and conf.shape == (21,)
    pred = earnet_jax.make_predict_fn(variables, cfg)(scene[None])
    np.testing.assert_allclose(rel, np.asarray(pred.relative_rotations)[0, i, j], atol=1e-5)
    np.testing.assert_allclose(conf, np.asarray(pred.confidences)[0, i, j], atol=1e-6)
    # Same graph, inputs and iterations: dense and sparse (CG) CARA agree up to gauge.
    dense = np.asarray(pred.rotations[0])
    gauge = rot[0].T @ dense[0]
    np.testing.assert_allclose(rot @ gauge, dense, atol=2e-3)


def test_predict_scene_callable_needs_num_images(tiny):
    cfg, variables, _ = tiny
    with pytest.raises(ValueError, match="num_images"):
        earnet_jax.predict_scene(variables, cfg, lambda index: None, np.zeros((1, 2)))
