"""The paper's evaluation protocol, setups, ablations and tables (Sec. 4, Tables 1-9).

Protocol (paper Sec. 4.1): for each image set the estimated rotations are
gauge-aligned to the ground truth (`geometry.align_rotations`, Eq. 9) and
every camera's error is the angle of `R^_i^T R_i S*` in degrees. A table row
reports mean / median error and Acc@10deg over the cameras of the successful
sets, and NS/NT: a set fails when its view graph is disconnected (`ok`
False) or its output is not finite (`metrics.ErrorAccumulator`). Failed sets
are counted, never dropped silently. Timings are split into model (network
forward, or SIFT + matching + 5-point), averaging, and total, in seconds per
set (paper Table 2); compilation is excluded (a new input shape is run once
untimed), and times are per batch divided by the batch size (use batch size
1 for the paper's setting).

Setups (`SETUPS`), all from one trained model:
  basic       the config's test sets (overlap in config.data.overlap_range).
  lowoverlap  the same scans with pairwise overlap in [0.1, 0.2].
  cross       7-Scenes and DTU sets (whichever roots are given).
  corrupted   sets with k = 0, 2, ..., 10 outlier images from other scans
              appended; one index with the largest k, the first set_size + k
              images give level k, so every level has the same sets.
  large       whole scans: every frame (optionally every s-th), the data
              module's sparse view graph, `inference.predict_scene` and the
              sparse CARA; error, time and peak memory per scan.

Ablations (`VARIANTS`), CARA run on the model's own relative rotations and
confidences with other options (paper Tables 5 and 6):
  EAR-Net         confidences, CAI (spanning-tree init), T iterations.
  w/o confidence  all weights 1 (tree and CAO).
  w/o CAI         random initial rotations, metrics averaged over seeds.
  EAR-Net-l2/Cau/GM  weights 1 times IRLS robust weights (alpha = 5 deg)
                  instead of the learned confidences.
The classical baseline (`classical.py`: SIFT+MNN+5-point, then
Chatterjee-Govindu L1 + IRLS-GM) is evaluated on the same sets with the
original-resolution images. Every table also has an `identity` row (every
absolute rotation I, scored with the same alignment and accumulator on the
same sets as the model): the floor a learned model must beat.

The `pairs` setup is the ScanNet pair protocol of SuperGlue / LoFTR /
LightGlue (relative rotation of each listed pair: EAR-Net, SIFT+MNN+5-point,
identity; `pair_protocol.py`).
"""

import collections.abc
import dataclasses
import json
import math
import pathlib
import resource
import time
from functools import partial

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from earnet_jax import (
    averaging,
    checkpointing,
    classical,
    figures,
    geometry,
    metrics,
    pair_protocol,
    pairs,
    run_dir,
)
from earnet_jax import model as model_lib
from earnet_jax.averaging_options import CaraOptions
from earnet_jax.data import make_sets, pipeline

SETUPS = ("basic", "large", "cross", "corrupted", "lowoverlap", "pairs")

# name -> cara keyword arguments ("init": "random" variants are run with several seeds).
VARIANTS = {
    "EAR-Net": dict(),
    "w/o confidence": dict(weighting="uniform"),
    "w/o CAI": dict(init="random"),
    "EAR-Net-l2": dict(weighting="uniform", robust="l2"),
    "EAR-Net-Cau": dict(weighting="uniform", robust="cauchy"),
    "EAR-Net-GM": dict(weighting="uniform", robust="gm"),
}
CORRUPTION_VARIANTS = ("EAR-Net", "w/o confidence", "w/o CAI")
CLASSICAL_NAME = "SIFT+MNN+IRLS-GM"
IDENTITY_NAME = "identity"
PAIR_MODEL_NAME = "EAR-Net"
PAIR_CLASSICAL_NAME = "SIFT+MNN+5-point"


