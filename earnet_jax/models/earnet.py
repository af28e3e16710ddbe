"""EAR-Net in Flax linen: encoder, PFA unit, dual-branch decoder, CARA.

Layout is NHWC. Images enter as RGB in [0, 255] (uint8 or float32); each
encoder normalises them its own way (`normalization.normalize_images`). The
encoder (submodule "encoder") is ResNet18's stem + layer1..3 (config
`encoder="resnet18"`) or EfficientNet-Lite0's stem + blocks 0..10
(`"efficientnet_lite0"`, `efficientnet.py`); both end at stride 16 with
ceil(H/16) x ceil(W/16) features, or with `feature_stride=8` one stage earlier
(layer2, blocks_4: ceil(H/8) x ceil(W/8)). ResNet parameter names mirror
torchvision's (`conv1`, `bn1`, `layer2_0/downsample_conv`, ...) so that
`torch_model` can map them one to one onto `conv1`, `bn1`,
`layer2.0.downsample.0`, ...

Pieces for large scenes, applied on their own with `model.apply(variables,
..., method=...)`:
  `EARNet.encode`        images `[M, H, W, 3]` -> features `[M, h, w, C]`,
                         h, w = ceil(H/s), ceil(W/s), s = feature_stride
  `EARNet.decode_pairs`  features `(F_i, F_j)` `[M, h, w, C]` x 2 -> logits,
                         relative rotations, confidences of the M pairs.
"""

import functools
import math
from collections.abc import Sequence
from functools import partial
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from earnet_jax import geometry
from earnet_jax.averaging import dense as averaging
from earnet_jax.averaging.options import CaraOptions, check_robust
from earnet_jax.models import efficientnet, layers, match_rotation, relative_pose
from earnet_jax.models.layers import layer_set
from earnet_jax.models.normalization import normalize_images
from earnet_jax.view_pairs import pair_indices

# PyTorch's BatchNorm momentum 0.1 (weight of the new batch) is Flax's 0.9.
_BN_MOMENTUM = 0.9
_BN_EPSILON = 1e-5
# PyTorch's inits: torchvision ResNet convs are kaiming normal (fan_out, relu
# gain), untruncated; nn.Linear weights are uniform with bound 1/sqrt(fan_in).
# (Truncated normals would also cost ~1 s of XLA CPU compile time each.)
_conv_init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")
_dense_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")

ENCODERS = ("resnet18", "efficientnet_lite0")
# Feature stride -> ResNet18 layers / Lite0 blocks the encoder runs.
FEATURE_STRIDES = {16: (3, efficientnet.ENCODER_BLOCKS), 8: (2, 5)}
# Config keys that describe the model's input, not EARNet fields.
INPUT_KEYS = ("image_size", "keep_aspect_ratio", "fit_image_size")
# Keys that change no parameter: a run resumes, or an export is evaluated, with others.
RUNTIME_KEYS = ("layers", "pair_fit", "pair_fit_matches", "pair_fit_directions",
                "pair_fit_confidence", "pair_fit_robust", "fit_image_size")
# Model keys retired (no shipped config turned them on, and they lost on validation or,
# circular_decoding, were never validated: docs/experiments.md, "Retired options") -> the
# value that meant "off". A recorded
# config that holds one at that value describes today's model, and `drop_retired_keys`
# drops it; one that holds it turned on describes a model this code no longer builds.
RETIRED_KEYS = {"correlation": "dot", "pfa_coordinates": False, "pfa_flow": False,
                "head_flow": False, "circular_decoding": False}
PAIR_FITS = ("epipolar",)
PAIR_FIT_CONFIDENCES = ("head", "inliers")
# "inliers": the confidence of a pair the fit could not read (too few matches), so that
# its head rotation still joins the view graph, with next to no weight.
MIN_FIT_CONFIDENCE = 1e-3
# A pair whose fit holds fewer than this share of its matches within 1 px (both ways
# averaged) keeps the head's rotation, at MIN_FIT_CONFIDENCE with "inliers", rather than
# a fit that nothing supports (unrelated random features reach 0.05-0.06). The largest
# share that cost nothing on wide validation pairs (`benchmarks/fit_fallback.py`;
# docs/experiments.md, "The fit at its own size, intrinsics and wide baselines").
MIN_FIT_SHARE = 0.05
# Correlation floats `fit_pairs` forms at once (256 MB): pairs of 15 x 20 maps all go
# in one chunk, of 60 x 80 maps (480 x 640 images at stride 8) 2 at a time.
MATCH_CHUNK_FLOATS = 2**26


def drop_retired_keys(model_config):
    """`model_config` (a mapping of model keys, e.g. a recorded run's) without the
    `RETIRED_KEYS` it holds at their off value; ValueError naming a retired key that it
    holds turned on (its variables would not fit, or its outputs differ)."""
    on = {k: v for k, v in model_config.items() if k in RETIRED_KEYS and v != RETIRED_KEYS[k]}
    if on:
        raise ValueError(
            "the model config sets retired option(s) "
            + ", ".join(f"{k}={v!r}" for k, v in sorted(on.items()))
            + ": they were removed from the model after losing on validation "
              "(docs/experiments.md, \"Retired options\"); a model trained with them "
              "needs the code of a commit before their retirement")
    return {k: v for k, v in model_config.items() if k not in RETIRED_KEYS}


