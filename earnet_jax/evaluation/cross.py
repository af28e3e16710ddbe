"""The cross-dataset setup (paper Table 4): 7-Scenes and DTU sets.

7-Scenes sets are sampled by depth overlap (`config.data.overlap_range`), DTU
sets (no depth; either layout of `data/dtu.py`) by pairwise viewing angle in
`evals.cross_angle_range` degrees.
"""


from earnet_jax.evaluation import classical_frames as frames
from earnet_jax.evaluation import tables
from earnet_jax.evaluation.evaluator import Evaluator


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
                               angle_range=tuple(ev.cross_angle_range),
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