@dataclasses.dataclass
class EvalOptions:
    """What `run_setup` evaluates and how.

    batch_size: image sets per forward pass (1 = the paper's timing setting).
    num_seeds: independent runs of the random-init (w/o CAI) variant.
    variants: names from `VARIANTS` for the basic / low-overlap / cross tables.
    classical_max_sets: sets per table for the (slow) classical baseline
        (0 = none, -1 = all).
    classical_features: SIFT keypoints per image.
    corruption_levels: numbers of outlier images k.
    outlier_dataset, outlier_root, outlier_split: another dataset whose scans
        also supply outlier images ("" = only the config's own scans; needed
        for a single-scan dataset such as the 7-Scenes sample).
    sevenscenes_root, dtu_root: cross-dataset roots ("" = skip that dataset).
    cross_sets_per_scan: sets sampled per cross-dataset scan (paper: 20 / 100).
    cross_frame_step: keep every s-th frame of a cross-dataset scan.
    lowoverlap_range: pairwise overlap of the low-overlap sets.
    large_min_frames: scans with more frames are evaluated (paper: 3000).
    large_frame_step: keep every s-th frame of a large scan.
    large_max_scans: at most this many large scans (0 = all).
    large_classical: also run the classical baseline on the view graph.
    frustum_every: draw every k-th camera in the large-scene figure.
    max_sets: evaluate at most this many sets per table (0 = all).
    pairs_file, pairs_root: pairs setup's list (SuperGlue format) and the
        folder its image names are relative to.
    """

    batch_size: int = 1
    num_seeds: int = 5
    variants: tuple = tuple(VARIANTS)
    classical_max_sets: int = 20
    classical_features: int = 2000
    corruption_levels: tuple = (0, 2, 4, 6, 8, 10)
    outlier_dataset: str = "synthetic"
    outlier_root: str = ""
    outlier_split: str = "test"
    sevenscenes_root: str = ""
    dtu_root: str = ""
    cross_sets_per_scan: int = 20
    cross_frame_step: int = 1
    lowoverlap_range: tuple = (0.1, 0.2)
    large_min_frames: int = 3000
    large_frame_step: int = 1
    large_max_scans: int = 0
    large_classical: bool = False
    frustum_every: int = 5
    max_sets: int = 0
    seed: int = 0
    pairs_file: str = ""
    pairs_root: str = ""


# ----------------------------------------------------------------------------- data


def data_root(config, workdir):
    """The config's dataset root; for synthetic data with an empty root,
    `run_dir.synthetic_data_dir(workdir)` (where training generates it)."""
    if config.data.root:
        return pathlib.Path(config.data.root)
    if workdir is None:
        raise ValueError("config.data.root is empty and the checkpoint's workdir is unknown")
    return run_dir.synthetic_data_dir(workdir)


# ----------------------------------------------------------------------------- the model


class ModelRunner:
    """Jitted pieces of one trained model, timed separately.

    `pairs(images)`: normalised images `[B, N, H, W, 3]` -> relative rotations
    `[B, P, 3, 3]`, confidences `[B, P]`. `average(name, rel, conf, key)` ->
    AveragingResult of variant `name` (`VARIANTS`).
    """

    def __init__(self, model, variables, num_iterations):
        self.variables = variables
        self.num_iterations = num_iterations

        def pair_outputs(variables, images):
            out = model.apply(variables, images, train=False, use_averaging=False)
            return out.relative_rotations, out.confidences

        self._pairs = jax.jit(pair_outputs)
        self._compiled = {}
        self._seen = set()

    def _solver(self, name):
        """`(jitted (rel, conf, key) -> AveragingResult, cache key, uniform)` of a variant.

        Uniform weighting is run as confidences of 1 (the caller substitutes
        them), so that it shares the compiled function of the
        confidence-weighted variant with the same other options.
        """
        kwargs = dict(VARIANTS[name])
        uniform = kwargs.pop("weighting", "confidence") == "uniform"
        random_init = kwargs.get("init") == "random"
        cache_key = tuple(sorted(kwargs.items()))
        if cache_key not in self._compiled:
            self._compiled[cache_key] = jax.jit(lambda rel, conf, key: averaging.cara(
                rel, conf, num_iterations=self.num_iterations,
                key=key if random_init else None, **kwargs))
        return self._compiled[cache_key], cache_key, uniform

    def _warm(self, tag, fn, *args):
        """Runs `fn` once untimed for every new (tag, shapes), so timings exclude compiling."""
        sig = (tag, *(a.shape for a in args if hasattr(a, "shape")))
        if sig not in self._seen:
            jax.block_until_ready(fn(*args))
            self._seen.add(sig)

    def pairs(self, images):
        """Returns `(rel [B, P, 3, 3], conf [B, P], seconds)`."""
        images = jnp.asarray(images)
        self._warm("pairs", partial(self._pairs, self.variables), images)
        start = time.perf_counter()
        rel, conf = jax.block_until_ready(self._pairs(self.variables, images))
        return rel, conf, time.perf_counter() - start

    def average(self, name, rel, conf, key):
        """Returns `(AveragingResult, seconds)` of variant `name`."""
        fn, cache_key, uniform = self._solver(name)
        if uniform:
            conf = jax.block_until_ready(jnp.ones_like(conf))
        self._warm(cache_key, fn, rel, conf, key)
        start = time.perf_counter()
        result = jax.block_until_ready(fn(rel, conf, key))
        return result, time.perf_counter() - start