def default_model_config():
    """Full-size EAR-Net (paper): ResNet18 widths, 360 bins, T = 3 CAO iterations."""
    return ml_collections.ConfigDict(
        dict(
            encoder="resnet18",  # or "efficientnet_lite0" (fixed widths: 112 channels)
            # Units of the encoder whose BatchNorms use running averages and which get
            # no gradient: ResNet18 has 7 (stem, layer1_0, ..., layer3_1), Lite0 12
            # (stem, blocks_0..blocks_10); 5 and 6 at feature_stride 8.
            frozen_blocks=0,
            # Stride of the features the PFA correlates: 16 (the paper's: ResNet18's layer3,
            # Lite0's blocks_10) or 8 (ResNet18's layer2, 128 channels; Lite0's blocks_4, 40
            # channels): cells half as wide, four times as many (`FEATURE_STRIDES`). Matches
            # of the frozen ImageNet stride-8 features give HoloLens validation pairs'
            # rotations more closely than the trained stride-16 head
            # (`benchmarks/match_fit.py`). A PFA on them alone, 3 seeds of configs/real_cpu.py,
            # was higher on validation (docs/experiments.md, "The PFA on stride-8 features");
            # with `match_base` it is lower, and on in configs/real_cpu.py.
            feature_stride=16,
            num_bins=360,
            widths=(64, 128, 256),  # ResNet18 stem/layer1, layer2, layer3
            pfa_width=512,
            # How the PFA's channels index the second image: "positions" (h2, w2), the
            # paper's; or "displacements" (h2 - h1, w2 - w1) from the first image's
            # position (`displacement_volume`).
            correlation_layout="positions",
            # With "displacements": the largest offset (dy, dx) in cells that the channels
            # hold (`displacement_index`); None: every offset within the map. Bounds the
            # PFA's input channels at stride 8 ((2 dy + 1)(2 dx + 1) instead of
            # (2h - 1)(2w - 1)).
            max_displacement=ml_collections.FieldReference(None, field_type=tuple),
            # The rotation branch decodes a residual on the rotation fitted to the mutual
            # matches of the pair's features (`match_rotation.fitted_rotations`, a camera
            # of focal length `match_focal` image widths), and the head reads that fit's
            # rotation vector and inlier share: the bins hold `R_ij R_fit^T`. The fit reads
            # the encoder's last features, so it is meant for a frozen encoder at stride 8
            # (3 seeds of configs/real_cpu.py lower on validation, outside the spread:
            # docs/experiments.md, "A pair head that starts from its features' matches").
            match_base=False,
            match_focal=0.95,
            # The match base's fit reads each image's K (`data.intrinsics`: the index's,
            # moved with the resize, the crop, the rotation augmentation's zoom and the
            # mirror), in training and at inference, instead of a centred camera of
            # `match_focal` widths, which it keeps for images given without K. Off for
            # models trained on the fixed camera (their head learnt that base).
            match_intrinsics=False,
            # At inference (not in training, nor in its validation), each pair's rotation
            # is refitted with the camera's translation to its features' matches:
            # "epipolar" (`relative_pose.fitted_rotations`, a camera of `match_focal`
            # widths) on the mutual matches of the encoder's features, each refined on
            # Lite0's stride-2 blocks_0 features (`match_rotation.refined_matches`), from
            # the head's rotation. None: the head's rotations. `benchmarks/match_fit.py`
            # measures the fit on validation pairs.
            pair_fit=None,
            pair_fit_matches=1024,  # matches per pair the fit reads (a fixed subset)
            pair_fit_directions=64,  # translation directions it searches
            # The fitted pairs' confidences: "head" (the trained head's, which it learnt
            # on its own rotations) or "inliers" (the share of its matches the fit holds
            # within 1 px, both ways averaged; at least MIN_FIT_CONFIDENCE).
            pair_fit_confidence="head",
            # The robust loss of the model's CARA over the fitted pairs (None: `robust`).
            # Training and its validation average the head's pairs with `robust`.
            # `benchmarks/fit_weighting.py` compares both keys on validation sets.
            pair_fit_robust=ml_collections.FieldReference(None, field_type=str),
            rotation_hidden=512,
            confidence_hidden=(512, 256),
            # "zero": zero-init last confidence layer (exactly 0.5, trains at
            # full speed); "scaled": divide its logits by `confidence_scale`
            # (the paper's way).
            confidence_init="zero",
            confidence_scale=1000.0,
            # Bins each side of the most likely one that the decoded angle averages
            # over (`geometry.expected_angle`); 0: all bins, the paper's Eq. 2.
            decoding_window=0,
            # At inference, decode each pair in both directions and average
            # (EARNet.decode_pairs).
            symmetric_pairs=False,
            num_iterations=3,
            # CARA's edge weights (averaging_options.CaraOptions): "confidence" (EAR-Net),
            # or "uniform" with an optional robust IRLS loss (l2 | cauchy | gm, scale
            # robust_alpha_deg): the paper's trained ablations (training's e2e.weighting).
            weighting="confidence",
            robust=ml_collections.FieldReference(None, field_type=str),
            robust_alpha_deg=5.0,
            dtype="float32",  # compute dtype; params stay float32
            # Layer set (models.layers): "auto" (the CPU kernels when every device the
            # model runs on is a CPU, else plain Flax), "flax" or "cpu". Not a model
            # property: any set loads and runs any checkpoint.
            layers="auto",
            # Input side (read by data / inference code, not EARNet fields): (H, W) the
            # model is trained at (the PFA's size: params fit one image size), and
            # whether images are resized keeping their aspect ratio.
            image_size=(256, 256),
            keep_aspect_ratio=False,
            # (H, W) the predictors resize the images to for `pair_fit`'s matches and fit
            # (None: image_size); the head still reads image_size. Nothing the fit reads is
            # trained, and the encoder is convolutional, so any size serves one model
            # (`benchmarks/fit_size.py` measures accuracy and time per set by size).
            fit_image_size=ml_collections.FieldReference(None, field_type=tuple),
        )
    )


