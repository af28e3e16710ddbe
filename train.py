"""Trains EAR-Net: pair pretraining, then end-to-end; resumes from an existing workdir.

    python train.py --config configs/synthetic.py --workdir runs/synthetic
    python train.py --config configs/synthetic.py --config.e2e.num_steps=100 --workdir runs/x
"""

from earnet_jax import host_memory

if __name__ == "__main__":  # before the imports below allocate anything
    host_memory.reexec_with_huge_pages()

from absl import app, flags, logging  # noqa: E402
from ml_collections import config_flags  # noqa: E402

from earnet_jax import config_cli, training  # noqa: E402

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Training config file (configs/*.py); override fields with --config.key=value.")
_WORKDIR = flags.DEFINE_string("workdir", None, "Checkpoints, metrics and exported models.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.set_verbosity(logging.WARNING)  # progress goes to stderr; orbax's INFO is noise
    training.train_and_evaluate(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    app.run(main, flags_parser=config_cli.flags_parser())
