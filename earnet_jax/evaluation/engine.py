"""The paper's evaluation protocol (Sec. 4.1): the one engine behind evaluate.py's setups
(`evaluators.py`) and training's periodic and final evaluations.

Protocol: for each image set the estimated rotations are gauge-aligned to the
ground truth (`geometry.align_rotations`, Eq. 9) and every camera's error is
the angle of `R^_i^T R_i S*` in degrees. A table row reports mean / median
error and Acc@10deg over the cameras of the successful sets, and NS/NT: a set
fails when its view graph is disconnected (`ok` False) or its output is not
finite (`metrics.ErrorAccumulator`). Failed sets are counted, never dropped
silently. Timings are split into model (network forward) and averaging, in
seconds per set (paper Table 2); compilation is excluded (a new input shape is
run once untimed), and times are per batch divided by its number of sets (use
batch size 1 for the paper's setting).

A row's method (`Method`) is CARA with some options on the model's relative
rotations and confidences, or the identity (every absolute rotation I, scored
with the same alignment and accumulator on the same sets: the floor a learned
model must beat). The ablations (`VARIANTS`, paper Tables 5 and 6) start
from the model's own CARA (`CaraOptions.from_model_config`: a model trained
with `e2e.weighting=gm` is evaluated with its Geman-McClure averaging) and
override fields:
  EAR-Net         the model's own averaging (confidences and CAI for EAR-Net).
  w/o confidence  all weights 1 (tree and CAO), no robust loss.
  w/o CAI         random initial rotations, metrics averaged over seeds.
  EAR-Net-l2/Cau/GM  weights 1 times IRLS robust weights (alpha = the model's
                  robust_alpha_deg) instead of the learned confidences.
The classical baseline (`classical.py`: SIFT+MNN+5-point, then
Chatterjee-Govindu L1 + IRLS-GM) is scored on the same sets at the original
resolution (`evaluate_classical`).

Data parallel like training: `Predictor` runs on a one-axis mesh (batches
split on 'data', variables replicated), batches are padded to one size and
the per-set results of every process gathered, so the same `evaluate_sets`
serves one device and many processes.
"""

import dataclasses
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh

from earnet_jax import geometry
from earnet_jax import sharding as sharding_lib
from earnet_jax import view_pairs as pairs
from earnet_jax.averaging import dense as averaging
from earnet_jax.averaging.options import CaraOptions
from earnet_jax.data import intrinsics as intrinsics_lib
from earnet_jax.data import resize
from earnet_jax.evaluation import classical, metrics
from earnet_jax.models import earnet as model_lib

# name -> CARA overrides of the model's own options, and "init" ("random" variants are
# run with several seeds).
VARIANTS = {
    "EAR-Net": dict(),
    "w/o confidence": dict(weighting="uniform", robust=None),
    "w/o CAI": dict(init="random"),
    "EAR-Net-l2": dict(weighting="uniform", robust="l2"),
    "EAR-Net-Cau": dict(weighting="uniform", robust="cauchy"),
    "EAR-Net-GM": dict(weighting="uniform", robust="gm"),
}
CORRUPTION_VARIANTS = ("EAR-Net", "w/o confidence", "w/o CAI")
CLASSICAL_NAME = "SIFT+MNN+IRLS-GM"
IDENTITY_NAME = "identity"


@dataclasses.dataclass(frozen=True)
class Method:
    """How one table row predicts absolute rotations from the model's outputs.

    options: the CARA options, or None for the identity prediction (no model).
    init: CARA's start, "tree" (CAI) or "random" (needs a key per seed).
    num_seeds: independent runs (random init); the row averages them.
    """

    options: CaraOptions | None
    init: str = "tree"
    num_seeds: int = 1


IDENTITY = Method(None)


def variant_method(name, model_config, num_seeds=1):
    """The `Method` of variant `name` (`VARIANTS`) for a model of `model_config`."""
    overrides = dict(VARIANTS[name])
    init = overrides.pop("init", "tree")
    return Method(CaraOptions.from_model_config(model_config, **overrides), init,
                  num_seeds if init == "random" else 1)


def model_row_name(model_config):
    """A trained model's name from the averaging it was trained with (training's
    `e2e.weighting`): "EAR-Net" (confidences), "EAR-Net-uniform", "EAR-Net-l2",
    "EAR-Net-cauchy", "EAR-Net-gm"; confidences with a robust loss give
    "EAR-Net-confidence-<loss>"."""
    options = CaraOptions.from_model_config(  # the averaging trained, not the fit's
        model_config, robust=model_config.get("robust"))
    if options.robust is None:
        return "EAR-Net" if options.weighting == "confidence" else "EAR-Net-uniform"
    prefix = "EAR-Net-confidence" if options.weighting == "confidence" else "EAR-Net"
    return f"{prefix}-{options.robust}"


