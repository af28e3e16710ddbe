"""bfloat16 compute (`model.dtype="bfloat16"`) as a way to train: both stages' losses,
gradients and BatchNorm statistics against float32 on the same float32 variables and
batches (float32 is the reference), and both train steps exported for TPU and CUDA.

The model is configs/tiny_test.py's with the plain Flax layer set (`layers="flax"`, what
GPUs and TPUs get, the only set where bfloat16 pays); parameters stay float32 in both
dtypes, bfloat16 is only the compute dtype of the convolutions, dense layers and
BatchNorm (logits, rotations, confidences, CARA and the losses are float32).
"""

import pathlib
import re
import runpy
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import export

from earnet_jax import geometry, training
from earnet_jax.models import earnet as model_lib

TINY = pathlib.Path(__file__).resolve().parents[1] / "configs" / "tiny_test.py"
DTYPES = ("float32", "bfloat16")
# XLA:CPU's cheapest backend optimisation, for both dtypes alike: compiling dominates.
CHEAP_COMPILE = {"xla_backend_optimization_level": 0}

# Bounds of bfloat16 against float32, per stage (measured on this test's shapes and seeds,
# jax 0.10.2, XLA:CPU on a 2-core AMD EPYC: pretrain / e2e):
#   loss, relative:                        8.3e-6 / 4.9e-5   -> bound 2e-3
#   gradient (all parameters, flattened),
#     cosine similarity:                   0.981  / 0.962    -> bound >= 0.90
#     relative norm of the difference:     0.194  / 0.277    -> bound <= 0.5
#   new BatchNorm statistics, relative:    1.2e-3 / 7.3e-4   -> bound 5e-3
# The gradient bounds are loose because the float32 gradient itself is that sensitive at
# this randomly initialised, batch-normalised network, not because of bfloat16: the same
# float32 model with only its parameters rounded to bfloat16 moves its gradient by
# 0.187 / 0.180 (cosine 0.983 / 0.984), and with its parameters times (1 + 1e-3 noise)
# by 0.17. Other seeds and shapes measured in bfloat16 (float images; 64x64 images;
# widths (16, 32, 64); batches of 32 pairs / 8 sets) gave cosines 0.938-0.967, relative
# errors 0.26-0.35 and losses within 4.7e-4.
LOSS_RTOL = 2e-3
GRAD_MIN_COSINE = 0.90
GRAD_MAX_RELATIVE_ERROR = 0.5
STATS_RTOL = 5e-3

# Custom calls that the e2e step holds in either dtype: the float32 linear algebra of
# CARA and of the alignment loss (`geometry.project_to_so3`'s SVD, the CAO's Cholesky
# factorisation), which JAX lowers to these targets on TPU (SVD: Eigh, Qr and
# ProductOfElementaryHouseholderReflectors) and on CUDA (cuSOLVER). The network itself
# (encoder, PFA, heads, in both dtypes) and the pretraining step hold none.
LINALG_CUSTOM_CALL = re.compile(
    r"cusolver_\w+|Eigh|Qr|ProductOfElementaryHouseholderReflectors")


def _config():
    return runpy.run_path(str(TINY))["get_config"]()


def _model(config, dtype):
    model_config = config.model.copy_and_resolve_references()
    model_config.update(dtype=dtype, layers="flax")
    return model_lib.build_model(model_config)


def _batch(config, stage, seed):
    """A batch as train.py's pipeline gives it: uint8 images, float32 rotations."""
    b = config[stage].batch_size
    n = 2 if stage == training.PRETRAIN else config.data.set_size
    size = tuple(config.data.image_size)
    images = np.random.default_rng(seed).integers(0, 256, (b, n, *size, 3), np.uint8)
    return dict(images=jnp.asarray(images),
                rotations=geometry.random_rotations(jax.random.PRNGKey(seed), (b, n)))


@pytest.fixture(scope="module")
def tiny():
    """(config, float32 variables) of the tiny model. The last confidence layer, zero at
    init (which would leave the confidence branch below it without gradient), is drawn at
    random so that the e2e gradient reaches every parameter."""
    config = _config()
    variables = model_lib.init_variables(
        _model(config, "float32"), jax.random.key(0, impl="rbg"), config.data.set_size,
        tuple(config.data.image_size), CHEAP_COMPILE)
    head = variables["params"]["pair_head"]
    last = head["confidence_fc3"]
    kernel = 0.1 * jax.random.normal(jax.random.key(4, impl="rbg"), last["kernel"].shape)
    params = {**variables["params"],
              "pair_head": {**head, "confidence_fc3": {**last, "kernel": kernel}}}
    return config, {"params": params, "batch_stats": variables["batch_stats"]}


def _flat(tree):
    return np.concatenate([np.ravel(np.asarray(x, np.float64)) for x in jax.tree.leaves(tree)])