def relative_errors_deg(rel, gt_rotations):
    """Angle between predicted and true `R_ij = R_j R_i^T`, degrees.

    `[B, P, 3, 3], [B, N, 3, 3] -> [B, P]`.
    """
    i, j = pairs.pair_indices(gt_rotations.shape[-3])
    gt_rel = geometry.relative_rotations(gt_rotations, i, j)
    return jnp.degrees(geometry.geodesic_angle(rel, gt_rel))


class TableAccumulator:
    """Errors and timings of one table row (one method on one group of sets).

    For a variant with several seeds, one `ErrorAccumulator` per seed; the
    summary averages mean / median / Acc@10 over seeds and reports NS/NT of
    the first seed plus every seed's NS (`ns_per_seed`).
    """

    def __init__(self, num_seeds=1):
        self.errors = [metrics.ErrorAccumulator() for _ in range(num_seeds)]
        self.model_seconds = 0.0
        self.averaging_seconds = 0.0
        self.num_sets = 0

    def add(self, errors, ok, seed=0):
        self.errors[seed].add(errors, ok)

    def add_time(self, model_seconds, averaging_seconds, num_sets):
        self.model_seconds += model_seconds
        self.averaging_seconds += averaging_seconds
        self.num_sets += num_sets

    def summary(self):
        """dict(mean, median, acc10, ns, nt, model_s, averaging_s, total_s) (+ per-seed NS)."""
        parts = [e.summary() for e in self.errors]
        out = {k: float(np.mean([p[k] for p in parts])) for k in ("mean", "median", "acc10")}
        out.update(ns=parts[0]["ns"], nt=parts[0]["nt"])
        if len(parts) > 1:
            out.update(seeds=len(parts), ns_per_seed=[p["ns"] for p in parts],
                       mean_per_seed=[p["mean"] for p in parts])
        sets = max(self.num_sets, 1)
        out.update(model_s=self.model_seconds / sets, averaging_s=self.averaging_seconds / sets,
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


def evaluate_model(runner, batches, variants, *, num_seeds=5, seed=0, max_sets=0,
                   num_images=None):
    """Runs the model once per batch and every variant's averaging on its outputs.

    batches: iterable of pipeline batches (dict with images `[B, N, H, W, 3]`
    normalised float32, rotations `[B, N, 3, 3]`). num_images: use only the
    first n images of each set (corruption levels); errors are scored on the
    images that are not appended outliers (`num_inliers`). Returns `(tables, extras)`:
    tables: variant -> TableAccumulator; extras: dict of numpy arrays for the
    figures: `rel_errors [M]`, `confidences [M]` (all pairs of all sets), and
    `first_set` (dense `[N, N]` confidence and error matrices of set 0, and
    its outlier flags when the index has them).
    """
    tables = {name: TableAccumulator(num_seeds if VARIANTS[name].get("init") == "random" else 1)
              for name in variants}
    rel_errors, confidences, first_set = [], [], None
    key = jax.random.PRNGKey(seed)
    done = 0
    for batch in batches:
        images, gt = batch["images"], batch["rotations"]
        if max_sets:
            images, gt = images[:max_sets - done], gt[:max_sets - done]
        if num_images is not None:
            images, gt = images[:, :num_images], gt[:, :num_images]
        b, n = images.shape[:2]
        rel, conf, model_s = runner.pairs(images)
        gt = jnp.asarray(gt)
        scored = num_inliers(batch, n)
        for name in variants:
            seeds = len(tables[name].errors)
            for s in range(seeds):
                result, avg_s = runner.average(name, rel, conf,
                                               jax.random.fold_in(key, done * 1000 + s))
                errors = metrics.rotation_errors_deg(result.rotations[:, :scored],
                                                     gt[:, :scored])
                tables[name].add(np.asarray(errors), np.asarray(result.ok), s)
                if s == 0:
                    tables[name].add_time(model_s, avg_s, b)
        rel_err = np.asarray(relative_errors_deg(rel, gt))
        rel_errors.append(rel_err.ravel())
        confidences.append(np.asarray(conf).ravel())
        if first_set is None:
            dense = partial(pairs.pairs_to_dense, num_images=n)
            first_set = dict(confidences=np.asarray(dense(conf[0])),
                             errors=np.asarray(dense(jnp.asarray(rel_err[0]))))
            if "outlier" in batch:
                first_set["outlier"] = np.asarray(batch["outlier"])[0, :n]
        done += b
        if max_sets and done >= max_sets:
            break
    extras = dict(rel_errors=np.concatenate(rel_errors) if rel_errors else np.zeros(0),
                  confidences=np.concatenate(confidences) if confidences else np.zeros(0),
                  first_set=first_set)
    return tables, extras


# ----------------------------------------------------------------------------- identity


def identity_errors_deg(gt):
    """Per-camera errors of the identity prediction (every `R_i = I`) after gauge
    alignment, degrees. `[..., N, 3, 3] -> [..., N]`."""
    gt = jnp.asarray(gt, jnp.float32)
    return metrics.rotation_errors_deg(jnp.broadcast_to(jnp.eye(3), gt.shape), gt)


def evaluate_identity(index, *, max_sets=0, num_images=None):
    """The identity reference row on the sets of an index (`make_sets.load_index` dict).

    The same sets as `evaluate_model` with the same `max_sets` (first sets in
    index order, 0 = all) and `num_images`; scored on the images that are not
    appended outliers (`num_inliers`). Returns an `ErrorAccumulator`.
    """
    gt = np.asarray(index["rotations"])
    gt = gt[:max_sets or len(gt), :num_images]
    scored = np.array([num_inliers(index, gt.shape[1], s) for s in range(len(gt))])
    acc = metrics.ErrorAccumulator()
    for n in np.unique(scored):  # one call per inlier count (one for every index we build)
        rows = gt[scored == n, :n]
        acc.add(np.asarray(identity_errors_deg(rows)), np.ones(len(rows), bool))
    return acc


# ----------------------------------------------------------------------------- classical


class FrameLookup:
    """Original-resolution images and intrinsics of index entries.

    The index stores paths and rotations but not K, so the scans are read
    again (`make_sets.read_split`). `Frame.intrinsics` is the K of the depth
    map when there is one: it is scaled by image size / depth size. Without
    depth (DTU) K is taken to belong to the image up to a power-of-two
    downsampling, read off the principal point (`2 cx ~ width`).
    """

    def __init__(self, frames):
        self._by_path = {str(pathlib.Path(f.image_path).resolve()): f for f in frames}
        self._depth_size = {}

    @classmethod
    def from_split(cls, dataset, root, split, frame_range=None):
        scans, _ = make_sets.read_split(dataset, root, split, frame_range)
        return cls([f for s in scans for f in s.frames])

    def _depth_shape(self, depth_path):
        folder = str(pathlib.Path(depth_path).parent)
        if folder not in self._depth_size:
            self._depth_size[folder] = cv2.imread(depth_path, cv2.IMREAD_UNCHANGED).shape[:2]
        return self._depth_size[folder]

    def load(self, image_path):
        """`(RGB uint8 [H, W, 3], K [3, 3])` of an index image path."""
        return self.load_frame(self._by_path[str(pathlib.Path(image_path).resolve())])

    def load_frame(self, frame):
        """`(RGB uint8 [H, W, 3], K [3, 3])` of a `Frame`."""
        image = self.image(frame)
        return image, self.intrinsics(frame, image.shape)

    @staticmethod
    def image(frame):
        """Original-resolution RGB uint8 `[H, W, 3]` of a `Frame`."""
        bgr = cv2.imread(frame.image_path, cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"cannot decode image {frame.image_path}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def intrinsics(self, frame, image_shape):
        """K `[3, 3]` of a `Frame`'s image of shape `(H, W, ...)`."""
        h, w = image_shape[:2]
        k = np.array(frame.intrinsics, np.float64)
        if frame.depth_path is not None:
            dh, dw = self._depth_shape(frame.depth_path)
            sx, sy = w / dw, h / dh
        else:
            sx = sy = 2.0 ** round(math.log2(w / (2 * k[0, 2])))
        return np.diag([sx, sy, 1.0]) @ k


class DecodedFrames(collections.abc.Sequence):
    """Original-resolution images of `Frame`s, decoded on access (memory O(1) in frames)."""

    def __init__(self, frames):
        self.frames = frames

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, k):
        return FrameLookup.image(self.frames[k])


def evaluate_classical(index, lookup, *, max_sets, num_features, num_images=None):
    """The classical baseline on the sets of an index (`make_sets.load_index` dict).

    Returns `(TableAccumulator, failed_pairs, total_pairs)`.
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


# ----------------------------------------------------------------------------- tables


def markdown_table(rows, columns=None):
    """Markdown table of `[(name, summary dict)]`. Columns: Mn, Med, Acc@10 (%), NS/NT, times
    (a missing value is "-"); `acc<t>` / `auc<t>` columns are printed in percent."""
    columns = columns or ("mean", "median", "acc10", "nsnt", "model_s", "averaging_s", "total_s")
    titles = dict(mean="Mn (deg)", median="Med (deg)", nsnt="NS/NT",
                  model_s="Model (s)", averaging_s="Averaging (s)", total_s="Total (s)",
                  num_cameras="#Cam.", time_s="t (s)", peak_rss_mb="peak RSS (MB)",
                  device_peak_mb="device peak (MB)", num_edges="#Edges", k="k")
    for t in (5, 10, 20):
        titles.update({f"acc{t}": f"Acc@{t} (%)", f"auc{t}": f"AUC@{t} (%)"})
    lines = ["| Method | " + " | ".join(titles[c] for c in columns) + " |",
             "|---|" + "---:|" * len(columns)]

    def cell(s, c):
        if c == "nsnt":
            return f"{s['ns']}/{s['nt']}"
        v = s.get(c)
        if v is None:
            return "-"
        if c.startswith(("acc", "auc")):
            return f"{100 * v:.2f}"
        if isinstance(v, (int, np.integer)):
            return str(v)
        return f"{v:.4f}" if c.endswith("_s") else f"{v:.2f}"

    for name, s in rows:
        lines.append(f"| {name} | " + " | ".join(cell(s, c) for c in columns) + " |")
    return "\n".join(lines)


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


def write_results(out_dir, results, markdown):
    """Writes `results.json` and `results.md` into out_dir and prints the Markdown."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "results.json").write_text(json.dumps(results, indent=2, default=_json_default)
                                          + "\n")
    (out_dir / "results.md").write_text(markdown + "\n")
    print(markdown)


