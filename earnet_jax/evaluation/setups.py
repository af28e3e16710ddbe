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

from earnet_jax.evaluation import basic, corrupted, cross, large, pairs
from earnet_jax.evaluation import engine as evaluation

SETUPS = ("basic", "large", "cross", "corrupted", "lowoverlap", "pairs")
MULTI_MODEL_SETUPS = ("basic", "lowoverlap")  # `run_models`: several models in one table


EVALUATORS = dict(basic=basic.BasicEvaluator, large=large.LargeEvaluator,
                  cross=cross.CrossEvaluator, corrupted=corrupted.CorruptedEvaluator,
                  lowoverlap=basic.LowOverlapEvaluator, pairs=pairs.PairsEvaluator)


def make(setup, config, out_dir, workdir=None):
    """The evaluator of `setup` (`SETUPS`) for `config` (data keys and `config.evals`)."""
    if setup not in EVALUATORS:
        raise ValueError(f"setup must be one of {SETUPS}, got {setup!r}")
    unknown = set(config.evals.variants) - set(evaluation.VARIANTS)
    if unknown:
        raise ValueError(f"unknown evals.variants {sorted(unknown)}; valid: "
                         f"{list(evaluation.VARIANTS)}")
    return EVALUATORS[setup](config, out_dir, workdir)
