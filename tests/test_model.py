"""EAR-Net Flax model: shapes, dtypes, one encoder pass per image, gradients everywhere,
feature sizes, frozen encoder units."""

import dataclasses

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from earnet_jax.models import earnet as model_lib
from earnet_jax.models import efficientnet
from earnet_jax.models.normalization import normalize_images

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


def random_images(seed, shape):
    """RGB float32 in [0, 255], the model's input convention."""
    return jax.random.uniform(rbg_key(seed), shape, maxval=255.0)


@pytest.fixture(scope="module")
def tiny():
    """(net, variables, images [2, N, SIZE, SIZE, 3] in [0, 255]) for the tiny default config."""
    net = model_lib.build_model(tiny_config())
    variables = model_lib.init_variables(net, rbg_key(0), N, (SIZE, SIZE))
    images = random_images(1, (2, N, SIZE, SIZE, 3))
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
    # One train step from zero statistics: new mean = 0.9 * 0 + 0.1 * batch mean,
    # of the conv on ImageNet-normalised pixels (the encoder normalises inside).
    images = random_images(5, (1, N, SIZE, SIZE, 3))
    step = _apply(net, train=True, use_averaging=False, mutable=["batch_stats"])
    _, upd = step(variables, images)
    new = upd["batch_stats"]["encoder"]["bn1"]["mean"]
    feats = nn.Conv(8, (7, 7), 2, ((3, 3), (3, 3)), use_bias=False).apply(
        {"params": variables["params"]["encoder"]["conv1"]}, normalize_images(images[0]))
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


@pytest.mark.parametrize("kind", ["dot", "cosine"])
def test_correlation_volume_matches_a_loop_over_positions(kind):
    """Each entry against numpy: dot product / sqrt(C), or the cosine of the angle between
    the two feature vectors; a zero vector correlates as 0 and has finite gradients."""
    rng = np.random.default_rng(0)
    f_i, f_j = rng.normal(size=(2, 2, 3, 4, 5)).astype(np.float32)
    f_i[1, 2, 3] = 0.0
    q = np.asarray(model_lib.correlation_volume(jnp.asarray(f_i), jnp.asarray(f_j), kind))
    assert q.shape == (2, 3, 4, 12)
    for m, a, b, x, y in np.ndindex(2, 3, 4, 3, 4):
        u, v = f_i[m, a, b].astype(np.float64), f_j[m, x, y].astype(np.float64)
        if kind == "dot":
            want = u @ v / np.sqrt(5)
        else:
            norm = np.linalg.norm(u) * np.linalg.norm(v)
            want = u @ v / norm if norm > 0 else 0.0
        np.testing.assert_allclose(q[m, a, b, 4 * x + y], want, atol=1e-5)
    grad = jax.grad(lambda f: model_lib.correlation_volume(f, jnp.asarray(f_j), kind).sum())(
        jnp.asarray(f_i))
    assert np.isfinite(np.asarray(grad)).all()
    with pytest.raises(ValueError, match="correlation must be one of"):
        model_lib.correlation_volume(jnp.asarray(f_i), jnp.asarray(f_j), "l1")


def test_displacement_volume_matches_a_loop_over_offsets():
    """Channel (dy, dx) at (a, b) holds the correlation of (a, b) with (a + dy, b + dx),
    and 0 where that lies outside the map; every pair of positions appears once."""
    rng = np.random.default_rng(1)
    h, w = 3, 4
    q = rng.normal(size=(2, h, w, h * w)).astype(np.float32)
    d = np.asarray(model_lib.displacement_volume(jnp.asarray(q)))
    assert d.shape == (2, h, w, (2 * h - 1) * (2 * w - 1))
    for m, a, b, dy, dx in np.ndindex(2, h, w, 2 * h - 1, 2 * w - 1):
        y, x = a + dy - (h - 1), b + dx - (w - 1)
        want = q[m, a, b, y * w + x] if 0 <= y < h and 0 <= x < w else 0.0
        assert d[m, a, b, dy * (2 * w - 1) + dx] == want
    np.testing.assert_allclose(d.sum(-1), q.sum(-1), rtol=1e-5)


