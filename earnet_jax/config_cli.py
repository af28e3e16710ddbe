"""Command-line config handling shared by train.py and evaluate.py: absl flag parsing
that answers an unknown `--config.<key>=...` with the keys the config does have."""

import runpy
import sys

import ml_collections
from absl import flags


def config_keys(config, prefix=""):
    """Dotted names of every leaf field of a ConfigDict, e.g. "e2e.learning_rate"."""
    keys = []
    for name, value in config.items():
        if isinstance(value, ml_collections.ConfigDict):
            keys.extend(config_keys(value, f"{prefix}{name}."))
        else:
            keys.append(prefix + name)
    return keys


def unknown_overrides_message(argv, default_config=None):
    """Error text for the `--config.<key>=...` arguments of `argv` that the config file
    given by `--config` (else `default_config`) lacks, listing the valid keys.

    config_flags fails on such keys while parsing, before its config exists,
    so the file (`path.py` or `path.py:arg`) is loaded here again.
    """
    spec = next((a.split("=", 1)[1] if "=" in a else argv[k + 1]
                 for k, a in enumerate(argv) if a.split("=", 1)[0] == "--config"),
                default_config)
    path, _, arg = str(spec).partition(":")
    get_config = runpy.run_path(path)["get_config"]
    valid = config_keys(get_config(arg) if arg else get_config())
    given = [a.removeprefix("--config.").split("=")[0] for a in argv if a.startswith("--config.")]
    unknown = [k for k in given if k not in valid]
    return (f"unknown config key(s): {', '.join(unknown)}\nvalid keys:\n  "
            + "\n  ".join(valid))


def flags_parser(default_config=None):
    """An `app.run(..., flags_parser=...)` parser: absl parsing, and an unknown
    `--config.<key>` exits with the list of valid keys."""
    def parse(argv):
        try:
            return flags.FLAGS(argv)
        except (AttributeError, KeyError):  # config_flags' error for a key the config lacks
            sys.exit(unknown_overrides_message(argv, default_config))
    return parse