def single_device_mesh():
    """A 'data' mesh of this process's first device (evaluate.py's setting)."""
    return Mesh(np.asarray(jax.local_devices()[:1]), (sharding_lib.DATA_AXIS,))


def identity_errors_deg(gt):
    """Per-camera errors of the identity prediction (every `R_i = I`) after gauge
    alignment, degrees. `[..., N, 3, 3] -> [..., N]`."""
    gt = jnp.asarray(gt, jnp.float32)
    return metrics.rotation_errors_deg(jnp.broadcast_to(jnp.eye(3), gt.shape), gt)


def relative_errors_deg(rel, gt_rotations):
    """Angle between predicted and true `R_ij = R_j R_i^T`, degrees.

    `[B, P, 3, 3], [B, N, 3, 3] -> [B, P]`.
    """
    i, j = pairs.pair_indices(gt_rotations.shape[-3])
    gt_rel = geometry.relative_rotations(gt_rotations, i, j)
    return jnp.degrees(geometry.geodesic_angle(rel, gt_rel))


class Predictor:
    """Jitted pieces of one model on a mesh, compiled once per input shape and method.

    model: a flax module (`model.build_model`) whose `apply(variables, images,
    train=False, use_averaging=False)` gives relative rotations `[B, P, 3, 3]`
    and confidences `[B, P]`; None for an identity-only evaluation. A model with
    `pair_fit` fits with the sets' K where the batches carry them. head_input:
    `((H, W), keep_aspect_ratio)` of the head when the batches hold the images at the
    fit's own size (`model.fit_image_size`, `inference.fit_input_size`): they are resized
    to it inside, as the predictor does, and the fit reads them as given. Every
    call takes global arrays split on 'data' (`sharding.global_batch`) and
    replicated variables; times are wall seconds with the result on device.
    """

    def __init__(self, model, mesh=None, head_input=None):
        self.mesh = mesh or single_device_mesh()
        batch = sharding_lib.batch_sharding(self.mesh)
        replicated = sharding_lib.replicated_sharding(self.mesh)
        self._batch, self._replicated = batch, replicated
        self.reads_intrinsics = model_lib.reads_intrinsics(model)
        if model is not None:
            def pair_outputs(variables, images, intrinsics):
                fit = dict(intrinsics=intrinsics) if self.reads_intrinsics else {}
                if head_input is not None:
                    fit["fit_images"] = images
                    if self.reads_intrinsics and intrinsics is not None:
                        move = intrinsics_lib.resized_intrinsics(
                            np.eye(3), images.shape[2:4], *head_input)
                        fit["head_intrinsics"] = jnp.asarray(move, jnp.float32) @ intrinsics
                    images = resize.resize_images(images, *head_input)
                out = model.apply(variables, images, train=False, use_averaging=False, **fit)
                return out.relative_rotations, out.confidences

            self._pairs = jax.jit(pair_outputs, in_shardings=(replicated, batch, batch),
                                  out_shardings=(batch, batch))
        self._averagers = {}
        self._scorers = {}
        self._seen = set()

    def _warm(self, tag, fn, *args):
        """Runs `fn` once untimed for every new (tag, shapes), so timings exclude compiling."""
        sig = (tag, *(getattr(a, "shape", None) for a in args))
        if sig not in self._seen:
            jax.block_until_ready(fn(*args))
            self._seen.add(sig)

    def pairs(self, variables, images, intrinsics=None):
        """`(rel [B, P, 3, 3], conf [B, P], seconds)` of images `[B, N, H, W, 3]` (with their
        K `[B, N, 3, 3]` on that grid, or None: the model's `match_focal`)."""
        self._warm("pairs", partial(self._pairs, variables), images, intrinsics)
        start = time.perf_counter()
        rel, conf = jax.block_until_ready(self._pairs(variables, images, intrinsics))
        return rel, conf, time.perf_counter() - start

    def average(self, method, rel, conf, key):
        """`(rotations [B, N, 3, 3], ok [B], seconds)` of a CARA `method`; key: PRNG key of
        the random init (ignored by "tree")."""
        cache_key = (method.options, method.init)
        if cache_key not in self._averagers:
            random_init = method.init == "random"

            def solve(rel, conf, key):
                result = averaging.cara(rel, conf, method.options, init=method.init,
                                        key=key if random_init else None)
                return result.rotations, result.ok

            self._averagers[cache_key] = jax.jit(
                solve, in_shardings=(self._batch, self._batch, self._replicated),
                out_shardings=(self._batch, self._batch))
        fn = self._averagers[cache_key]
        self._warm(cache_key, fn, rel, conf, key)
        start = time.perf_counter()
        rotations, ok = jax.block_until_ready(fn(rel, conf, key))
        return rotations, ok, time.perf_counter() - start

    def _scorer(self, kind, scored):
        """Jitted per-camera errors `[B, scored]` of the first `scored` cameras."""
        if (kind, scored) not in self._scorers:
            if kind == "identity":
                def fn(gt):
                    return identity_errors_deg(gt[:, :scored])
            elif kind == "rotations":
                def fn(rotations, gt):
                    return metrics.rotation_errors_deg(rotations[:, :scored], gt[:, :scored])
            else:  # relative rotations, all pairs
                fn = relative_errors_deg
            self._scorers[kind, scored] = jax.jit(fn, out_shardings=self._batch)
        return self._scorers[kind, scored]

    def rotation_errors(self, rotations, gt, scored):
        """Errors `[B, scored]` (degrees) of rotations `[B, N, 3, 3]` against gt `[B, N', 3, 3]`."""
        return self._scorer("rotations", scored)(rotations, gt)

    def identity_errors(self, gt, scored):
        """Errors `[B, scored]` (degrees) of the identity prediction on gt `[B, N, 3, 3]`."""
        return self._scorer("identity", scored)(gt)

    def relative_errors(self, rel, gt):
        """`relative_errors_deg` `[B, P]` of rel `[B, P, 3, 3]` against gt `[B, N, 3, 3]`."""
        return self._scorer("relative", None)(rel, gt)


