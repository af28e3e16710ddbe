"""configs/: every config starts from configs/default.py and only changes its values (its
dataset sources use the fields training knows); none imports earnet_jax.training
(training reads a config, it does not define one)."""

import ast
import pathlib
import runpy

import ml_collections
import pytest

from earnet_jax import evaluation, training

CONFIGS = pathlib.Path(__file__).resolve().parents[1] / "configs"


def _leaf_keys(config, prefix=""):
    keys = set()
    for name, value in config.items():
        if isinstance(value, ml_collections.ConfigDict):
            keys |= _leaf_keys(value, f"{prefix}{name}.")
        else:
            keys.add(prefix + name)
    return keys


def _imported_modules(path):
    modules = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            modules |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            modules |= {f"{node.module}.{alias.name}" for alias in node.names} | {node.module}
    return modules


@pytest.mark.parametrize("path", sorted(p for p in CONFIGS.glob("*.py") if p.stem != "__init__"),
                         ids=lambda p: p.stem)
def test_config_has_the_default_keys_and_no_training_import(path):
    assert not any(m.startswith("earnet_jax.training") for m in _imported_modules(path))
    default = runpy.run_path(str(CONFIGS / "default.py"))["get_config"]()
    config = runpy.run_path(str(path))["get_config"]()
    # Dataset sources are free-form dicts under their names, checked field by field.
    sources = ("data.train_sources.", "data.test_sources.")
    assert ({k for k in _leaf_keys(config) if not k.startswith(sources)}
            == {k for k in _leaf_keys(default) if not k.startswith(sources)})
    for split in ("train", "test"):
        for name, entry in config.data[f"{split}_sources"].items():
            assert set(entry) <= set(training.source_defaults()), (split, name)


def test_default_evaluates_every_variant():
    default = runpy.run_path(str(CONFIGS / "default.py"))["get_config"]()
    assert tuple(default.evals.variants) == tuple(evaluation.VARIANTS)