# ----------------------------------------------------------------------------- setups


@dataclasses.dataclass
class Context:
    """Everything a setup needs: the model, its config, where data and outputs go.

    config: the evaluation config (data keys possibly overridden);
    checkpoint_config: the checkpoint's own config.json (None: the same as config).
    """

    runner: ModelRunner
    variables: dict
    config: object
    workdir: pathlib.Path | None
    out_dir: pathlib.Path
    options: EvalOptions
    checkpoint_config: object = None


def _index(ctx, name, dataset, root, split, *, sets_per_scan, overlap_range, frame_range=None,
           num_outliers=0, frame_step=1, outlier_source=None):
    """Builds (once; reused when present) an index file under `out_dir/indices`."""
    path = ctx.out_dir / "indices" / f"{name}.npz"
    if not path.is_file():
        make_sets.build_index(dataset, root, split, path, sets_per_scan=sets_per_scan,
                              set_size=ctx.config.data.set_size, overlap_range=overlap_range,
                              seed=ctx.config.data.index_seed, frame_range=frame_range,
                              num_outliers=num_outliers, frame_step=frame_step,
                              outlier_source=outlier_source)
    return path


def _batches(ctx, index_file):
    return pipeline.make_dataset(str(index_file), image_size=ctx.config.data.image_size,
                                 keep_aspect_ratio=ctx.config.data.get("keep_aspect_ratio", False),
                                 batch_size=ctx.options.batch_size, seed=0, train=False)