class TableAccumulator:
    """Errors and timings of one table row (one method on one group of sets).

    For a method with several seeds, one `ErrorAccumulator` per seed; the
    summary averages mean / median / Acc@10 over seeds and reports NS/NT of
    the first seed plus every seed's NS (`ns_per_seed`).
    """

    def __init__(self, num_seeds=1):
        self.errors = [metrics.ErrorAccumulator() for _ in range(num_seeds)]
        self.model_seconds = 0.0
        self.averaging_seconds = 0.0
        self.num_sets = 0

    def add(self, errors, ok, seed=0):
        """errors `[B, N]` degrees, ok `[B]` of seed `seed`."""
        self.errors[seed].add(errors, ok)

    def add_time(self, model_seconds, averaging_seconds, num_sets):
        self.model_seconds += model_seconds
        self.averaging_seconds += averaging_seconds
        self.num_sets += num_sets

    def summary(self):
        """dict(mean, median, acc10, ns, nt) (+ per-seed NS and means), and model_s,
        averaging_s, total_s (seconds per set) when timed."""
        parts = [e.summary() for e in self.errors]
        out = {k: float(np.mean([p[k] for p in parts])) for k in ("mean", "median", "acc10")}
        out.update(ns=parts[0]["ns"], nt=parts[0]["nt"])
        if len(parts) > 1:
            out.update(seeds=len(parts), ns_per_seed=[p["ns"] for p in parts],
                       mean_per_seed=[p["mean"] for p in parts])
        if self.num_sets:
            sets = self.num_sets
            out.update(model_s=self.model_seconds / sets,
                       averaging_s=self.averaging_seconds / sets,
                       total_s=(self.model_seconds + self.averaging_seconds) / sets)
        return out


def num_inliers(sets, n, row=0):
    """How many leading images of set `row` (of `n` used) are not appended outliers.

    Corrupted sets append their outlier images after the original ones;
    errors are scored (and gauge-aligned) on the original images only, since
    an outlier's ground truth lives in another scan's world frame.
    """
    if "outlier" not in sets:
        return n
    return int(np.sum(~np.asarray(sets["outlier"])[row, :n]))


def _pad(x, size):
    """Pads the leading axis of `x` to `size` by repeating its last entry."""
    extra = size - len(x)
    return x if extra <= 0 else np.pad(x, [(0, extra)] + [(0, 0)] * (x.ndim - 1), mode="edge")


