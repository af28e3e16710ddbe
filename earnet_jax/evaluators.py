"""The paper's evaluation setups (Sec. 4, Tables 1-9), one small evaluator each.

`make(setup, config, out_dir, workdir)` returns an evaluator whose
`run(model_config, variables) -> results dict` writes
`out_dir/<setup>/results.{json,md}` (the Markdown also printed) and figures.
config: a run config whose data keys give the sets and whose `config.evals`
(configs/default.py) the options; workdir: the run workdir a synthetic
dataset with an empty data root was rendered in. Each model gets one cached
jitted `evaluation.Predictor` (`predictor_for`), shared by every evaluator.

Setups (`SETUPS`):
  basic       the config's test sets (overlap in config.data.overlap_range):
              `evals.variants`, the identity and the classical baseline.
              `run_models` puts several trained models in one table.
  lowoverlap  the same with pairwise overlap in `evals.lowoverlap_range`.
  cross       7-Scenes and DTU sets (whichever of `evals.sevenscenes_root`
              and `evals.dtu_root` are given).
  corrupted   sets with k = `evals.corruption_levels` outlier images from other
              scans appended; one index with the largest k, the first
              set_size + k images give level k, so every level has the same sets.
  large       whole scans: every frame (optionally every s-th), the data
              module's sparse view graph, `inference.predict_scene` and the
              sparse CARA; error, time and peak memory per scan.
  pairs       the ScanNet pair protocol of SuperGlue / LoFTR / LightGlue
              (relative rotation of each listed pair: EAR-Net,
              SIFT+MNN+5-point, identity; `pair_protocol.py`).
"""

import dataclasses
import functools
import json
import pathlib
import resource
import time

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from earnet_jax import (
    checkpointing,
    classical,
    evaluation,
    figures,
    frames,
    metrics,
    pair_protocol,
    run_dir,
    tables,
)
from earnet_jax import model as model_lib
from earnet_jax.averaging_options import CaraOptions
from earnet_jax.data import make_sets, pipeline

SETUPS = ("basic", "large", "cross", "corrupted", "lowoverlap", "pairs")
MULTI_MODEL_SETUPS = ("basic", "lowoverlap")  # `run_models`: several models in one table
PAIR_MODEL_NAME = "EAR-Net"
PAIR_CLASSICAL_NAME = "SIFT+MNN+5-point"


# ----------------------------------------------------------------------------- models


@dataclasses.dataclass(frozen=True)
class TrainedModel:
    """A checkpoint's model (`load_checkpoint`).

    name: its table row name (`evaluation.model_row_name`, made unique by `name_models`).
    config: its model ConfigDict (`run_dir.model_config_from`).
    variables: `{"params", "batch_stats"}` on the host.
    run_config: the checkpoint's config.json, its model keys normalised.
    workdir: the run workdir it lies in (None: not known).
    path: the path it was loaded from.
    """

    name: str
    config: ml_collections.ConfigDict
    variables: dict
    run_config: ml_collections.ConfigDict
    workdir: pathlib.Path | None
    path: str


def load_checkpoint(path):
    """The `TrainedModel` at `path`: a workdir, exported model dir or checkpoint dir
    (`run_dir.locate_model`)."""
    location = run_dir.locate_model(path)
    model_config, variables = run_dir.load_model(location.model_dir)
    run_config = checkpointing.read_config(location.config_file.parent)
    run_config.model = model_config
    return TrainedModel(evaluation.model_row_name(model_config), model_config, variables,
                        run_config, location.workdir, str(path))


def name_models(models):
    """`models` with duplicate row names made unique by their checkpoint path."""
    counts = {}
    for m in models:
        counts[m.name] = counts.get(m.name, 0) + 1
    return [dataclasses.replace(m, name=f"{m.name} ({m.path})") if counts[m.name] > 1 else m
            for m in models]


@functools.cache
def _predictor(model_json):
    return evaluation.Predictor(model_lib.build_model(
        ml_collections.ConfigDict(json.loads(model_json))))


def predictor_for(model_config):
    """The cached `evaluation.Predictor` (one device) of a model config."""
    return _predictor(model_config.to_json())


def eval_config(run_config, evals, data_config=None):
    """The config an evaluator takes: the data keys of `data_config` (default: the
    checkpoint's `run_config`), the checkpoint's model keys and `evals`."""
    config = (run_config if data_config is None else data_config).copy_and_resolve_references()
    config.unlock()
    config.model = run_config.model
    config.evals = evals.copy_and_resolve_references()
    return config