class ModelOutput(NamedTuple):
    """EAR-Net outputs for B sets of N images, P = N(N-1)/2 pairs (pairs.pair_indices).

    euler_logits: `[B, P, 3, num_bins]` float32, angles ordered (yaw, pitch, roll).
    relative_rotations: `[B, P, 3, 3]` float32, `R_ij = R_j R_i^T`.
    confidences: `[B, P]` float32 in (0, 1).
    rotations: `[B, N, 3, 3]` float32 absolute rotations from CARA, or None
        when called with `use_averaging=False`.
    ok: `[B]` bool from CARA (view graph connected, finite), or None.
    base_rotations: `[B, P, 3, 3]` float32 with `match_base`, the fit that the logits'
        angles are a residual on (`relative_rotations = R(angles) base`), else None.
    """

    euler_logits: jax.Array
    relative_rotations: jax.Array
    confidences: jax.Array
    rotations: jax.Array | None
    ok: jax.Array | None
    base_rotations: jax.Array | None = None


def _batch_norm(layer_names, train, dtype, name):
    return layer_set(layer_names).batch_norm(
        use_running_average=not train,
        momentum=_BN_MOMENTUM,
        epsilon=_BN_EPSILON,
        dtype=dtype,
        name=name,
    )


class BasicBlock(nn.Module):
    """torchvision BasicBlock: two 3x3 convs, 1x1 conv + BN shortcut when the shape changes."""

    features: int
    strides: int = 1
    layers: str = "flax"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, train):
        """`[M, h, w, C_in]` -> `[M, h / strides, w / strides, features]`.

        In training the layer set's `barrier` keeps each block's two ReLU outputs
        stored for the next convolutions' kernel gradients (identity in "flax")."""
        ls = layer_set(self.layers)
        conv = partial(nn.Conv, use_bias=False, dtype=self.dtype, kernel_init=_conv_init,
                       conv_general_dilated=ls.conv_general_dilated)
        pad1 = ((1, 1), (1, 1))  # symmetric, as torchvision (not XLA 'SAME')
        y = conv(self.features, (3, 3), strides=self.strides, padding=pad1, name="conv1")(x)
        bn1 = _batch_norm(self.layers, train, self.dtype, "bn1")
        y = nn.relu(bn1(y))
        if train:
            y = ls.barrier(y, bn1.variables["params"]["scale"])
        y = conv(self.features, (3, 3), padding=pad1, name="conv2")(y)
        bn2 = _batch_norm(self.layers, train, self.dtype, "bn2")
        y = bn2(y)
        if self.strides != 1 or x.shape[-1] != self.features:
            x = conv(self.features, (1, 1), strides=self.strides, padding="VALID",
                     name="downsample_conv")(x)
            x = _batch_norm(self.layers, train, self.dtype, "downsample_bn")(x)
        y = nn.relu(x + y)
        return ls.barrier(y, bn2.variables["params"]["scale"]) if train else y


class ResNetEncoder(nn.Module):
    """ResNet18 stem + layer1..layer3 (two BasicBlocks each): stride 16; with
    `num_layers=2`, stem + layer1..layer2: stride 8.

    frozen_blocks: the first k of the 1 + 2 num_layers units (stem, layer1_0, layer1_1,
        ..., layer3_1) run their BatchNorms on running averages even in training,
        and no gradient flows back through them (output stop_gradient-ed).
    """

    widths: Sequence[int] = (64, 128, 256)
    frozen_blocks: int = 0
    layers: str = "flax"
    dtype: Any = jnp.float32
    num_layers: int = 3

    @nn.compact
    def __call__(self, images, train):
        """RGB images `[M, H, W, 3]` in [0, 255] -> features
        `[M, ceil(H/16), ceil(W/16), widths[-1]]` (stride-2 steps with symmetric
        padding give ceil(n / 2) each); stride 8 and widths[1] with two layers."""
        units = 1 + 2 * self.num_layers
        if not 0 <= self.frozen_blocks <= units:
            raise ValueError(f"frozen_blocks must be in [0, {units}] for resnet18 with "
                             f"{self.num_layers} layers, got {self.frozen_blocks}")
        x = normalize_images(images, "resnet18").astype(self.dtype)
        frozen = self.frozen_blocks > 0
        ls = layer_set(self.layers)
        x = nn.Conv(self.widths[0], (7, 7), strides=2, padding=((3, 3), (3, 3)), use_bias=False,
                    dtype=self.dtype, kernel_init=_conv_init, name="conv1",
                    conv_general_dilated=ls.conv_general_dilated)(x)
        x = nn.relu(_batch_norm(self.layers, train and not frozen, self.dtype, "bn1")(x))
        x = ls.max_pool(x, (3, 3), (2, 2), ((1, 1), (1, 1)))  # pads with -inf
        x = jax.lax.stop_gradient(x) if frozen else x
        unit = 1
        stages = zip(self.widths[:self.num_layers], (1, 2, 2)[:self.num_layers], strict=True)
        for layer, (width, stride) in enumerate(stages, 1):
            for block in range(2):
                frozen = unit < self.frozen_blocks
                x = BasicBlock(width, stride if block == 0 else 1, self.layers, self.dtype,
                               name=f"layer{layer}_{block}")(x, train and not frozen)
                x = jax.lax.stop_gradient(x) if frozen else x
                unit += 1
        return x