def test_bounded_displacement_volume_matches_a_loop_over_offsets():
    """`max_displacement=(1, 2)`: channel (dy, dx) for |dy| <= 1, |dx| <= 2 only, in the
    same order; a bound beyond the map is clipped to it."""
    rng = np.random.default_rng(3)
    h, w = 4, 5
    q = rng.normal(size=(2, h, w, h * w)).astype(np.float32)
    d = np.asarray(model_lib.displacement_volume(jnp.asarray(q), (1, 2)))
    assert d.shape == (2, h, w, 3 * 5)
    for m, a, b, dy, dx in np.ndindex(2, h, w, 3, 5):
        y, x = a + dy - 1, b + dx - 2
        want = q[m, a, b, y * w + x] if 0 <= y < h and 0 <= x < w else 0.0
        assert d[m, a, b, dy * 5 + dx] == want
    np.testing.assert_array_equal(model_lib.displacement_volume(jnp.asarray(q), (9, 9)),
                                  model_lib.displacement_volume(jnp.asarray(q)))
    with pytest.raises(ValueError, match="max_displacement must be >= 0"):
        model_lib.displacement_volume(jnp.asarray(q), (-1, 2))


def test_displacement_layout_sees_a_shift_the_same_at_every_position():
    """Features of the second image = the first's moved one cell right: in the
    displacements layout every position peaks in the same channel (dy, dx) = (0, 1), in
    the positions layout each in another one."""
    rng = np.random.default_rng(2)
    h, w, c = 3, 5, 64
    f_i = rng.normal(size=(1, h, w, c)).astype(np.float32)
    f_j = np.roll(f_i, 1, axis=2)
    q = model_lib.correlation_volume(jnp.asarray(f_i), jnp.asarray(f_j))
    peaks = np.asarray(jnp.argmax(model_lib.displacement_volume(q), -1))[0, :, :-1]
    assert (peaks == (h - 1) * (2 * w - 1) + w).all()
    assert len(np.unique(np.asarray(jnp.argmax(q, -1))[0, :, :-1])) == h * (w - 1)


@pytest.mark.parametrize("layout, window, channels", [
    ("positions", None, 12), ("displacements", None, 35), ("displacements", (1, 1), 9),
    ("displacements", (5, 1), 15)])
def test_correlation_layout_sets_the_pfa_input(layout, window, channels):
    cfg = tiny_config()
    cfg.update(correlation_layout=layout, max_displacement=window)
    net = model_lib.build_model(cfg)
    variables = model_lib.init_variables(net, rbg_key(0), 3, (48, 64))
    assert variables["params"]["pair_head"]["pfa"]["conv1"]["kernel"].shape[2] == channels
    assert model_lib.pfa_input_channels(cfg, (48, 64)) == channels
    out = net.apply(variables, jnp.zeros((1, 3, 48, 64, 3)), train=False)
    assert np.isfinite(np.asarray(out.rotations)).all()
    cfg.correlation_layout = "offsets"
    with pytest.raises(ValueError, match="correlation_layout must be one of"):
        model_lib.init_variables(model_lib.build_model(cfg), rbg_key(0), 3, (48, 64))
    cfg.update(correlation_layout="positions", max_displacement=(1, 1))
    with pytest.raises(ValueError, match="max_displacement bounds the displacements layout"):
        model_lib.init_variables(model_lib.build_model(cfg), rbg_key(0), 3, (48, 64))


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


def test_uint8_and_float_images_agree(tiny):
    net, variables, images = tiny
    pixels = jnp.round(images).astype(jnp.uint8)
    a = _apply(net, train=False, use_averaging=False)(variables, pixels)
    b = _apply(net, train=False, use_averaging=False)(variables, pixels.astype(jnp.float32))
    # Same values; XLA fuses the two graphs differently, hence not bit-equal.
    np.testing.assert_allclose(a.euler_logits, b.euler_logits, rtol=1e-5, atol=1e-5)


def test_build_model_reads_encoder_and_ignores_input_keys():
    cfg = tiny_config(encoder="efficientnet_lite0", frozen_blocks=2, image_size=(48, 80),
                      keep_aspect_ratio=True)
    # Every other key is an EARNet field (`encoder` as `encoder_name`).
    fields = {f.name for f in dataclasses.fields(model_lib.EARNet)} - {"parent", "name"}
    assert fields == set(cfg) - set(model_lib.INPUT_KEYS) - {"encoder"} | {"encoder_name"}
    net = model_lib.build_model(cfg)
    encoder = net.bind({}).encoder  # setup runs on access
    assert isinstance(encoder, efficientnet.EfficientNetLite0) and encoder.frozen_blocks == 2
    with pytest.raises(ValueError, match="unknown encoder 'vgg'"):
        jax.eval_shape(lambda: model_lib.init_variables(
            model_lib.build_model(tiny_config(encoder="vgg")), rbg_key(0), N, (SIZE, SIZE)))