def data_root(config, workdir):
    """The config's dataset root; for synthetic data with an empty root,
    `run_dir.synthetic_data_dir(workdir)` (where training generates it)."""
    if config.data.root:
        return pathlib.Path(config.data.root)
    if workdir is None:
        raise ValueError("config.data.root is empty and the checkpoint's workdir is unknown")
    return run_dir.synthetic_data_dir(workdir)


# ----------------------------------------------------------------------------- evaluators


class Evaluator:
    """Shared parts of the setups: the config, the output folder, index building.

    Subclasses set `setup` and define `run(model_config, variables) -> results`.
    """

    setup = ""

    def __init__(self, config, out_dir, workdir=None):
        self.config = config
        self.evals = config.evals
        self.root_dir = pathlib.Path(out_dir)
        self.out_dir = self.root_dir / self.setup
        self.workdir = workdir

    def index(self, name, dataset, root, split, *, sets_per_scan, overlap_range,
              frame_range=None, num_outliers=0, frame_step=1, outlier_source=None):
        """Builds (once; reused when present) an index file under `out_dir/indices`."""
        path = self.root_dir / "indices" / f"{name}.npz"
        if not path.is_file():
            make_sets.build_index(dataset, root, split, path, sets_per_scan=sets_per_scan,
                                  set_size=self.config.data.set_size,
                                  overlap_range=overlap_range,
                                  seed=self.config.data.index_seed, frame_range=frame_range,
                                  num_outliers=num_outliers, frame_step=frame_step,
                                  outlier_source=outlier_source)
        return path

    def test_frame_range(self):
        fr = self.config.data.get("test_frame_range")
        return tuple(fr) if fr else None

    def test_lookup(self, root):
        """`frames.FrameLookup` of the config's test split, or None without the classical row."""
        if not self.evals.classical_max_sets:
            return None
        cfg = self.config.data
        return frames.FrameLookup.from_split(cfg.dataset, root, cfg.test_split,
                                             self.test_frame_range())

    def evaluate_index(self, index_file, lookup, title, figure_dir, models, variants=None,
                       num_images=None):
        """One table: every model's variants, the identity and the classical baseline on
        the sets of an index.

        models: `[(name, model_config, variables)]`; with one model the rows are
        the variant names, with several `name` (its own averaging, variant
        "EAR-Net") or `"name, variant"`. Returns `(rows [(name, summary)],
        extras of the first model)`; writes the error-vs-confidence and first-set
        matrix figures (of the first model) into figure_dir.
        """
        ev = self.evals
        variants = tuple(variants or ev.variants)
        rows, extras = [], None
        for k, (model_name, model_config, variables) in enumerate(models):
            methods = {}
            for variant in variants:
                row = (variant if len(models) == 1 else
                       model_name if variant == "EAR-Net" else f"{model_name}, {variant}")
                methods[row] = evaluation.variant_method(variant, model_config, ev.num_seeds)
            if k == 0:  # model-independent: on the first model's pass over the sets
                methods[evaluation.IDENTITY_NAME] = evaluation.IDENTITY
            batches = pipeline.make_dataset(
                str(index_file), image_size=self.config.data.image_size,
                keep_aspect_ratio=self.config.data.get("keep_aspect_ratio", False),
                batch_size=ev.batch_size, seed=0, train=False,
                **pipeline.read_ahead(self.config.data))
            accumulators, model_extras = evaluation.evaluate_sets(
                predictor_for(model_config), variables, batches, methods,
                batch_size=ev.batch_size, max_sets=ev.max_sets, num_images=num_images,
                seed=ev.seed, with_extras=k == 0)
            extras = extras or model_extras
            rows += [(name, acc.summary()) for name, acc in accumulators.items()
                     if name != evaluation.IDENTITY_NAME]
            if k == 0:
                identity = accumulators[evaluation.IDENTITY_NAME].summary()
        rows.append((evaluation.IDENTITY_NAME, identity))
        if lookup is not None:
            index = make_sets.load_index(index_file)
            table, failed, total = evaluation.evaluate_classical(
                index, lookup, max_sets=ev.classical_max_sets,
                num_features=ev.classical_features, num_images=num_images)
            summary = table.summary()
            summary.update(failed_pairs=failed, total_pairs=total)
            rows.append((evaluation.CLASSICAL_NAME, summary))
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
                                      figure_dir / "set_matrices.png", outliers=outliers,
                                      title=title)
        return rows, extras


