"""The pairs setup: the ScanNet pair protocol of SuperGlue / LoFTR / LightGlue
(`pair_protocol`) as an evaluator: EAR-Net, SIFT+MNN+5-point and identity."""


import numpy as np

from earnet_jax.evaluation import engine as evaluation
from earnet_jax.evaluation import pair_protocol, tables
from earnet_jax.evaluation.evaluator import Evaluator

PAIR_MODEL_NAME = "EAR-Net"
PAIR_CLASSICAL_NAME = "SIFT+MNN+5-point"
PAIR_COLUMNS = ("mean", "median", "acc5", "acc10", "acc20", "auc5", "auc10", "auc20", "nsnt",
                "time_s")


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
        tables.write_results(self.out_dir, results, markdown(ev.pairs_file, result))
        return results


def markdown(pairs_file, result):
    """The pairs setup's results.md of `pair_protocol.PairResults` (a value with nothing
    to average over, e.g. the mean of a method that failed on every pair, is "-")."""
    md = (f"## pairs: {pairs_file}, {len(result.records)} pairs scored, "
          f"{len(result.skipped)} skipped\n\n")
    md += tables.markdown_table(list(result.summaries().items()), PAIR_COLUMNS)
    if result.skipped:
        md += "\n\nSkipped:\n" + "\n".join(f"- line {s['line']}: {s['reason']}"
                                             for s in result.skipped)
    return md