@pytest.mark.parametrize("encoder, stride, channels", [
    ("resnet18", 16, 32), ("efficientnet_lite0", 16, 112),
    ("resnet18", 8, 16), ("efficientnet_lite0", 8, 40)])
def test_features_are_ceil_of_size_over_the_stride(encoder, stride, channels):
    """Any image size works: stride-2 steps give ceil(n / 2) (symmetric padding for the
    ResNet, TF-SAME for Lite0), so 40 x 72 -> 3 x 5 features, and 120 x 160 -> 8 x 10, at
    stride 16; 5 x 9 and 15 x 20 at stride 8 (layer2 of widths (8, 16, 32), blocks_4)."""
    net = model_lib.build_model(tiny_config(encoder=encoder, feature_stride=stride))
    sizes = {16: ((3, 5), (8, 10)), 8: ((5, 9), (15, 20))}[stride]
    for size, feature_size in zip(((40, 72), (120, 160)), sizes, strict=True):
        variables = jax.eval_shape(lambda s=size: model_lib.init_variables(net, rbg_key(0), 2, s))
        assert variables["params"]["pair_head"]["pfa"]["conv1"]["kernel"].shape[2] == (
            feature_size[0] * feature_size[1])
        feats = jax.eval_shape(lambda v, x: net.apply(v, x, method=model_lib.EARNet.encode),
                               variables, jnp.zeros((4, *size, 3), jnp.uint8))
        assert feats.shape == (4, *feature_size, channels)
        out = jax.eval_shape(lambda v, x: net.apply(v, x, train=False), variables,
                             jnp.zeros((1, 2, *size, 3), jnp.uint8))
        assert out.rotations.shape == (1, 2, 3, 3)
    with pytest.raises(ValueError, match="feature_stride must be one of"):
        model_lib.init_variables(model_lib.build_model(tiny_config(feature_stride=4)),
                                 rbg_key(0), 2, (40, 72))


# Encoder modules with 3 frozen units, and their units in order: (name, parameter /
# batch_stats entries). Lite0 with 5 of its 11 blocks: the same code per unit, less compile.
FROZEN = 3
ENCODERS = {
    "resnet18": (model_lib.ResNetEncoder((8, 16, 32), frozen_blocks=FROZEN),
                 [("stem", ("conv1", "bn1"))] + [
                     (f"layer{layer}_{block}", (f"layer{layer}_{block}",))
                     for layer in (1, 2, 3) for block in (0, 1)]),
    "efficientnet_lite0": (efficientnet.EfficientNetLite0(num_blocks=5, frozen_blocks=FROZEN),
                           [("stem", ("conv_stem", "bn0"))] + [
                               (f"blocks_{k}", (f"blocks_{k}",)) for k in range(5)]),
}


@pytest.mark.parametrize("encoder", ENCODERS)
def test_frozen_blocks_get_no_gradient_and_keep_statistics(encoder):
    """The first 3 units: gradients exactly zero, batch_stats unchanged by a train step;
    every later unit: non-zero gradients, updated statistics."""
    module, units = ENCODERS[encoder]
    images = random_images(7, (4, SIZE, SIZE, 3))
    variables = jax.jit(module.init, static_argnums=2)(rbg_key(0), images, False)
    assert set(variables["params"]) == {e for _, entries in units for e in entries}
    shape = jax.eval_shape(lambda v: module.apply(v, images, False), variables).shape
    target = jax.random.normal(rbg_key(8), shape)

    def loss(params):
        feats, upd = module.apply({"params": params, "batch_stats": variables["batch_stats"]},
                                  images, True, mutable=["batch_stats"])
        return jnp.sum(feats * target), upd["batch_stats"]

    grads, stats = jax.jit(jax.grad(loss, has_aux=True))(variables["params"])
    for k, (unit, entries) in enumerate(units):
        for entry in entries:
            g = jax.tree_util.tree_leaves(grads[entry])
            old = jax.tree_util.tree_leaves(variables["batch_stats"].get(entry, {}))
            new = jax.tree_util.tree_leaves(stats.get(entry, {}))
            if k < FROZEN:
                assert all(not jnp.any(x != 0) for x in g), unit
                assert all(bool(jnp.array_equal(a, b)) for a, b in zip(old, new, strict=True))
            else:
                assert all(bool(jnp.any(x != 0)) for x in g), unit
                assert all(not jnp.array_equal(a, b) for a, b in zip(old, new, strict=True))
    with pytest.raises(ValueError, match="frozen_blocks"):
        jax.eval_shape(lambda: module.clone(frozen_blocks=len(units) + 1).init(
            rbg_key(0), images, False))
