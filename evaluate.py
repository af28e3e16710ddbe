"""Evaluates trained EAR-Net checkpoints with the paper's protocol.

    python evaluate.py --checkpoint runs/synthetic [--config configs/synthetic.py] \
        [--setup basic|large|cross|corrupted|lowoverlap|pairs] [--out DIR] \
        [--config.data.root=...] [--config.evals.sevenscenes_root=DIR] ...
    python evaluate.py --checkpoint runs/a --checkpoint runs/b   # one table, a row each
    python evaluate.py --checkpoint CKPT --setup pairs \
        --config.evals.pairs_file=FILE --config.evals.pairs_root=DIR

--checkpoint: a training workdir (its models/e2e, else models/pretrain), an
exported model dir or a checkpoint dir (`earnet_jax/run_dir.py`); repeated,
the basic and lowoverlap setups put every checkpoint in one table, its rows
named by the averaging it was trained with (`evaluation.model_row_name`).
--config: the data keys to evaluate on (default: the first checkpoint's own
config.json) and the evaluation options `evals` (default: configs/default.py's,
overridden with `--config.evals.<key>=...`; without --config only those keys
may be overridden); the model keys come from each checkpoint, except those that change
no parameter, set with `--model_runtime KEY=VALUE` (e.g. `pair_fit=epipolar` for an
export recorded before that key existed). Writes
`OUT/<setup>/results.json` and `results.md` (also printed) plus figures; OUT
defaults to `<first checkpoint>/eval`. See `earnet_jax/evaluation/setups.py`.
"""

import ast
import pathlib
import sys

from absl import app, flags, logging
from ml_collections import config_flags

from earnet_jax import config_cli, run_dir
from earnet_jax.cpu import process
from earnet_jax.evaluation import setups as evaluators
from earnet_jax.evaluation import trained

_DEFAULT_CONFIG = pathlib.Path(__file__).resolve().parent / "configs" / "default.py"
try:  # a default config file is loaded, overrides and all, as the flag is defined
    _CONFIG = config_flags.DEFINE_config_file(
        "config", str(_DEFAULT_CONFIG), "Config file: data keys and evaluation options (evals).")
except (AttributeError, KeyError):  # an override of a key the config lacks
    sys.exit(config_cli.unknown_overrides_message(sys.argv, _DEFAULT_CONFIG))
_CHECKPOINT = flags.DEFINE_multi_string(
    "checkpoint", None, "Workdir, exported model dir or checkpoint dir (repeatable).",
    required=True)
_SETUP = flags.DEFINE_enum("setup", "basic", list(evaluators.SETUPS), "Evaluation setup.")
_OUT = flags.DEFINE_string("out", "", "Output directory (default: <first checkpoint>/eval).")
_MODEL_RUNTIME = flags.DEFINE_multi_string(
    "model_runtime", [], "KEY=VALUE: a model key that changes no parameter "
    "(earnet_jax.models.earnet.RUNTIME_KEYS, e.g. pair_fit=epipolar), set for every "
    "checkpoint (repeatable; VALUE a Python literal or a plain string).")
_CPU_HOST_TUNING = flags.DEFINE_bool(
    "cpu_host_tuning", True, "On CPU hosts: XLA's own CPU kernels and huge pages "
    "(earnet_jax.cpu.process.tune_cpu_host); --nocpu_host_tuning leaves the process as is.")


def _runtime_override(text):
    """`KEY=VALUE` -> (key, value): VALUE as a Python literal (None, 1024, ...), else the
    plain string."""
    key, eq, value = text.partition("=")
    if not eq or not key:
        raise app.UsageError(f"--model_runtime {text!r} is not KEY=VALUE")
    try:
        return key, ast.literal_eval(value)
    except (ValueError, SyntaxError):
        return key, value


def main(argv):
    del argv
    if _CPU_HOST_TUNING.value:
        process.tune_cpu_host()  # before JAX computes; may re-execute this process
    logging.set_verbosity(logging.ERROR)  # orbax logs every restore step
    explicit = flags.FLAGS["config"].present
    data_overrides = [a for a in sys.argv[1:] if a.startswith("--config.")
                      and not a.startswith("--config.evals.")]
    if data_overrides and not explicit:
        raise app.UsageError(f"{data_overrides[0]}: without --config only --config.evals.<key> "
                             "may be overridden (the data keys are the checkpoint's)")
    checkpoints = _CHECKPOINT.value
    if len(checkpoints) > 1 and _SETUP.value not in evaluators.MULTI_MODEL_SETUPS:
        raise app.UsageError(f"--setup {_SETUP.value} takes one --checkpoint; only "
                             f"{' and '.join(evaluators.MULTI_MODEL_SETUPS)} put several in "
                             "one table")
    evals = _CONFIG.value.evals
    if _SETUP.value == "pairs" and not (evals.pairs_file and evals.pairs_root):
        raise app.UsageError("--setup pairs needs --config.evals.pairs_file and "
                             "--config.evals.pairs_root")
    runtime = dict(_runtime_override(text) for text in _MODEL_RUNTIME.value)
    try:
        models = [trained.with_runtime_keys(trained.load_checkpoint(c), runtime)
                  for c in checkpoints]
    except ValueError as e:
        raise app.UsageError(str(e)) from e
    models = trained.name_models(models)
    config = trained.eval_config(models[0].run_config, evals,
                                    _CONFIG.value if explicit else None)
    out = _OUT.value or str(run_dir.eval_dir(checkpoints[0]))
    try:
        evaluator = evaluators.make(_SETUP.value, config, out, models[0].workdir)
    except ValueError as e:
        raise app.UsageError(str(e)) from e
    if len(models) == 1:
        evaluator.run(models[0].config, models[0].variables)
    else:
        evaluator.run_models([(m.name, m.config, m.variables) for m in models])


if __name__ == "__main__":
    app.run(main, flags_parser=config_cli.flags_parser(_DEFAULT_CONFIG))