class BasicEvaluator(Evaluator):
    """Basic setup on the config's test split (overlap in config.data.overlap_range)."""

    setup = "basic"

    def overlap_range(self):
        return tuple(self.config.data.overlap_range)

    def run(self, model_config, variables):
        """Variants, identity and classical rows of one model; returns the results dict."""
        return self.run_models([("EAR-Net", model_config, variables)])

    def run_models(self, models):
        """One table of several models `[(name, model_config, variables)]` (see
        `evaluate_index` for the row names); returns the results dict."""
        cfg = self.config.data
        root = data_root(self.config, self.workdir)
        overlap_range = self.overlap_range()
        index = self.index(self.setup, cfg.dataset, root, cfg.test_split,
                           sets_per_scan=cfg.test_sets_per_scan, overlap_range=overlap_range,
                           frame_range=self.test_frame_range())
        rows, extras = self.evaluate_index(index, self.test_lookup(root),
                                           f"{self.setup} ({cfg.dataset})", self.out_dir,
                                           models)
        num_sets = len(make_sets.load_index(index)["rotations"])
        results = dict(setup=self.setup, dataset=cfg.dataset, overlap_range=list(overlap_range),
                       num_sets=num_sets, batch_size=self.evals.batch_size, rows=dict(rows),
                       confidence_bins=extras.get("confidence_bins"))
        if len(models) > 1:
            results["models"] = {name: dict(model_config.to_dict())
                                 for name, model_config, _ in models}
        md = (f"## {self.setup}: {cfg.dataset} {cfg.test_split}, overlap {overlap_range}, "
              f"{num_sets} sets\n\n")
        tables.write_results(self.out_dir, results, md + tables.markdown_table(rows))
        return results


class LowOverlapEvaluator(BasicEvaluator):
    """The basic setup's scans with pairwise overlap in `evals.lowoverlap_range`."""

    setup = "lowoverlap"

    def overlap_range(self):
        return tuple(self.evals.lowoverlap_range)


class CrossEvaluator(Evaluator):
    """Cross-dataset setup: 7-Scenes and DTU sets (paper Table 4)."""

    setup = "cross"

    def run(self, model_config, variables):
        ev, cfg = self.evals, self.config.data
        datasets = [(d, r) for d, r in (("7scenes", ev.sevenscenes_root), ("dtu", ev.dtu_root))
                    if r]
        if not datasets:
            raise ValueError("cross setup needs evals.sevenscenes_root and/or evals.dtu_root")
        results = dict(setup="cross", batch_size=ev.batch_size, datasets={})
        md = []
        for dataset, root in datasets:
            index = self.index(f"cross_{dataset}", dataset, root, "test",
                               sets_per_scan=ev.cross_sets_per_scan,
                               overlap_range=tuple(cfg.overlap_range),
                               frame_step=ev.cross_frame_step)
            lookup = (frames.FrameLookup.from_split(dataset, root, "test")
                      if ev.classical_max_sets else None)
            rows, extras = self.evaluate_index(index, lookup, f"cross ({dataset})",
                                               self.out_dir / dataset,
                                               [("EAR-Net", model_config, variables)])
            results["datasets"][dataset] = dict(root=str(root), rows=dict(rows),
                                                confidence_bins=extras.get("confidence_bins"))
            md.append(f"## cross: {dataset}\n\n" + tables.markdown_table(rows))
        tables.write_results(self.out_dir, results, "\n\n".join(md))
        return results