def evaluate_sets(predictor, variables, batches, methods, *, batch_size=None, max_sets=0,
                  max_batches=None, num_images=None, seed=0, with_extras=False):
    """Every method's row on the image sets of `batches`, the network run once per batch.

    predictor: `Predictor` (its model may be None when every method is the identity).
    variables: the model's `{"params", "batch_stats"}` (replicated on the
        predictor's mesh, or host arrays on one device); None for identity only.
    batches: iterable of this process's pipeline batches: images `[B, N, H, W, 3]`
        (not needed for the identity), rotations `[B, N, 3, 3]`, optionally
        outlier `[B, N]`; every set of a batch has the same number of outliers.
    methods: row name -> `Method`.
    batch_size: sets per process and batch; shorter batches are padded to it so
        the jitted functions keep one shape, the padded sets dropped (None: the
        first batch's size).
    max_sets, max_batches: stop after this many sets / batches (0 / None: all).
    num_images: use only the first n images of each set (corruption levels);
        errors are scored on the images that are not appended outliers.
    Returns `(tables, extras)`: tables: name -> TableAccumulator; extras (None
    unless with_extras): numpy `rel_errors [M]`, `confidences [M]` (all pairs of
    all sets) and `first_set` (dense `[N, N]` confidence and error matrices of
    set 0, and its outlier flags when the batches have them).
    """
    tables = {name: TableAccumulator(m.num_seeds) for name, m in methods.items()}
    use_model = any(m.options is not None for m in methods.values())
    rel_errors, confidences, first_set = [], [], None
    key = jax.random.PRNGKey(seed)
    done = 0
    for k, batch in enumerate(batches):
        if max_batches is not None and k >= max_batches:
            break
        gt = np.asarray(batch["rotations"])[:max_sets - done if max_sets else None, :num_images]
        valid, n = gt.shape[:2]
        batch_size = batch_size or valid
        scored = num_inliers(batch, n)
        arrays = dict(gt=_pad(gt, batch_size).astype(np.float32))
        if use_model:
            images = np.asarray(batch["images"])[:valid, :num_images]
            arrays["images"] = _pad(images, batch_size)
            if predictor.reads_intrinsics and "intrinsics" in batch:
                k = np.asarray(batch["intrinsics"], np.float32)[:valid, :num_images]
                arrays["intrinsics"] = _pad(k, batch_size)
        arrays = sharding_lib.global_batch(arrays, predictor.mesh)
        keep = multihost_utils.process_allgather(np.arange(batch_size) < valid, tiled=True)
        if use_model:
            rel, conf, model_s = predictor.pairs(variables, arrays["images"],
                                                 arrays.get("intrinsics"))
        for name, method in methods.items():
            for s in range(method.num_seeds):
                if method.options is None:
                    errors = predictor.identity_errors(arrays["gt"], scored)
                    ok = np.ones(batch_size, bool)  # this process's sets; gathered below
                else:
                    rotations, ok, avg_s = predictor.average(
                        method, rel, conf, jax.random.fold_in(key, done * 1000 + s))
                    errors = predictor.rotation_errors(rotations, arrays["gt"], scored)
                    if s == 0:
                        tables[name].add_time(model_s, avg_s, int(keep.sum()))
                errors, ok = multihost_utils.process_allgather((errors, ok), tiled=True)
                tables[name].add(np.asarray(errors)[keep], np.asarray(ok)[keep], s)
        if with_extras and use_model:
            rel_err, conf_h = multihost_utils.process_allgather(
                (predictor.relative_errors(rel, arrays["gt"]), conf), tiled=True)
            rel_err, conf_h = np.asarray(rel_err)[keep], np.asarray(conf_h)[keep]
            rel_errors.append(rel_err.ravel())
            confidences.append(conf_h.ravel())
            if first_set is None:
                dense = partial(pairs.pairs_to_dense, num_images=n)
                first_set = dict(confidences=np.asarray(dense(jnp.asarray(conf_h[0]))),
                                 errors=np.asarray(dense(jnp.asarray(rel_err[0]))))
                if "outlier" in batch:
                    first_set["outlier"] = np.asarray(batch["outlier"])[0, :n]
        done += valid
        if max_sets and done >= max_sets:
            break
    extras = None
    if with_extras:
        extras = dict(rel_errors=np.concatenate(rel_errors) if rel_errors else np.zeros(0),
                      confidences=np.concatenate(confidences) if confidences else np.zeros(0),
                      first_set=first_set)
    return tables, extras


def evaluate_classical(index, lookup, *, max_sets, num_features, num_images=None):
    """The classical baseline on the sets of an index (`make_sets.load_index` dict).

    lookup: `frames.FrameLookup` of the index's images. max_sets: the first
    sets (-1 = all). Returns `(TableAccumulator, failed_pairs, total_pairs)`.
    """
    table = TableAccumulator()
    failed = total = 0
    count = len(index["rotations"]) if max_sets < 0 else min(max_sets, len(index["rotations"]))
    for s in range(count):
        paths = index["image_paths"][s][:num_images]
        gt = index["rotations"][s][:num_images]
        images, ks = zip(*(lookup.load(p) for p in paths), strict=True)
        result = classical.classical_image_set(list(images), np.stack(ks),
                                               num_features=num_features)
        scored = num_inliers(index, len(gt), s)
        errors = metrics.rotation_errors_deg(jnp.asarray(result.rotations[:scored], jnp.float32),
                                             jnp.asarray(gt[:scored], jnp.float32))
        table.add(np.asarray(errors)[None], np.array([result.ok]))
        table.add_time(result.model_seconds, result.averaging_seconds, 1)
        failed += result.num_failed_pairs
        total += len(result.edge_i)
    return table, failed, total
