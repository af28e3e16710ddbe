"""Training data sources of a config (`data.sources.data_sources`): train source weights."""

import math
import pathlib
import runpy

import ml_collections
import pytest

from earnet_jax import run_dir
from earnet_jax.data import sources

TINY = pathlib.Path(__file__).resolve().parents[1] / "configs" / "tiny_test.py"


def _config(**train_sources):
    """configs/tiny_test.py with `data.train_sources` set to `train_sources`."""
    config = runpy.run_path(str(TINY))["get_config"]()
    config.data.train_sources = ml_collections.ConfigDict(train_sources)
    return config


@pytest.mark.parametrize("bad", [0.0, -1.0, math.inf, math.nan])
def test_train_source_weight_must_be_positive_and_finite(tmp_path, bad):
    config = _config(a=dict(dataset="synthetic", weight=1.0),
                     b=dict(dataset="synthetic", weight=bad))
    with pytest.raises(ValueError, match=r"data\.train_sources\.b: weight must be a positive "
                                         r"number, got " + repr(bad)):
        sources.data_sources(config, tmp_path, "train")


def test_valid_mixture_passes(tmp_path):
    config = _config(a=dict(dataset="synthetic", weight=1.0),
                     b=dict(dataset="synthetic", weight=0.25, sets_per_scan=7))
    got = dict(sources.data_sources(config, tmp_path, "train"))
    assert list(got) == ["a", "b"]
    assert (got["a"]["weight"], got["b"]["weight"]) == (1.0, 0.25)
    assert got["b"]["sets_per_scan"] == 7 and got["a"]["sets_per_scan"] == 100
    # Synthetic sources with no root read the run's synthetic data.
    assert got["a"]["root"] == got["b"]["root"] == str(run_dir.synthetic_data_dir(tmp_path))
    # Weights belong to train sources: test sources are not checked for them.
    config.data.test_sources = ml_collections.ConfigDict(dict(t=dict(dataset="synthetic",
                                                                     weight=0.0)))
    assert [name for name, _ in sources.data_sources(config, tmp_path, "test")] == ["t"]
