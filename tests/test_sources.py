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


def _split_config(tmp_path, train=("all", (0, 340)), val=("all", (340, 400)),
                  test=("all", (400, 500))):
    """tiny_test with one 7-Scenes source per split, each given as (split, frame_range)."""
    config = _config(t=dict(dataset="7scenes", root=str(tmp_path), split=train[0],
                            frame_range=train[1]))
    for key, name, (split, frames) in (("val", "v", val), ("test", "x", test)):
        # The same folder spelt another way is the same data.
        config.data[f"{key}_sources"] = ml_collections.ConfigDict({name: dict(
            dataset="7scenes", root=f"{tmp_path}/.", split=split, frame_range=frames)})
    return config


@pytest.mark.parametrize("splits", [
    dict(train=("all", (0, 350))),  # frames 340-349 in train and validation
    dict(train=("all", None)),  # no range: every frame
    dict(val=("all", (380, 450))),  # validation reaches into the test frames
    dict(train=("train", None), val=("test", (0, 100)), test=("all", None)),  # "all" holds both
])
def test_frames_shared_between_splits_are_rejected(tmp_path, splits):
    with pytest.raises(ValueError, match=r"source '[tvx]' and .* source '[vx]' share frames"):
        sources.check_disjoint(_split_config(tmp_path, **splits), tmp_path)


def test_disjoint_splits_pass(tmp_path):
    sources.check_disjoint(_split_config(tmp_path), tmp_path)
    # Another split of the same dataset holds other sequences.
    sources.check_disjoint(_split_config(tmp_path, train=("train", None), val=("test", (0, 100)),
                                         test=("test", (100, 200))), tmp_path)
    assert sources.data_sources(_config(), tmp_path, "val") == []  # no flat validation keys


def test_rooms_rendered_with_other_settings_stop_the_run(tmp_path):
    config = runpy.run_path(str(TINY))["get_config"]()
    config.data.synthetic.update(num_scans=2, num_frames=12)
    sources.prepare_data(config, tmp_path)
    rendered = sorted(p.name for p in run_dir.synthetic_data_dir(tmp_path).iterdir())
    sources.prepare_data(config, tmp_path)  # the same settings: the rooms are reused
    assert sorted(p.name for p in run_dir.synthetic_data_dir(tmp_path).iterdir()) == rendered
    config.data.synthetic.num_frames = 13
    with pytest.raises(ValueError, match=r"rendered with .*\"num_frames\": 12.* asks for "
                                         r".*\"num_frames\": 13.*delete"):
        sources.prepare_data(config, tmp_path)
