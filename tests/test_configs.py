"""configs/: every config starts from configs/default.py and only changes its values (its
dataset sources use the fields training knows); configs import only ml_collections and
their base config; importing earnet_jax or loading a config leaves the environment as
it was."""

import ast
import pathlib
import runpy
import subprocess
import sys
import textwrap

import ml_collections
import pytest

from earnet_jax.data import sources
from earnet_jax.evaluation import engine as evaluation
from earnet_jax.models import earnet as model_lib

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
def test_config_has_the_default_keys_and_imports_only_its_base(path):
    assert {m for m in _imported_modules(path)
            if m not in ("ml_collections", "configs") and not m.startswith("configs.")} == set()
    default = runpy.run_path(str(CONFIGS / "default.py"))["get_config"]()
    config = runpy.run_path(str(path))["get_config"]()
    # Dataset sources are free-form dicts under their names, checked field by field.
    free_form = ("data.train_sources.", "data.test_sources.", "data.val_sources.")
    assert ({k for k in _leaf_keys(config) if not k.startswith(free_form)}
            == {k for k in _leaf_keys(default) if not k.startswith(free_form)})
    for split in sources.SPLITS:
        for name, entry in config.data[f"{split}_sources"].items():
            assert set(entry) <= set(sources.source_defaults()), (split, name)


def test_default_evaluates_every_variant():
    default = runpy.run_path(str(CONFIGS / "default.py"))["get_config"]()
    assert tuple(default.evals.variants) == tuple(evaluation.VARIANTS)


def test_default_model_keys_are_the_packages():
    default = runpy.run_path(str(CONFIGS / "default.py"))["get_config"]()
    assert default.model.to_dict() == model_lib.default_model_config().to_dict()


def test_import_and_config_load_leave_the_environment_unchanged(subprocess_env):
    """In a fresh process: every earnet_jax module imported and every config loaded, then
    os.environ compared with a copy taken first. The dependencies are imported before
    the copy: OpenCV's import sets LD_LIBRARY_PATH by itself."""
    script = textwrap.dedent(f"""
        import os, pkgutil, importlib, runpy, pathlib
        import cv2, flax, grain, jax, matplotlib, optax, orbax.checkpoint, scipy
        before = dict(os.environ)
        import earnet_jax
        names = [m.name for m in pkgutil.walk_packages(earnet_jax.__path__, "earnet_jax.")
                 if not m.name.startswith("earnet_jax.torch")]
        for name in names:
            importlib.import_module(name)
        for path in sorted(pathlib.Path({str(CONFIGS)!r}).glob("*.py")):
            if path.stem != "__init__":
                runpy.run_path(str(path))["get_config"]()
        changed = sorted(k for k in before.keys() | os.environ.keys()
                         if before.get(k) != os.environ.get(k))
        print(len(names), changed)
    """)
    out = subprocess.run([sys.executable, "-c", script], env=subprocess_env, capture_output=True,
                         text=True, check=True).stdout.split(maxsplit=1)
    assert int(out[0]) > 40 and out[1].strip() == "[]"