def _test_frame_range(config):
    fr = config.data.get("test_frame_range")
    return tuple(fr) if fr else None


def _test_lookup(ctx, root):
    cfg = ctx.config.data
    return FrameLookup.from_split(cfg.dataset, root, cfg.test_split, _test_frame_range(ctx.config))


def evaluate_index(ctx, index_file, lookup, title, figure_dir, variants=None, num_images=None):
    """One table: every variant, the identity and the classical baseline on the sets of an index.

    Returns `(rows [(name, summary)], extras)`; writes the error-vs-confidence
    and first-set matrix figures into figure_dir.
    """
    opts = ctx.options
    variants = variants or opts.variants
    tables, extras = evaluate_model(ctx.runner, _batches(ctx, index_file), variants,
                                    num_seeds=opts.num_seeds, seed=opts.seed,
                                    max_sets=opts.max_sets, num_images=num_images)
    rows = [(name, tables[name].summary()) for name in variants]
    index = make_sets.load_index(index_file)
    rows.append((IDENTITY_NAME, evaluate_identity(index, max_sets=opts.max_sets,
                                                  num_images=num_images).summary()))
    if opts.classical_max_sets and lookup is not None:
        table, failed, total = evaluate_classical(
            index, lookup, max_sets=opts.classical_max_sets, num_features=opts.classical_features,
            num_images=num_images)
        summary = table.summary()
        summary.update(failed_pairs=failed, total_pairs=total)
        rows.append((CLASSICAL_NAME, summary))
    figure_dir = pathlib.Path(figure_dir)
    figure_dir.mkdir(parents=True, exist_ok=True)
    if extras["first_set"] is not None:
        bins = figures.plot_error_vs_confidence(extras["confidences"], extras["rel_errors"],
                                                figure_dir / "error_vs_confidence.png",
                                                title=title)
        extras["confidence_bins"] = {k: v.tolist() for k, v in bins.items()}
        first = extras["first_set"]
        outliers = np.flatnonzero(first["outlier"]) if "outlier" in first else ()
        figures.plot_set_matrices(first["confidences"], first["errors"],
                                  figure_dir / "set_matrices.png", outliers=outliers, title=title)
    return rows, extras


