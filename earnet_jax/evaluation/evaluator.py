"""The evaluator base of every setup: its config and output folder, index building, and
the one-table evaluation of an index (model variants, identity, classical baseline,
figures)."""

import pathlib

import numpy as np

from earnet_jax import inference
from earnet_jax.data import make_sets, pipeline
from earnet_jax.evaluation import classical_frames as frames
from earnet_jax.evaluation import engine as evaluation
from earnet_jax.evaluation import figures
from earnet_jax.evaluation.trained import predictor_for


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
              frame_range=None, num_outliers=0, frame_step=1, outlier_source=None,
              angle_range=make_sets.DEFAULT_ANGLE_RANGE):
        """Builds (once; reused when present) an index file under `out_dir/indices`
        (sampled by overlap, or by angle in angle_range for datasets without depth)."""
        path = self.root_dir / "indices" / f"{name}.npz"
        if not path.is_file():
            make_sets.build_index(dataset, root, split, path, sets_per_scan=sets_per_scan,
                                  set_size=self.config.data.set_size,
                                  overlap_range=overlap_range,
                                  seed=self.config.data.index_seed, frame_range=frame_range,
                                  num_outliers=num_outliers, frame_step=frame_step,
                                  outlier_source=outlier_source, angle_range=angle_range)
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
            batches = pipeline.make_dataset(  # at the fit's own size where it has one
                str(index_file), image_size=(inference.fit_input_size(model_config)
                                             or self.config.data.image_size),
                keep_aspect_ratio=self.config.data.get("keep_aspect_ratio", False),
                batch_size=ev.batch_size, seed=0, train=False, intrinsics=True,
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
