"""Shared pytest setup.

Grain workers read absl flags, so flags are parsed before any test runs. The tests run
with the XLA flag that train.py sets on CPU hosts (`cpu.process.apply_xla_flags`) and with
XLA's cheapest CPU backend optimisation (the tests are compile-bound: the default run took
11 min instead of 14 with it; results move by rounding only), both set here before JAX
computes anything; test subprocesses inherit them.
"""

import os
import pathlib
import runpy
import sys

import pytest
from absl import flags

from earnet_jax.cpu import process

flags.FLAGS(sys.argv[:1], known_only=True)
process.apply_xla_flags()
CHEAP_COMPILE_FLAG = "--xla_backend_optimization_level=0"
if CHEAP_COMPILE_FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {CHEAP_COMPILE_FLAG}".strip()

SHARED_DATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"
SEVEN_SCENES = SHARED_DATA / "7scenes-sample"
TINY_CONFIG = pathlib.Path(__file__).resolve().parents[1] / "configs" / "tiny_test.py"


@pytest.fixture(scope="session")
def seven_scenes_root():
    """Path of the real 7-Scenes sample; skips when `../shared` is absent."""
    if not (SEVEN_SCENES / "seq-01").is_dir():
        pytest.skip(f"7-Scenes sample not found at {SEVEN_SCENES}")
    return SEVEN_SCENES


@pytest.fixture(scope="session")
def tiny_dataset_root(tmp_path_factory):
    """Synthetic scans in the layout of configs/tiny_test.py (2 scans: 1 train, 1 test)."""
    from earnet_jax.data import synthetic

    syn = runpy.run_path(str(TINY_CONFIG))["get_config"]().data.synthetic
    root = tmp_path_factory.mktemp("synthetic")
    synthetic.generate_dataset(root, num_scans=syn.num_scans, num_frames=syn.num_frames,
                               size=tuple(syn.render_size), seed=syn.seed, num_workers=1)
    return root


@pytest.fixture(scope="session")
def subprocess_env(tmp_path_factory):
    """Environment of test subprocesses: the checkout on PYTHONPATH (scripts under tests/
    load configs, which import their base from `configs`), a shared persistent
    compilation cache, and this process's XLA flags (the cheap compile above: every run
    that a test compares uses the same flags)."""
    paths = (str(TINY_CONFIG.parents[1]), os.environ.get("PYTHONPATH"))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in paths if p),
               JAX_COMPILATION_CACHE_DIR=str(tmp_path_factory.mktemp("jax_cache")),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    env.pop("JAX_NUM_CPU_DEVICES", None)
    return env


def pytest_collection_modifyitems(config, items):
    """Skips `cpu_only` tests (the CPU layer set's kernels) on GPU / TPU hosts."""
    import jax

    if jax.default_backend() == "cpu":
        return
    skip = pytest.mark.skip(reason=f"cpu_only: JAX's backend here is {jax.default_backend()}")
    for item in items:
        if "cpu_only" in item.keywords:
            item.add_marker(skip)


@pytest.fixture
def x64():
    """Float64 JAX inside the test (references computed at full precision)."""
    import jax  # here, not at the top: the XLA flags above are set before JAX loads

    with jax.enable_x64(True):
        yield
