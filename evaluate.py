"""Evaluates a trained EAR-Net checkpoint with the paper's protocol.

    python evaluate.py --checkpoint runs/synthetic [--config configs/synthetic.py] \
        [--setup basic|large|cross|corrupted|lowoverlap|pairs] [--out DIR] \
        [--config.data.root=...] [--sevenscenes_root DIR] [--dtu_root DIR] ...
    python evaluate.py --checkpoint CKPT --setup pairs --pairs_file FILE --pairs_root DIR

--checkpoint: a training workdir (its models/e2e, else models/pretrain), an
exported model dir or a checkpoint dir (`earnet_jax/run_dir.py`). --config:
the data keys to evaluate on (default: the checkpoint's own config.json);
the model keys always come from the checkpoint. Writes
`OUT/<setup>/results.json` and `results.md` (also printed) plus figures;
OUT defaults to `<checkpoint>/eval`. The pairs setup reads a SuperGlue-format
pairs list (`earnet_jax/pair_protocol.py`). See `earnet_jax/evaluation.py`.
"""

from absl import app, flags, logging
from ml_collections import config_flags

from earnet_jax import evaluation, run_dir

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config file (data keys).",
                                          lock_config=False)
_CHECKPOINT = flags.DEFINE_string(
    "checkpoint", None, "Workdir, exported model dir or checkpoint dir.", required=True)
_SETUP = flags.DEFINE_enum("setup", "basic", list(evaluation.SETUPS), "Evaluation setup.")
_OUT = flags.DEFINE_string("out", "", "Output directory (default: <checkpoint>/eval).")
_BATCH = flags.DEFINE_integer("batch_size", 1, "Sets per forward pass (1: paper's timings).")
_SEEDS = flags.DEFINE_integer("num_seeds", 5, "Seeds of the random-init (w/o CAI) variant.")
_VARIANTS = flags.DEFINE_list("variants", list(evaluation.VARIANTS), "Ablation variants.")
_CLASSICAL = flags.DEFINE_integer("classical_max_sets", 20,
                                  "Sets per table for the SIFT baseline (0 none, -1 all).")
_FEATURES = flags.DEFINE_integer("classical_features", 2000, "SIFT keypoints per image.")
_LEVELS = flags.DEFINE_list("corruption_levels", ["0", "2", "4", "6", "8", "10"],
                            "Outlier images appended (corrupted setup).")
_OUTLIER_ROOT = flags.DEFINE_string(
    "outlier_root", "", "Corrupted setup: another dataset whose scans also supply outliers.")
_OUTLIER_DATASET = flags.DEFINE_string("outlier_dataset", "synthetic", "Its reader.")
_OUTLIER_SPLIT = flags.DEFINE_string("outlier_split", "test", "Its split.")
_SEVEN = flags.DEFINE_string("sevenscenes_root", "", "7-Scenes root (cross setup).")
_DTU = flags.DEFINE_string("dtu_root", "", "DTU root, MVSNet layout (cross setup).")
_CROSS_SETS = flags.DEFINE_integer("cross_sets_per_scan", 20, "Sets per cross-dataset scan.")
_CROSS_STEP = flags.DEFINE_integer("cross_frame_step", 1, "Every k-th frame of a cross scan.")
_LOW = flags.DEFINE_list("lowoverlap_range", ["0.1", "0.2"], "Low-overlap setup's range.")
_LARGE_MIN = flags.DEFINE_integer("large_min_frames", 3000, "Large setup: scans with more frames.")
_LARGE_STEP = flags.DEFINE_integer("large_frame_step", 1, "Large setup: every k-th frame.")
_LARGE_MAX = flags.DEFINE_integer("large_max_scans", 0, "Large setup: at most this many scans.")
_LARGE_CLASSICAL = flags.DEFINE_bool("large_classical", False,
                                     "Large setup: also the SIFT baseline on the view graph.")
_MAX_SETS = flags.DEFINE_integer("max_sets", 0, "At most this many sets per table (0: all).")
_SEED = flags.DEFINE_integer("seed", 0, "Seed of the random-init variant.")
_PAIRS_FILE = flags.DEFINE_string(
    "pairs_file", "", "Pairs setup: list of name0 name1 rot0 rot1 K0 K1 T_0to1 lines.")
_PAIRS_ROOT = flags.DEFINE_string("pairs_root", "",
                                  "Pairs setup: folder the image names are relative to.")


def main(argv):
    del argv
    logging.set_verbosity(logging.ERROR)  # orbax logs every restore step
    options = evaluation.EvalOptions(
        batch_size=_BATCH.value, num_seeds=_SEEDS.value, variants=tuple(_VARIANTS.value),
        classical_max_sets=_CLASSICAL.value, classical_features=_FEATURES.value,
        corruption_levels=tuple(int(k) for k in _LEVELS.value),
        outlier_dataset=_OUTLIER_DATASET.value, outlier_root=_OUTLIER_ROOT.value,
        outlier_split=_OUTLIER_SPLIT.value,
        sevenscenes_root=_SEVEN.value, dtu_root=_DTU.value,
        cross_sets_per_scan=_CROSS_SETS.value, cross_frame_step=_CROSS_STEP.value,
        lowoverlap_range=tuple(float(v) for v in _LOW.value),
        large_min_frames=_LARGE_MIN.value, large_frame_step=_LARGE_STEP.value,
        large_max_scans=_LARGE_MAX.value, large_classical=_LARGE_CLASSICAL.value,
        max_sets=_MAX_SETS.value, seed=_SEED.value,
        pairs_file=_PAIRS_FILE.value, pairs_root=_PAIRS_ROOT.value)
    unknown = set(options.variants) - set(evaluation.VARIANTS)
    if unknown:
        raise app.UsageError(f"unknown variants {sorted(unknown)}; valid: "
                             f"{list(evaluation.VARIANTS)}")
    if _SETUP.value == "pairs" and not (_PAIRS_FILE.value and _PAIRS_ROOT.value):
        raise app.UsageError("--setup pairs needs --pairs_file and --pairs_root")
    out = _OUT.value or str(run_dir.eval_dir(_CHECKPOINT.value))
    evaluation.run_setup(_SETUP.value, _CHECKPOINT.value, out, options, _CONFIG.value)


if __name__ == "__main__":
    app.run(main)
