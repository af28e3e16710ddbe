"""Trains EAR-Net: pair pretraining, then end-to-end; resumes from an existing workdir.

    python train.py --config configs/synthetic.py --workdir runs/synthetic
    python train.py --config configs/synthetic.py --config.e2e.num_steps=100 --workdir runs/x
"""

from absl import app, flags, logging
from ml_collections import config_flags

from earnet_jax import config_cli, training
from earnet_jax.cpu import process

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Training config file (configs/*.py); override fields with --config.key=value.")
_WORKDIR = flags.DEFINE_string("workdir", None, "Checkpoints, metrics and exported models.")
_CPU_HOST_TUNING = flags.DEFINE_bool(
    "cpu_host_tuning", True, "On CPU hosts: XLA's own CPU kernels and huge pages "
    "(earnet_jax.cpu.process.tune_cpu_host); --nocpu_host_tuning leaves the process as is.")
flags.mark_flags_as_required(["config", "workdir"])


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    if _CPU_HOST_TUNING.value:
        process.tune_cpu_host()  # before JAX computes; may re-execute this process
    logging.set_verbosity(logging.WARNING)  # progress goes to stderr; orbax's INFO is noise
    training.train_and_evaluate(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    app.run(main, flags_parser=config_cli.flags_parser())