def _relative_error(a, b):
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.mark.parametrize("stage", training.STAGES)
def test_bfloat16_step_matches_float32(tiny, stage):
    """Loss, gradient of every parameter and new BatchNorm statistics of the stage's
    training loss (`training.stage_loss` under `jax.value_and_grad`, as `train_step`
    takes them), bfloat16 against float32 within the bounds above."""
    config, variables = tiny
    batch = _batch(config, stage, seed=1)
    results = {}
    for dtype in DTYPES:
        grad_fn = jax.jit(jax.value_and_grad(partial(training.stage_loss, _model(config, dtype),
                                                     stage), has_aux=True),
                          compiler_options=CHEAP_COMPILE)
        (loss, stats), grads = grad_fn(variables["params"], variables["batch_stats"], batch,
                                       jax.random.PRNGKey(0))
        assert loss.dtype == jnp.float32
        assert all(g.dtype == jnp.float32 for g in jax.tree.leaves(grads))  # as the params
        results[dtype] = float(loss), grads, stats
    (loss32, grads32, stats32), (loss16, grads16, stats16) = (results[d] for d in DTYPES)
    assert np.isfinite(loss16) and abs(loss16 - loss32) <= LOSS_RTOL * abs(loss32), (
        loss16, loss32)
    # Every parameter the float32 gradient reaches, the bfloat16 one reaches too (finite,
    # non-zero), and no other (pretraining: the confidence branch gets none).
    for (path, g32), g16 in zip(jax.tree_util.tree_flatten_with_path(grads32)[0],
                                jax.tree.leaves(grads16), strict=True):
        g16 = np.asarray(g16)
        assert np.all(np.isfinite(g16)), jax.tree_util.keystr(path)
        assert np.any(g16 != 0) == np.any(np.asarray(g32) != 0), jax.tree_util.keystr(path)
    g32, g16 = _flat(grads32), _flat(grads16)
    cosine = float(g16 @ g32 / (np.linalg.norm(g16) * np.linalg.norm(g32)))
    assert cosine >= GRAD_MIN_COSINE, cosine
    assert _relative_error(g16, g32) <= GRAD_MAX_RELATIVE_ERROR, _relative_error(g16, g32)
    assert _relative_error(_flat(stats16), _flat(stats32)) <= STATS_RTOL


def _exported_train_step(config, dtype, stage):
    """`training.train_step` of the stage (Adam, the stage's config), exported with
    `jax.export` for TPU and CUDA from abstract arguments: the state of float32 variables
    and a batch as train.py's (uint8 images, rotations, colour-jitter factors)."""
    net = _model(config, dtype)
    b = config[stage].batch_size
    n = 2 if stage == training.PRETRAIN else config.data.set_size
    size = tuple(config.data.image_size)
    tx = training.make_optimizer(config[stage], config[stage].num_steps)
    state = jax.eval_shape(lambda: training.init_state(model_lib.init_variables(
        net, jax.random.key(0, impl="rbg"), n, size), tx, 0))
    batch = dict(images=jax.ShapeDtypeStruct((b, n, *size, 3), jnp.uint8),
                 rotations=jax.ShapeDtypeStruct((b, n, 3, 3), jnp.float32),
                 jitter=jax.ShapeDtypeStruct((b, 3), jnp.float32))
    step = jax.jit(partial(training.train_step, net, tx, stage))
    return export.export(step, platforms=("tpu", "cuda"))(state, batch)


def _custom_calls(text):
    """`[(target, operand and result types)]` of the module's custom calls."""
    return [(m.group(1), m.group(2)) for m in re.finditer(
        r"stablehlo\.custom_call @([\w.]+)\(.*?\) (?:\{.*\} )?: (.*?)(?: loc\(.*)?$", text,
        re.MULTILINE)]


@pytest.mark.parametrize("stage", training.STAGES)
@pytest.mark.parametrize("dtype", DTYPES)
def test_train_step_exports_for_tpu_and_cuda(dtype, stage):
    """Both train steps lower for TPU and CUDA in both dtypes with the plain Flax layers:
    every convolution (forward and backward) computes in the model's dtype, the
    pretraining step holds no custom call, and the e2e step only CARA's and the loss's
    float32 linear algebra (`LINALG_CUSTOM_CALL`), none of it on bfloat16."""
    exported = _exported_train_step(_config(), dtype, stage)
    assert exported.platforms == ("tpu", "cuda")
    text = exported.mlir_module()
    convolutions = re.findall(r"stablehlo\.convolution.*: \(tensor<[\dx]*x(\w+)>, "
                              r"tensor<[\dx]*x(\w+)>\)", text)
    expected = "bf16" if dtype == "bfloat16" else "f32"
    assert convolutions and all(c == (expected, expected) for c in convolutions)
    calls = _custom_calls(text)
    assert text.count("custom_call") == len(calls)  # the pattern saw every one
    if stage == training.PRETRAIN:
        assert calls == []
    else:
        assert calls and all(LINALG_CUSTOM_CALL.fullmatch(target) for target, _ in calls), calls
        assert not any("bf16" in types for _, types in calls), calls