CORRELATIONS = ("dot", "cosine")
CORRELATION_LAYOUTS = ("positions", "displacements")
# Added to the squared feature norm before the cosine correlation's rsqrt: a zero feature
# vector correlates as 0 and its gradient stays finite.
COSINE_EPSILON = 1e-6


def correlation_volume(f_i, f_j, kind="dot"):
    """4D correlation, channels = positions of the second image: the PFA's ("dot"), and
    the match fits' ("cosine": `match_base`, `pair_fit`).

    `[M, h, w, C]` x 2 -> `[M, h, w, h * w]` with
    `Q[m, h1, w1, h2 * w + w2] = <F_i[m, h1, w1], F_j[m, h2, w2]> / sqrt(C)` ("dot").
    The paper's sum over C channels grows like sqrt(C) (or C, since ReLU
    features are non-negative); dividing by sqrt(C) keeps the volume's scale
    independent of the encoder width, which stabilises training and keeps
    bfloat16 in range.

    "cosine" correlates unit feature vectors (`Q` in [-1, 1]): the volume then says how
    alike two positions are, not how strong their features are. As the PFA's input it
    trailed "dot" on validation, and the option was retired (docs/experiments.md,
    "Retired options").
    """
    if kind == "cosine":
        f_i, f_j = (f * jax.lax.rsqrt(jnp.sum(jnp.square(f), -1, keepdims=True)
                                      + COSINE_EPSILON) for f in (f_i, f_j))
        scale = 1.0
    elif kind == "dot":
        scale = 1.0 / math.sqrt(f_j.shape[-1])
    else:
        raise ValueError(f"correlation must be one of {CORRELATIONS}, got {kind!r}")
    m, h, w, c = f_j.shape
    q = jnp.einsum("mabc,mxyc->mabxy", f_i, f_j) * scale
    return q.reshape(m, h, w, h * w)


def check_correlation_layout(layout, max_displacement=None):
    """ValueError for an unknown `correlation_layout`, or a `max_displacement` given with
    the positions layout (which it does not bound); the Flax and torch heads both call it."""
    if layout not in CORRELATION_LAYOUTS:
        raise ValueError(f"correlation_layout must be one of {CORRELATION_LAYOUTS}, "
                         f"got {layout!r}")
    if max_displacement is not None and layout != "displacements":
        raise ValueError("max_displacement bounds the displacements layout; "
                         f"correlation_layout is {layout!r}")


def displacement_range(h, w, max_displacement=None):
    """The largest offsets `(Dy, Dx)` that a displacement volume of an `h x w` map holds:
    `max_displacement` clipped to the map, or `(h - 1, w - 1)` without it."""
    if max_displacement is None:
        return h - 1, w - 1
    dy, dx = (int(d) for d in max_displacement)
    if dy < 0 or dx < 0:
        raise ValueError(f"max_displacement must be >= 0, got {tuple(max_displacement)}")
    return min(dy, h - 1), min(dx, w - 1)


@functools.cache
def displacement_index(h, w, max_displacement=None):
    """Gather table of `displacement_volume`: `[h, w, (2 Dy + 1)(2 Dx + 1)]` int32,
    read-only (cached: the torch module reads it on every forward); `(Dy, Dx) =
    displacement_range(h, w, max_displacement)`, `(h - 1, w - 1)` by default.

    Entry `[a, b, (dy + Dy) * (2 Dx + 1) + dx + Dx]` is the flat position
    `(a + dy) * w + b + dx` of the second image, or `h * w` (a zero column) where that
    position lies outside the map.
    """
    dy_max, dx_max = displacement_range(h, w, max_displacement)
    a, b, dy, dx = np.meshgrid(np.arange(h), np.arange(w), np.arange(-dy_max, dy_max + 1),
                               np.arange(-dx_max, dx_max + 1), indexing="ij")
    y, x = a + dy, b + dx
    inside = (y >= 0) & (y < h) & (x >= 0) & (x < w)
    index = np.where(inside, y * w + x, h * w).reshape(h, w, -1).astype(np.int32)
    index.flags.writeable = False
    return index