class CorruptedEvaluator(Evaluator):
    """Corrupted sets: k outlier images appended (paper Fig. 7); rows per (variant, k)."""

    setup = "corrupted"

    def run(self, model_config, variables):
        ev, cfg = self.evals, self.config.data
        root = data_root(self.config, self.workdir)
        levels = tuple(ev.corruption_levels)
        index = self.index("corrupted", cfg.dataset, root, cfg.test_split,
                           sets_per_scan=cfg.test_sets_per_scan,
                           overlap_range=tuple(cfg.overlap_range),
                           frame_range=self.test_frame_range(), num_outliers=max(levels),
                           outlier_source=((ev.outlier_dataset, ev.outlier_root,
                                            ev.outlier_split) if ev.outlier_root else None))
        lookup = self.test_lookup(root)
        curves = {}
        md_rows = []
        for k in levels:
            rows, _ = self.evaluate_index(index, lookup, f"{k} outliers", self.out_dir / f"k{k}",
                                          [("EAR-Net", model_config, variables)],
                                          variants=evaluation.CORRUPTION_VARIANTS,
                                          num_images=cfg.set_size + k)
            for name, summary in rows:
                curves.setdefault(name, []).append(summary)
                md_rows.append((f"{name}, k={k}", summary))
        figures.plot_corruption_curves(list(levels), curves, self.out_dir / "curve.png")
        results = dict(setup="corrupted", levels=list(levels), batch_size=ev.batch_size,
                       curves=curves)
        md = f"## corrupted: {cfg.dataset} {cfg.test_split}, k outliers appended\n\n"
        tables.write_results(self.out_dir, results, md + tables.markdown_table(md_rows))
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


class LargeEvaluator(Evaluator):
    """Large-scale setup (paper Table 3, Fig. 6): every test scan with more than
    `evals.large_min_frames` frames."""

    setup = "large"

    def run(self, model_config, variables):
        ev, cfg = self.evals, self.config.data
        root = data_root(self.config, self.workdir)
        scans, missing = make_sets.read_split(cfg.dataset, root, cfg.test_split,
                                              self.test_frame_range())
        scans = [s for s in scans if len(s.frames) > ev.large_min_frames]
        if ev.large_max_scans:
            scans = scans[:ev.large_max_scans]
        if not scans:
            raise ValueError(f"no {cfg.test_split} scan of {root} has more than "
                             f"{ev.large_min_frames} frames")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        results = dict(setup="large", min_frames=ev.large_min_frames,
                       frame_step=ev.large_frame_step, scans={}, missing=missing)
        md_rows = []
        for scan in scans:
            scan.frames = scan.frames[::ev.large_frame_step]
            figure = self.out_dir / f"frustums_{scan.scan_id.replace('/', '_')}.png"
            rows = self.evaluate_scan(model_config, variables, scan, figure)
            results["scans"][scan.scan_id] = rows
            md_rows += [(f"{scan.scan_id} {name}", r) for name, r in rows.items()]
        md = (f"## large: {cfg.dataset} {cfg.test_split}, scans with > {ev.large_min_frames} "
              "frames\n\n")
        md += tables.markdown_table(md_rows, ("num_cameras", "num_edges", "mean", "median",
                                              "nsnt", "time_s", "averaging_s", "peak_rss_mb",
                                              "device_peak_mb"))
        tables.write_results(self.out_dir, results, md)
        return results

    def evaluate_scan(self, model_config, variables, scan, figure_path=None):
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

        ev = self.evals
        clouds = overlap_lib.frame_clouds(scan)
        edges = sampling.view_graph(clouds)
        del clouds
        gt = np.stack([f.rotation for f in scan.frames]).astype(np.float32)
        paths = [f.image_path for f in scan.frames]
        size = self.config.data.image_size
        keep_aspect = self.config.data.get("keep_aspect_ratio", False)
        start = time.perf_counter()
        rotations, rel, conf, ok = inference.predict_scene(
            variables, model_config, lambda k: load_image(paths[k], size, keep_aspect), edges,
            num_images=len(paths))
        total_s = time.perf_counter() - start
        start = time.perf_counter()
        jax.block_until_ready(sparse_averaging.sparse_cara(
            edges[:, 0], edges[:, 1], rel, conf, len(paths),
            CaraOptions.from_model_config(model_config)).rotations)
        averaging_s = time.perf_counter() - start
        errors = np.asarray(metrics.rotation_errors_deg(jnp.asarray(rotations), jnp.asarray(gt)))
        acc = metrics.ErrorAccumulator()
        acc.add(errors[None], np.array([ok]))
        row = dict(acc.summary(), num_cameras=len(paths), num_edges=len(edges), time_s=total_s,
                   averaging_s=averaging_s, peak_rss_mb=peak_rss_mb(),
                   device_peak_mb=device_peak_mb())
        identity = metrics.ErrorAccumulator()
        identity.add(np.asarray(evaluation.identity_errors_deg(gt))[None], np.array([True]))
        rows = {"EAR-Net": row,
                evaluation.IDENTITY_NAME: dict(identity.summary(), num_cameras=len(paths),
                                               num_edges=len(edges))}
        if figure_path is not None:
            centers = np.stack([f.pose[:3, 3] for f in scan.frames])
            figures.plot_frustums(rotations, gt, centers, figure_path, every=ev.frustum_every,
                                  text=f"EAR-Net: mean {row['mean']:.1f} / median "
                                       f"{row['median']:.1f} deg, {total_s:.1f} s")
        if ev.large_classical:
            lookup = frames.FrameLookup(scan.frames)
            shape = lookup.image(scan.frames[0]).shape  # the frames of a scan share one size
            ks = np.stack([lookup.intrinsics(f, shape) for f in scan.frames])
            start = time.perf_counter()
            result = classical.classical_image_set(frames.DecodedFrames(scan.frames), ks, edges,
                                                   num_features=ev.classical_features)
            acc = metrics.ErrorAccumulator()
            err = metrics.rotation_errors_deg(jnp.asarray(result.rotations, jnp.float32),
                                              jnp.asarray(gt))
            acc.add(np.asarray(err)[None], np.array([result.ok]))
            rows[evaluation.CLASSICAL_NAME] = dict(
                acc.summary(), num_cameras=len(paths), num_edges=len(edges),
                time_s=time.perf_counter() - start, model_s=result.model_seconds,
                averaging_s=result.averaging_seconds, failed_pairs=result.num_failed_pairs)
        return rows