def run_basic(ctx, name="basic", overlap_range=None):
    """Basic (or low-overlap) setup on the config's test split."""
    cfg = ctx.config.data
    root = data_root(ctx.config, ctx.workdir)
    overlap_range = tuple(overlap_range or cfg.overlap_range)
    index = _index(ctx, name, cfg.dataset, root, cfg.test_split,
                   sets_per_scan=cfg.test_sets_per_scan, overlap_range=overlap_range,
                   frame_range=_test_frame_range(ctx.config))
    lookup = _test_lookup(ctx, root) if ctx.options.classical_max_sets else None
    out = ctx.out_dir / name
    rows, extras = evaluate_index(ctx, index, lookup, f"{name} ({cfg.dataset})", out)
    num_sets = len(make_sets.load_index(index)["rotations"])
    results = dict(setup=name, dataset=cfg.dataset, overlap_range=list(overlap_range),
                   num_sets=num_sets, batch_size=ctx.options.batch_size, rows=dict(rows),
                   confidence_bins=extras.get("confidence_bins"))
    md = f"## {name}: {cfg.dataset} {cfg.test_split}, overlap {overlap_range}, {num_sets} sets\n\n"
    md += markdown_table(rows)
    write_results(out, results, md)
    return results


def run_lowoverlap(ctx):
    return run_basic(ctx, "lowoverlap", ctx.options.lowoverlap_range)


def run_cross(ctx):
    """Cross-dataset setup: 7-Scenes and DTU sets (paper Table 4)."""
    opts, cfg = ctx.options, ctx.config.data
    datasets = [(d, r) for d, r in (("7scenes", opts.sevenscenes_root), ("dtu", opts.dtu_root))
                if r]
    if not datasets:
        raise ValueError("cross setup needs sevenscenes_root and/or dtu_root")
    results = dict(setup="cross", batch_size=opts.batch_size, datasets={})
    md = []
    for dataset, root in datasets:
        index = _index(ctx, f"cross_{dataset}", dataset, root, "test",
                       sets_per_scan=opts.cross_sets_per_scan,
                       overlap_range=tuple(cfg.overlap_range), frame_step=opts.cross_frame_step)
        lookup = FrameLookup.from_split(dataset, root, "test") if opts.classical_max_sets else None
        rows, extras = evaluate_index(ctx, index, lookup, f"cross ({dataset})",
                                      ctx.out_dir / "cross" / dataset)
        results["datasets"][dataset] = dict(root=str(root), rows=dict(rows),
                                            confidence_bins=extras.get("confidence_bins"))
        md.append(f"## cross: {dataset}\n\n" + markdown_table(rows))
    write_results(ctx.out_dir / "cross", results, "\n\n".join(md))
    return results


def run_corrupted(ctx):
    """Corrupted sets: k outlier images appended (paper Fig. 7); table rows per (variant, k)."""
    opts, cfg = ctx.options, ctx.config.data
    root = data_root(ctx.config, ctx.workdir)
    levels = tuple(opts.corruption_levels)
    index = _index(ctx, "corrupted", cfg.dataset, root, cfg.test_split,
                   sets_per_scan=cfg.test_sets_per_scan, overlap_range=tuple(cfg.overlap_range),
                   frame_range=_test_frame_range(ctx.config), num_outliers=max(levels),
                   outlier_source=((opts.outlier_dataset, opts.outlier_root, opts.outlier_split)
                                   if opts.outlier_root else None))
    lookup = _test_lookup(ctx, root) if opts.classical_max_sets else None
    curves = {}
    md_rows = []
    for k in levels:
        rows, _ = evaluate_index(ctx, index, lookup, f"{k} outliers",
                                 ctx.out_dir / "corrupted" / f"k{k}",
                                 variants=CORRUPTION_VARIANTS, num_images=cfg.set_size + k)
        for name, summary in rows:
            curves.setdefault(name, []).append(summary)
            md_rows.append((f"{name}, k={k}", summary))
    figures.plot_corruption_curves(list(levels), curves, ctx.out_dir / "corrupted" / "curve.png")
    results = dict(setup="corrupted", levels=list(levels), batch_size=opts.batch_size,
                   curves=curves)
    md = f"## corrupted: {cfg.dataset} {cfg.test_split}, k outliers appended\n\n"
    write_results(ctx.out_dir / "corrupted", results, md + markdown_table(md_rows))
    return results