def displacement_volume(q, max_displacement=None):
    """Re-index a correlation volume by displacement: `[M, h, w, h * w]` ->
    `[M, h, w, (2 Dy + 1)(2 Dx + 1)]` (`displacement_index`), channel `(dy, dx)` =
    correlation of position (a, b) with (a + dy, b + dx), 0 outside the map.

    In the paper's layout a channel names an absolute position of the second image, and
    the PFA's convolutions, shared over the first image's positions, cannot tell which
    position they sit at: they see where the second image matches, not how far the
    match moved. A camera rotation moves matches by about the same offset wherever
    they are (yaw, pitch) or by a field that turns (roll), whatever the scene shows;
    indexed by offset, the same rotation gives the same channels in any room.
    """
    m, h, w, _ = q.shape
    padded = jnp.concatenate([q, jnp.zeros((m, h, w, 1), q.dtype)], axis=-1)
    bound = None if max_displacement is None else tuple(max_displacement)  # cache key
    index = jnp.asarray(displacement_index(h, w, bound))
    return jnp.take_along_axis(padded, jnp.broadcast_to(index, (m, *index.shape)), axis=-1)


def both_ways(a, b):
    """Pairs `(a, b)` `[M, ...]` each -> `([a; b], [b; a])` `[2M, ...]`: every pair as
    (i, j) and as (j, i)."""
    return jnp.concatenate([a, b]), jnp.concatenate([b, a])


def reads_intrinsics(model):
    """Whether a model (an EARNet, or its config) reads the images' K: `pair_fit` or
    `match_intrinsics` (missing fields: no)."""
    return bool(getattr(model, "pair_fit", None) or getattr(model, "match_intrinsics", None))


class PairHead(nn.Module):
    """PFA (correlation + residual block + average pool) and the dual-branch decoder."""

    num_bins: int = 360
    pfa_width: int = 512
    correlation_layout: str = "positions"
    max_displacement: Sequence[int] | None = None
    match_base: bool = False
    match_focal: float = 0.95
    rotation_hidden: int = 512
    confidence_hidden: Sequence[int] = (512, 256)
    confidence_init: str = "zero"
    confidence_scale: float = 1000.0
    decoding_window: int = 0
    layers: str = "flax"
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, f_i, f_j, train, intrinsics=None, image_hw=None):
        """Feature pairs `[M, h, w, C]` x 2 -> (euler_logits `[M, 3, num_bins]`,
        relative_rotations `[M, 3, 3]`, confidences `[M]`, base rotations `[M, 3, 3]` or
        None: `ModelOutput.base_rotations`), all float32. intrinsics: `(k_i, k_j)`
        `[M, 3, 3]` each on the pixel grid of `image_hw` images, the cameras of the match
        base's fit (None: a centred camera of `match_focal` image widths)."""
        base = None
        if self.match_base:
            base, inliers = match_rotation.fitted_rotations(
                correlation_volume(f_i, f_j, "cosine"), f_i.shape[2], self.match_focal,
                intrinsics=intrinsics, image_hw=image_hw)
        q = correlation_volume(f_i.astype(self.dtype), f_j.astype(self.dtype))
        check_correlation_layout(self.correlation_layout, self.max_displacement)
        if self.correlation_layout == "displacements":
            q = displacement_volume(q, self.max_displacement)
        x = BasicBlock(self.pfa_width, 1, self.layers, self.dtype, name="pfa")(q, train)
        x = jnp.mean(x, axis=(1, 2))  # [M, pfa_width]
        if self.match_base:
            fit = jnp.concatenate([geometry.log_so3(base), inliers[:, None]], -1)
            fit = _batch_norm(self.layers, train, self.dtype, "match_bn")(fit.astype(x.dtype))
            x = jnp.concatenate([x, fit], -1)  # [M, pfa_width + 4]

        dense = partial(nn.Dense, dtype=self.dtype, kernel_init=_dense_init)
        r = nn.relu(dense(self.rotation_hidden, name="rotation_fc1")(x))
        logits = dense(3 * self.num_bins, name="rotation_fc2")(r)
        logits = logits.astype(jnp.float32).reshape(-1, 3, self.num_bins)
        angles = geometry.expected_angle(logits, self.decoding_window)  # [M, 3]
        rel = geometry.euler_to_matrix(angles)
        if self.match_base:
            rel = rel @ base

        c = x
        for k, width in enumerate(self.confidence_hidden, 1):
            c = nn.relu(dense(width, name=f"confidence_fc{k}")(c))
        if self.confidence_init == "zero":
            last = dense(1, kernel_init=nn.initializers.zeros,
                         name=f"confidence_fc{len(self.confidence_hidden) + 1}")
            c_logits = last(c).astype(jnp.float32)
        elif self.confidence_init == "scaled":
            last = dense(1, name=f"confidence_fc{len(self.confidence_hidden) + 1}")
            c_logits = last(c).astype(jnp.float32) / self.confidence_scale
        else:
            raise ValueError(f"confidence_init must be 'zero' or 'scaled', "
                             f"got {self.confidence_init!r}")
        return logits, rel, jax.nn.sigmoid(c_logits[:, 0]), base


