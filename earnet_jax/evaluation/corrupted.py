"""The corrupted setup (paper Fig. 7): sets with k outlier images from other scans
appended; one index with the largest k, whose first set_size + k images give level k."""


from earnet_jax.evaluation import engine as evaluation
from earnet_jax.evaluation import figures, tables
from earnet_jax.evaluation.evaluator import Evaluator
from earnet_jax.evaluation.trained import data_root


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