class PairsEvaluator(Evaluator):
    """ScanNet pair protocol (SuperGlue / LoFTR / LightGlue): relative-rotation error of
    EAR-Net, SIFT+MNN+5-point and identity on every pair of `evals.pairs_file`."""

    setup = "pairs"

    def run(self, model_config, variables):
        ev = self.evals
        if not (ev.pairs_file and ev.pairs_root):
            raise ValueError("pairs setup needs evals.pairs_file and evals.pairs_root")
        pairs_list = pair_protocol.read_pairs(ev.pairs_file)
        methods = {
            PAIR_MODEL_NAME: pair_protocol.model_method(variables, model_config),
            PAIR_CLASSICAL_NAME: pair_protocol.sift_method(ev.classical_features),
            evaluation.IDENTITY_NAME: pair_protocol.identity_method,
        }
        result = pair_protocol.evaluate_pairs(pairs_list, ev.pairs_root, methods)
        rows = result.summaries()
        records = [dict(r, errors_deg={name: (float(e[k]) if np.isfinite(e[k]) else None)
                                       for name, e in result.errors.items()})
                   for k, r in enumerate(result.records)]
        results = dict(setup="pairs", pairs_file=str(ev.pairs_file),
                       pairs_root=str(ev.pairs_root), num_pairs=len(pairs_list),
                       num_scored=len(records), num_skipped=len(result.skipped),
                       thresholds_deg=list(pair_protocol.THRESHOLDS_DEG), rows=rows,
                       skipped=result.skipped, pairs=records)
        md = (f"## pairs: {ev.pairs_file}, {len(records)} pairs scored, "
              f"{len(result.skipped)} skipped\n\n")
        md += tables.markdown_table(list(rows.items()), ("mean", "median", "acc5", "acc10",
                                                         "acc20", "auc5", "auc10", "auc20",
                                                         "nsnt", "time_s"))
        if result.skipped:
            md += "\n\nSkipped:\n" + "\n".join(f"- line {s['line']}: {s['reason']}"
                                                 for s in result.skipped)
        tables.write_results(self.out_dir, results, md)
        return results


EVALUATORS = dict(basic=BasicEvaluator, large=LargeEvaluator, cross=CrossEvaluator,
                  corrupted=CorruptedEvaluator, lowoverlap=LowOverlapEvaluator,
                  pairs=PairsEvaluator)


def make(setup, config, out_dir, workdir=None):
    """The evaluator of `setup` (`SETUPS`) for `config` (data keys and `config.evals`)."""
    if setup not in EVALUATORS:
        raise ValueError(f"setup must be one of {SETUPS}, got {setup!r}")
    unknown = set(config.evals.variants) - set(evaluation.VARIANTS)
    if unknown:
        raise ValueError(f"unknown evals.variants {sorted(unknown)}; valid: "
                         f"{list(evaluation.VARIANTS)}")
    return EVALUATORS[setup](config, out_dir, workdir)