class EARNet(nn.Module):
    """End-to-end absolute rotations from image sets (paper Fig. 2).

    encoder_name: "resnet18" (`widths` apply) or "efficientnet_lite0" (fixed
    widths, 112 channels; `widths` unused). Config key `encoder` (a field
    cannot share the submodule's name "encoder").
    """

    encoder_name: str = "resnet18"
    frozen_blocks: int = 0
    feature_stride: int = 16
    num_bins: int = 360
    widths: Sequence[int] = (64, 128, 256)
    pfa_width: int = 512
    correlation_layout: str = "positions"
    max_displacement: Sequence[int] | None = None
    match_base: bool = False
    match_focal: float = 0.95
    match_intrinsics: bool = False
    pair_fit: str | None = None
    pair_fit_matches: int = 1024
    pair_fit_directions: int = 64
    pair_fit_confidence: str = "head"
    pair_fit_robust: str | None = None
    rotation_hidden: int = 512
    confidence_hidden: Sequence[int] = (512, 256)
    confidence_init: str = "zero"
    confidence_scale: float = 1000.0
    decoding_window: int = 0
    symmetric_pairs: bool = False
    num_iterations: int = 3
    weighting: str = "confidence"
    robust: str | None = None
    robust_alpha_deg: float = 5.0
    layers: str = "flax"
    dtype: Any = jnp.float32

    def setup(self):
        if self.feature_stride not in FEATURE_STRIDES:
            raise ValueError(f"feature_stride must be one of {tuple(FEATURE_STRIDES)}, "
                             f"got {self.feature_stride}")
        resnet_layers, lite0_blocks = FEATURE_STRIDES[self.feature_stride]
        if self.pair_fit is not None and (self.pair_fit not in PAIR_FITS
                                          or self.encoder_name != "efficientnet_lite0"):
            raise ValueError(f"pair_fit must be None or one of {PAIR_FITS}, with the "
                             f"efficientnet_lite0 encoder (its stride-2 blocks_0); got "
                             f"{self.pair_fit!r} with {self.encoder_name!r}")
        if self.pair_fit_confidence not in PAIR_FIT_CONFIDENCES:
            raise ValueError(f"pair_fit_confidence must be one of {PAIR_FIT_CONFIDENCES}, "
                             f"got {self.pair_fit_confidence!r}")
        check_robust(self.pair_fit_robust)
        if self.encoder_name == "resnet18":
            self.encoder = ResNetEncoder(tuple(self.widths), self.frozen_blocks, self.layers,
                                         self.dtype, num_layers=resnet_layers)
        elif self.encoder_name == "efficientnet_lite0":
            self.encoder = efficientnet.EfficientNetLite0(num_blocks=lite0_blocks,
                                                          frozen_blocks=self.frozen_blocks,
                                                          fine_block=0 if self.pair_fit else None,
                                                          layers=self.layers, dtype=self.dtype)
        else:
            raise ValueError(f"unknown encoder {self.encoder_name!r}; valid: {ENCODERS}")
        self.pair_head = PairHead(
            num_bins=self.num_bins,
            pfa_width=self.pfa_width,
            correlation_layout=self.correlation_layout,
            max_displacement=self.max_displacement,
            match_base=self.match_base,
            match_focal=self.match_focal,
            rotation_hidden=self.rotation_hidden,
            confidence_hidden=tuple(self.confidence_hidden),
            confidence_init=self.confidence_init,
            confidence_scale=self.confidence_scale,
            decoding_window=self.decoding_window,
            layers=self.layers,
            dtype=self.dtype,
        )

    def cara_options(self, train=False):
        """The model's own averaging settings (`CaraOptions.from_model_config` of its
        fields): with `pair_fit` at inference, `pair_fit_robust`'s, else `robust`'s."""
        return CaraOptions.from_model_config(dict(
            num_iterations=self.num_iterations, weighting=self.weighting, robust=self.robust,
            robust_alpha_deg=self.robust_alpha_deg, pair_fit=self.pair_fit and not train,
            pair_fit_robust=self.pair_fit_robust))

    def encode(self, images, train=False):
        """RGB images `[M, H, W, 3]` in [0, 255] -> features `[M, ceil(H/s), ceil(W/s), C]`,
        s = feature_stride; C = widths[-1] (resnet18) or 112 (efficientnet_lite0) at
        stride 16, widths[1] or 40 at stride 8."""
        return self.encode_with_fine(images, train)[0]

    def encode_with_fine(self, images, train=False):
        """`encode`'s features, and with `pair_fit` Lite0's stride-2 blocks_0 features
        `[M, ceil(H/2), ceil(W/2), 16]` that `fit_pairs` refines its matches on (else
        None)."""
        out = self.encoder(images, train)
        return out if self.pair_fit else (out, None)

    def fit_pairs(self, f_i, f_j, fine_i, fine_j, rel, conf, image_hw, intrinsics=None):
        """`pair_fit` at inference: the pairs' rotations `rel [M, 3, 3]` refitted to the
        mutual matches of `f_i, f_j [M, h, w, C]` refined on `fine_i, fine_j` (from
        `encode_with_fine`), for images of `image_hw` pixels -> (rotations `[M, 3, 3]`,
        confidences `[M]`: `conf`, or the fit's inlier shares with
        `pair_fit_confidence="inliers"`, at least MIN_FIT_CONFIDENCE). A pair whose fit
        holds less than MIN_FIT_SHARE keeps `rel` (and MIN_FIT_CONFIDENCE).
        intrinsics: `(k_i, k_j)` `[M, 3, 3]` each, the pairs' cameras on that pixel grid;
        None: a centred camera of `match_focal` image widths. The features may be of
        images larger than the head's (`fit_image_size`): nothing here is learned.

        Each pair is fitted both ways, (i, j) and (j, i), the nearest rotation to
        `R_ij + R_ji^T` kept and the two shares averaged: the matches and their
        refinement depend on which image is first, and so a set's estimates would
        depend on its order (as `symmetric_pairs` averts for the head's). The
        correlations are formed MATCH_CHUNK_FLOATS at a time, so that memory stays
        bounded at camera resolutions ((h w)^2 floats a pair).
        """
        m, h, w, _ = f_i.shape
        fine_hw = fine_i.shape[1:3]

        def matches(features):  # one pair (lax.map vmaps it over a chunk)
            f_a, f_b, fine_a, fine_b = (x[None] for x in features)
            q = jax.lax.stop_gradient(correlation_volume(f_a, f_b, "cosine")
                                      .astype(jnp.float32))
            second, mutual = match_rotation.mutual_matches(q.reshape(-1, h * w, h * w), w)
            fine_a, fine_b = (jax.lax.stop_gradient(
                f / jnp.linalg.norm(f, axis=-1, keepdims=True)).astype(jnp.float32)
                for f in (fine_a, fine_b))
            _, matched, valid = match_rotation.refined_matches(second, fine_a, fine_b)
            return matched[0], (valid & jnp.repeat(mutual, matched.shape[1] // (h * w), 1))[0]

        both = (*both_ways(f_i, f_j), *both_ways(fine_i, fine_j))
        matched, valid = jax.lax.map(matches, both,
                                     batch_size=max(1, MATCH_CHUNK_FLOATS // (h * w) ** 2))
        first = match_rotation.fine_cells(h, w, fine_hw[0] // h) + 0.5
        start = jnp.concatenate([rel, jnp.swapaxes(rel, -1, -2)])
        if intrinsics is not None:
            intrinsics = both_ways(*intrinsics)
        rotations, shares = relative_pose.fitted_rotations(
            first, matched, valid, start, fine_hw, self.match_focal, image_hw[1],
            self.pair_fit_matches, self.pair_fit_directions, intrinsics, image_hw)
        fitted = geometry.project_to_so3(rotations[:m] + jnp.swapaxes(rotations[m:], -1, -2))
        share = 0.5 * (shares[:m] + shares[m:])
        kept = share < MIN_FIT_SHARE  # too few inliers: the head's, not a wrong fit
        rel = jnp.where(kept[:, None, None], rel, fitted)
        if self.pair_fit_confidence == "inliers":
            conf = jnp.where(kept, MIN_FIT_CONFIDENCE, jnp.maximum(share, MIN_FIT_CONFIDENCE))
        return rel, conf

    def decode_pairs(self, f_i, f_j, train=False, intrinsics=None, image_hw=None):
        """Feature pairs `[M, h, w, C]` x 2 -> (euler_logits `[M, 3, B]`,
        relative_rotations `[M, 3, 3]`, confidences `[M]`).

        intrinsics: `(k_i, k_j)` `[M, 3, 3]` each, the pairs' cameras on the pixel grid of
        the head's `image_hw` images, read by the match base with `match_intrinsics`
        (`head_intrinsics`); else, or None, the base assumes `match_focal`.

        `symmetric_pairs` (at inference, `train=False`): the head also reads every pair
        as (j, i), and the pair's rotation is the nearest rotation to `R_ij + R_ji^T`,
        its confidence the mean of both: then a set's estimates do not depend on the
        order of its images (`benchmarks/rotation_bias.py` measures what the order
        changes without it). The logits stay those of (i, j); the pair head's work
        doubles. Training reads each pair once, as the pipeline orders it
        (`data.random_image_order` gives both orders): the option changes no training
        step, only what validation (and so model selection) and the predictor see.
        """
        return self._decode_pairs(f_i, f_j, train, intrinsics, image_hw)[:3]

    def _decode_pairs(self, f_i, f_j, train, intrinsics, image_hw):
        """`decode_pairs` and the base rotations of the logits of (i, j) (`PairHead`)."""
        if not self.match_intrinsics:
            intrinsics = None
        if not self.symmetric_pairs or train:
            return self.pair_head(f_i, f_j, train, intrinsics, image_hw)
        m = f_i.shape[0]
        if intrinsics is not None:
            intrinsics = both_ways(*intrinsics)
        logits, rel, conf, base = self.pair_head(*both_ways(f_i, f_j), train, intrinsics,
                                                 image_hw)
        rel = geometry.project_to_so3(rel[:m] + jnp.swapaxes(rel[m:], -1, -2))
        return logits[:m], rel, 0.5 * (conf[:m] + conf[m:]), None if base is None else base[:m]

    def __call__(self, images, train, use_averaging=True, intrinsics=None, fit_images=None,
                 head_intrinsics=None):
        """Image sets `[B, N, H, W, 3]` (RGB in [0, 255], uint8 or float32) -> ModelOutput.

        fit_images: the same sets at another size `[B, N, H', W', 3]` (`fit_image_size`)
        that `pair_fit` matches and fits on (None: `images`); the head reads `images`.
        intrinsics: `[B, N, 3, 3]` K on the pixel grid of the images the fit reads, read
        by `pair_fit` (None: a centred camera of `match_focal` image widths).
        head_intrinsics: `[B, N, 3, 3]` K on the pixel grid of `images`, read by the match
        base with `match_intrinsics` (training too, so that the head learns on the base
        it will be given); None: `intrinsics` where the fit reads `images`, else the
        base's centred camera of `match_focal` widths.

        Any H, W: the features are ceil(H/s) x ceil(W/s) (`encode`), and the pair head's
        parameters fit the size they were built for. The encoder sees each
        image once (as one `[B*N, ...]` batch); the P pairs of every set are
        gathered from the features and go through the pair head as one
        `[B*P, ...]` batch. `use_averaging=False` (pair pretraining) skips
        CARA: `rotations` and `ok` are None.
        """
        b, n, h, w, _ = images.shape
        feats, fine = self.encode_with_fine(images.reshape(b * n, h, w, 3), train)
        i, j = pair_indices(n)
        p = len(i)

        def pairs(x):
            x = x.reshape(b, n, *x.shape[1:])
            return x[:, i].reshape(b * p, *x.shape[2:]), x[:, j].reshape(b * p, *x.shape[2:])

        f_i, f_j = pairs(feats)
        if head_intrinsics is None and fit_images is None:
            head_intrinsics = intrinsics
        head_k = None if head_intrinsics is None else pairs(head_intrinsics.reshape(b * n, 3, 3))
        logits, rel, conf, base = self._decode_pairs(f_i, f_j, train, head_k, (h, w))
        if self.pair_fit and not train:
            fit_hw = (h, w)
            if fit_images is not None:
                fit_hw = fit_images.shape[2:4]
                feats, fine = self.encode_with_fine(fit_images.reshape(b * n, *fit_hw, 3))
            rel, conf = self.fit_pairs(*pairs(feats), *pairs(fine), rel, conf, fit_hw,
                                       None if intrinsics is None
                                       else pairs(intrinsics.reshape(b * n, 3, 3)))
        logits = logits.reshape(b, p, 3, self.num_bins)
        rel = rel.reshape(b, p, 3, 3)
        conf = conf.reshape(b, p)
        if base is not None:
            base = base.reshape(b, p, 3, 3)
        if not use_averaging:
            return ModelOutput(logits, rel, conf, None, None, base)
        result = averaging.cara(rel, conf, self.cara_options(train))
        return ModelOutput(logits, rel, conf, result.rotations, result.ok, base)


def build_model(model_config, devices=None):
    """EARNet from a ConfigDict with the keys of `default_model_config()`: its fields, with
    `encoder` as `encoder_name`; the input-side keys (`INPUT_KEYS`) are ignored.

    `layers` ("auto", "flax", "cpu"; absent: "auto") is resolved for `devices`, the
    devices the model will run on (default `jax.devices()`, where an unsharded `jit`
    runs); the layer set is made here, before any tracing (the CPU set builds its
    native library once).
    """
    kwargs = {k: v for k, v in model_config.to_dict().items() if k not in INPUT_KEYS}
    kwargs["layers"] = layers.resolve(kwargs.get("layers", "auto"),
                                      jax.devices() if devices is None else list(devices))
    layer_set(kwargs["layers"])
    if kwargs.get("max_displacement") is not None:
        kwargs["max_displacement"] = tuple(kwargs["max_displacement"])
    kwargs.update(encoder_name=kwargs.pop("encoder"),
                  widths=tuple(kwargs["widths"]),
                  confidence_hidden=tuple(kwargs["confidence_hidden"]),
                  dtype=jnp.dtype(kwargs["dtype"]))
    return EARNet(**kwargs)


def pfa_input_channels(model_config, image_size):
    """The PFA's input channels for `(H, W)` images (what `init_variables` builds and
    `torch.modules.feature_positions` reads back): h w ("positions") or (2 Dy + 1)(2 Dx + 1)
    ("displacements", `displacement_range`); h, w = ceil(H/s), ceil(W/s), s = `feature_stride`."""
    stride = model_config.get("feature_stride", 16)
    h, w = (-(-size // stride) for size in image_size)
    if model_config.correlation_layout == "displacements":
        dy, dx = displacement_range(h, w, model_config.get("max_displacement"))
        return (2 * dy + 1) * (2 * dx + 1)
    return h * w


def init_variables(model, key, num_images, image_size, compiler_options=None):
    """Initial `{"params", "batch_stats"}` for `[1, num_images, H, W, 3]` inputs.

    `image_size` is `(H, W)`: the PFA's input channels (`pfa_input_channels`) depend on
    it, so the parameters fit one image size. Averaging is skipped (no parameters).
    `compiler_options` go to `jax.jit` (XLA options, e.g. a test's cheaper compile).
    """
    images = jnp.zeros((1, num_images, *image_size, 3), jnp.float32)
    model = model.clone(pair_fit=None)  # it has no parameters, and tracing it costs
    return jax.jit(partial(model.init, train=False, use_averaging=False),
                   compiler_options=compiler_options)(key, images)

