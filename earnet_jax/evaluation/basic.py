"""The basic setup (paper Table 1) and the low-overlap setup (Table 6): the config's test
sets at the data config's or `evals.lowoverlap_range`'s pairwise overlap."""


from earnet_jax.data import make_sets
from earnet_jax.evaluation import tables
from earnet_jax.evaluation.evaluator import Evaluator
from earnet_jax.evaluation.trained import data_root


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
