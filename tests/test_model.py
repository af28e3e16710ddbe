"""EAR-Net Flax model: shapes, dtypes, one encoder pass per image, gradients everywhere."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from earnet_jax import model as model_lib

N, SIZE = 3, 32


def tiny_config(**overrides):
    cfg = model_lib.default_model_config()
    cfg.widths = (8, 16, 32)
    cfg.pfa_width = 32
    cfg.rotation_hidden = 32
    cfg.confidence_hidden = (32, 16)
    cfg.update(overrides)
    return cfg


def rbg_key(seed):
    # threefry keys cost ~1 s of XLA CPU compile per parameter initialiser.
    return jax.random.key(seed, impl="rbg")


@pytest.fixture(scope="module")
def tiny():
    """(net, variables, images [2, N, SIZE, SIZE, 3]) for the tiny default config."""
    net = model_lib.build_model(tiny_config())
    variables = model_lib.init_variables(net, rbg_key(0), N, (SIZE, SIZE))
    images = jax.random.normal(rbg_key(1), (2, N, SIZE, SIZE, 3))
    return net, variables, images


def _apply(net, **kwargs):
    return jax.jit(lambda v, x: net.apply(v, x, **kwargs))


def test_output_shapes_and_dtypes(tiny):
    net, variables, images = tiny
    out = _apply(net, train=False)(variables, images)
    p = N * (N - 1) // 2
    assert out.euler_logits.shape == (2, p, 3, 360)
    assert out.relative_rotations.shape == (2, p, 3, 3)
    assert out.confidences.shape == (2, p)
    assert out.rotations.shape == (2, N, 3, 3)
    assert out.ok.shape == (2,) and out.ok.dtype == jnp.bool_
    for x in (out.euler_logits, out.relative_rotations, out.confidences, out.rotations):
        assert x.dtype == jnp.float32
    rel = out.relative_rotations
    eye = np.broadcast_to(np.eye(3), rel.shape)
    np.testing.assert_allclose(rel @ jnp.swapaxes(rel, -1, -2), eye, atol=1e-5)
    np.testing.assert_allclose(out.confidences, 0.5, atol=1e-6)  # zero-init last layer


def test_pretraining_mode_skips_averaging(tiny):
    net, variables, images = tiny
    out = _apply(net, train=False, use_averaging=False)(variables, images[:, :2])
    assert out.rotations is None and out.ok is None
    assert out.euler_logits.shape == (2, 1, 3, 360)


def test_variable_collections_and_bn_momentum(tiny):
    net, variables, _ = tiny
    assert set(variables) == {"params", "batch_stats"}
    enc = variables["params"]["encoder"]
    assert {"conv1", "bn1", "layer1_0", "layer2_0", "layer3_1"} <= set(enc)
    assert "downsample_conv" in enc["layer2_0"] and "downsample_conv" not in enc["layer1_0"]
    assert enc["conv1"]["kernel"].shape == (7, 7, 3, 8)
    # PFA input channels are the (h/16)(w/16) positions of the second image.
    assert variables["params"]["pair_head"]["pfa"]["conv1"]["kernel"].shape == (3, 3, 4, 32)
    # One train step from zero statistics: new mean = 0.9 * 0 + 0.1 * batch mean.
    images = jnp.ones((1, N, SIZE, SIZE, 3))
    step = _apply(net, train=True, use_averaging=False, mutable=["batch_stats"])
    _, upd = step(variables, images)
    new = upd["batch_stats"]["encoder"]["bn1"]["mean"]
    feats = nn.Conv(8, (7, 7), 2, ((3, 3), (3, 3)), use_bias=False).apply(
        {"params": variables["params"]["encoder"]["conv1"]}, images[0])
    np.testing.assert_allclose(new, 0.1 * feats.mean((0, 1, 2)), rtol=1e-5, atol=1e-6)


def test_confidence_init_scaled_starts_near_half(tiny):
    _, variables, images = tiny
    net = model_lib.build_model(tiny_config(confidence_init="scaled"))
    params = dict(variables["params"])
    head = dict(params["pair_head"])
    head["confidence_fc3"] = {"kernel": jax.random.uniform(rbg_key(3), (16, 1), minval=-0.25,
                                                           maxval=0.25), "bias": jnp.zeros(1)}
    params["pair_head"] = head
    variables = {**variables, "params": params}
    out = _apply(net, train=False, use_averaging=False)(variables, images)
    np.testing.assert_allclose(out.confidences, 0.5, atol=1e-3)
    assert not np.allclose(out.confidences, 0.5, atol=0)


def test_encoder_runs_once_per_image(tiny):
    net, variables, images = tiny
    calls = []

    def count(next_fun, args, kwargs, context):
        encoder = isinstance(context.module, model_lib.ResNetEncoder)
        if encoder and context.method_name == "__call__":
            calls.append(args[0].shape)
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(count):
        jax.eval_shape(lambda v, x: net.apply(v, x, train=False), variables, images)
    assert calls == [(2 * N, SIZE, SIZE, 3)]


def test_pieces_match_full_model(tiny):
    net, variables, images = tiny
    images = images[:1]
    out = _apply(net, train=False, use_averaging=False)(variables, images)
    feats = _apply(net, method=model_lib.EARNet.encode)(variables, images[0])
    assert feats.shape == (N, SIZE // 16, SIZE // 16, 32)
    i, j = np.triu_indices(N, 1)
    decode = jax.jit(lambda v, a, b: net.apply(v, a, b, method=model_lib.EARNet.decode_pairs))
    logits, rel, conf = decode(variables, feats[i], feats[j])
    np.testing.assert_allclose(logits, out.euler_logits[0], atol=1e-5)
    np.testing.assert_allclose(rel, out.relative_rotations[0], atol=1e-5)
    np.testing.assert_allclose(conf, out.confidences[0], atol=1e-6)


def test_gradients_reach_every_parameter(tiny):
    net, variables, images = tiny
    params = variables["params"]
    # The zero-initialised last confidence layer blocks the gradient to the
    # layers below it until its first update: start from after one.
    last = params["pair_head"]["confidence_fc3"]
    params = {**params, "pair_head": {**params["pair_head"], "confidence_fc3": {
        **last, "kernel": jax.random.normal(rbg_key(4), last["kernel"].shape)}}}
    target = jax.random.normal(rbg_key(2), (2, N, 3, 3))

    def loss(params):
        out, _ = net.apply({"params": params, "batch_stats": variables["batch_stats"]}, images,
                           train=True, mutable=["batch_stats"])
        return jnp.sum(out.rotations * target)

    grads = jax.jit(jax.grad(loss))(params)
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    assert all(bool(jnp.all(jnp.isfinite(g))) for _, g in flat)
    zero = [jax.tree_util.keystr(path) for path, g in flat if not jnp.any(g != 0)]
    assert zero == []


def test_bfloat16_compute_keeps_float32_params_and_outputs(tiny):
    ref, variables, images = tiny
    net = model_lib.build_model(tiny_config(dtype="bfloat16"))
    abstract = jax.eval_shape(lambda: model_lib.init_variables(net, rbg_key(0), N, (SIZE, SIZE)))
    assert all(x.dtype == jnp.float32 for x in jax.tree_util.tree_leaves(abstract))
    out = _apply(net, train=False, use_averaging=False)(variables, images)
    assert out.euler_logits.dtype == jnp.float32 and out.confidences.dtype == jnp.float32
    out32 = _apply(ref, train=False, use_averaging=False)(variables, images)
    scale = float(jnp.max(jnp.abs(out32.euler_logits)))
    np.testing.assert_allclose(out.euler_logits, out32.euler_logits, atol=0.03 * scale)


def test_image_size_must_be_multiple_of_16(tiny):
    net, variables, _ = tiny
    with pytest.raises(ValueError, match="multiple of 16"):
        jax.eval_shape(lambda v, x: net.apply(v, x, train=False), variables,
                       jnp.zeros((1, N, 40, 40, 3)))
