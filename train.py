"""Trains EAR-Net: pair pretraining, then end-to-end; resumes from an existing workdir.

    python train.py --config configs/synthetic.py --workdir runs/synthetic
    python train.py --config configs/synthetic.py --config.e2e.num_steps=100 --workdir runs/x
"""

import runpy
import sys

import ml_collections
from absl import app, flags, logging
from ml_collections import config_flags

from earnet_jax import training

_CONFIG = config_flags.DEFINE_config_file(
    "config", None, "Training config file (configs/*.py); override fields with --config.key=value.")
_WORKDIR = flags.DEFINE_string("workdir", None, "Checkpoints, metrics and exported models.")
flags.mark_flags_as_required(["config", "workdir"])


def config_keys(config, prefix=""):
    """Dotted names of every leaf field of a ConfigDict, e.g. "e2e.learning_rate"."""
    keys = []
    for name, value in config.items():
        if isinstance(value, ml_collections.ConfigDict):
            keys.extend(config_keys(value, f"{prefix}{name}."))
        else:
            keys.append(prefix + name)
    return keys


def unknown_overrides_message(argv):
    """Error text for the `--config.<key>=...` arguments of `argv` that the config file
    given by `--config` lacks, listing the valid keys.

    config_flags fails on such keys while parsing, before its config exists,
    so the file (`path.py` or `path.py:arg`) is loaded here again.
    """
    spec = next(a.split("=", 1)[1] if "=" in a else argv[k + 1]
                for k, a in enumerate(argv) if a.split("=", 1)[0] == "--config")
    path, _, arg = spec.partition(":")
    get_config = runpy.run_path(path)["get_config"]
    valid = config_keys(get_config(arg) if arg else get_config())
    given = [a.removeprefix("--config.").split("=")[0] for a in argv if a.startswith("--config.")]
    unknown = [k for k in given if k not in valid]
    return (f"unknown config key(s): {', '.join(unknown)}\nvalid keys:\n  "
            + "\n  ".join(valid))


def parse_flags(argv):
    """absl flag parsing; an unknown `--config.<key>` exits with the list of valid keys."""
    try:
        return flags.FLAGS(argv)
    except (AttributeError, KeyError):  # config_flags' error for a key the config lacks
        sys.exit(unknown_overrides_message(argv))


def main(argv):
    if len(argv) > 1:
        raise app.UsageError(f"unexpected arguments: {argv[1:]}")
    logging.set_verbosity(logging.WARNING)  # progress goes to stderr; orbax's INFO is noise
    training.train_and_evaluate(_CONFIG.value, _WORKDIR.value)


if __name__ == "__main__":
    app.run(main, flags_parser=parse_flags)