def peak_rss_mb():
    """Peak resident memory of this process so far, MB (Linux `ru_maxrss` is in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def device_peak_mb():
    """Peak device memory in MB where the backend reports it (GPU), else None."""
    stats = jax.devices()[0].memory_stats()
    if not stats or "peak_bytes_in_use" not in stats:
        return None
    return stats["peak_bytes_in_use"] / 2**20


def evaluate_large_scan(ctx, scan, figure_path=None):
    """EAR-Net (and optionally the classical baseline) on one whole scan.

    Images are decoded from disk on demand and features kept on the host
    (`inference.predict_scene`), so memory is O(frames + edges). time_s is
    the wall time of `predict_scene` (encoder, pair head over the view graph,
    sparse CARA; compilation included, as it is paid once per scene);
    averaging_s is a second, warm `sparse_cara` on its outputs.
    Returns dict of rows: name -> dict(mean, median, acc10, ns, nt,
    num_cameras, num_edges, time_s, averaging_s, peak_rss_mb, device_peak_mb);
    the identity row has no timings.
    """
    from earnet_jax import inference, sparse_averaging
    from earnet_jax.data import overlap as overlap_lib
    from earnet_jax.data import sampling
    from earnet_jax.data.prepare import load_image

    opts = ctx.options
    clouds = overlap_lib.frame_clouds(scan)
    edges = sampling.view_graph(clouds)
    del clouds
    gt = np.stack([f.rotation for f in scan.frames]).astype(np.float32)
    paths = [f.image_path for f in scan.frames]
    size = ctx.config.data.image_size
    keep_aspect = ctx.config.data.get("keep_aspect_ratio", False)
    start = time.perf_counter()
    rotations, rel, conf, ok = inference.predict_scene(
        ctx.variables, ctx.config.model, lambda k: load_image(paths[k], size, keep_aspect), edges,
        num_images=len(paths))
    total_s = time.perf_counter() - start
    start = time.perf_counter()
    jax.block_until_ready(sparse_averaging.sparse_cara(
        edges[:, 0], edges[:, 1], rel, conf, len(paths),
        CaraOptions.from_model_config(ctx.config.model)).rotations)
    averaging_s = time.perf_counter() - start
    errors = np.asarray(metrics.rotation_errors_deg(jnp.asarray(rotations), jnp.asarray(gt)))
    acc = metrics.ErrorAccumulator()
    acc.add(errors[None], np.array([ok]))
    row = dict(acc.summary(), num_cameras=len(paths), num_edges=len(edges), time_s=total_s,
               averaging_s=averaging_s, peak_rss_mb=peak_rss_mb(), device_peak_mb=device_peak_mb())
    identity = metrics.ErrorAccumulator()
    identity.add(np.asarray(identity_errors_deg(gt))[None], np.array([True]))
    rows = {"EAR-Net": row,
            IDENTITY_NAME: dict(identity.summary(), num_cameras=len(paths),
                                num_edges=len(edges))}
    if figure_path is not None:
        centers = np.stack([f.pose[:3, 3] for f in scan.frames])
        figures.plot_frustums(rotations, gt, centers, figure_path, every=opts.frustum_every,
                              text=f"EAR-Net: mean {row['mean']:.1f} / median "
                                   f"{row['median']:.1f} deg, {total_s:.1f} s")
    if opts.large_classical:
        lookup = FrameLookup(scan.frames)
        shape = lookup.image(scan.frames[0]).shape  # the frames of a scan share one size
        ks = np.stack([lookup.intrinsics(f, shape) for f in scan.frames])
        start = time.perf_counter()
        result = classical.classical_image_set(DecodedFrames(scan.frames), ks, edges,
                                               num_features=opts.classical_features)
        acc = metrics.ErrorAccumulator()
        err = metrics.rotation_errors_deg(jnp.asarray(result.rotations, jnp.float32),
                                          jnp.asarray(gt))
        acc.add(np.asarray(err)[None], np.array([result.ok]))
        rows[CLASSICAL_NAME] = dict(acc.summary(), num_cameras=len(paths), num_edges=len(edges),
                                    time_s=time.perf_counter() - start,
                                    model_s=result.model_seconds,
                                    averaging_s=result.averaging_seconds,
                                    failed_pairs=result.num_failed_pairs)
    return rows


def run_large(ctx):
    """Large-scale setup (paper Table 3, Fig. 6): every test scan with more than
    `large_min_frames` frames."""
    opts, cfg = ctx.options, ctx.config.data
    root = data_root(ctx.config, ctx.workdir)
    scans, missing = make_sets.read_split(cfg.dataset, root, cfg.test_split,
                                          _test_frame_range(ctx.config))
    scans = [s for s in scans if len(s.frames) > opts.large_min_frames]
    if opts.large_max_scans:
        scans = scans[:opts.large_max_scans]
    if not scans:
        raise ValueError(f"no {cfg.test_split} scan of {root} has more than "
                         f"{opts.large_min_frames} frames")
    out = ctx.out_dir / "large"
    out.mkdir(parents=True, exist_ok=True)
    results = dict(setup="large", min_frames=opts.large_min_frames,
                   frame_step=opts.large_frame_step, scans={}, missing=missing)
    md_rows = []
    for scan in scans:
        scan.frames = scan.frames[::opts.large_frame_step]
        figure = out / f"frustums_{scan.scan_id.replace('/', '_')}.png"
        rows = evaluate_large_scan(ctx, scan, figure)
        results["scans"][scan.scan_id] = rows
        md_rows += [(f"{scan.scan_id} {name}", r) for name, r in rows.items()]
    md = (f"## large: {cfg.dataset} {cfg.test_split}, scans with > {opts.large_min_frames} "
          "frames\n\n")
    md += markdown_table(md_rows, ("num_cameras", "num_edges", "mean", "median", "nsnt", "time_s",
                                   "averaging_s", "peak_rss_mb", "device_peak_mb"))
    write_results(out, results, md)
    return results


def run_pairs(ctx):
    """ScanNet pair protocol (SuperGlue / LoFTR / LightGlue): relative-rotation error of
    EAR-Net, SIFT+MNN+5-point and identity on every pair of `options.pairs_file`."""
    opts = ctx.options
    if not (opts.pairs_file and opts.pairs_root):
        raise ValueError("pairs setup needs pairs_file and pairs_root")
    pairs_list = pair_protocol.read_pairs(opts.pairs_file)
    config = ctx.config if ctx.checkpoint_config is None else ctx.checkpoint_config
    methods = {
        PAIR_MODEL_NAME: pair_protocol.model_method(ctx.variables, config),
        PAIR_CLASSICAL_NAME: pair_protocol.sift_method(opts.classical_features),
        IDENTITY_NAME: pair_protocol.identity_method,
    }
    result = pair_protocol.evaluate_pairs(pairs_list, opts.pairs_root, methods)
    rows = result.summaries()
    records = [dict(r, errors_deg={name: (float(e[k]) if np.isfinite(e[k]) else None)
                                   for name, e in result.errors.items()})
               for k, r in enumerate(result.records)]
    results = dict(setup="pairs", pairs_file=str(opts.pairs_file),
                   pairs_root=str(opts.pairs_root), num_pairs=len(pairs_list),
                   num_scored=len(records), num_skipped=len(result.skipped),
                   thresholds_deg=list(pair_protocol.THRESHOLDS_DEG), rows=rows,
                   skipped=result.skipped, pairs=records)
    md = (f"## pairs: {opts.pairs_file}, {len(records)} pairs scored, "
          f"{len(result.skipped)} skipped\n\n")
    md += markdown_table(list(rows.items()), ("mean", "median", "acc5", "acc10", "acc20", "auc5",
                                              "auc10", "auc20", "nsnt", "time_s"))
    if result.skipped:
        md += "\n\nSkipped:\n" + "\n".join(f"- line {s['line']}: {s['reason']}"
                                             for s in result.skipped)
    write_results(ctx.out_dir / "pairs", results, md)
    return results


RUNNERS = dict(basic=run_basic, large=run_large, cross=run_cross, corrupted=run_corrupted,
               lowoverlap=run_lowoverlap, pairs=run_pairs)


def make_context(checkpoint, out_dir, options=None, config=None):
    """Loads a checkpoint into a `Context` (its jitted functions are reused across setups).

    checkpoint: a workdir, exported model dir or checkpoint dir
    (`run_dir.locate_model`). config: overrides the checkpoint's config.json
    for the data keys (the model keys always come from the checkpoint,
    normalised by `run_dir.model_config_from`).
    """
    location = run_dir.locate_model(checkpoint)
    model_config, variables = run_dir.load_model(location.model_dir)
    ckpt_config = checkpointing.read_config(location.config_file.parent)
    ckpt_config.model = model_config
    if config is not None:
        config = config.copy_and_resolve_references()
        config.model = ckpt_config.model
    else:
        config = ckpt_config
    options = options or EvalOptions()
    runner = ModelRunner(model_lib.build_model(model_config), variables,
                         config.model.num_iterations)
    return Context(runner, variables, config, location.workdir, pathlib.Path(out_dir), options,
                   ckpt_config)


def run_setup(setup, checkpoint, out_dir, options=None, config=None):
    """Evaluates a checkpoint in one setup; writes `out_dir/<setup>/results.{json,md}`
    (see `make_context` for `config`). Returns the results dict."""
    if setup not in RUNNERS:
        raise ValueError(f"setup must be one of {SETUPS}, got {setup!r}")
    return RUNNERS[setup](make_context(checkpoint, out_dir, options, config))
