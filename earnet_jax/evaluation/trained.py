"""Trained models as the evaluators take them: a checkpoint's model and run config
(`load_checkpoint`), the config an evaluator runs on, one cached jitted predictor
per model, and the dataset root of a run."""

import dataclasses
import functools
import json
import pathlib

import ml_collections

from earnet_jax import inference, run_dir
from earnet_jax.evaluation import engine as evaluation
from earnet_jax.models import earnet as model_lib


@dataclasses.dataclass(frozen=True)
class TrainedModel:
    """A checkpoint's model (`load_checkpoint`).

    name: its table row name (`evaluation.model_row_name`, made unique by `name_models`).
    config: its model ConfigDict (`run_dir.model_config_from`).
    variables: `{"params", "batch_stats"}` on the host.
    run_config: the checkpoint's config.json, its model keys normalised.
    workdir: the run workdir it lies in (None: not known).
    path: the path it was loaded from.
    """

    name: str
    config: ml_collections.ConfigDict
    variables: dict
    run_config: ml_collections.ConfigDict
    workdir: pathlib.Path | None
    path: str


def load_checkpoint(path):
    """The `TrainedModel` at `path`: a workdir, exported model dir or checkpoint dir
    (`run_dir.locate_model`)."""
    loaded = run_dir.load_model_and_config(path)  # config.json located and read once
    run_config, model_config = loaded.run_config, loaded.model_config
    run_config.model = model_config
    return TrainedModel(evaluation.model_row_name(model_config), model_config,
                        loaded.variables, run_config, loaded.location.workdir, str(path))


def with_runtime_keys(model, overrides):
    """`model` with model keys that change no parameter (`model_lib.RUNTIME_KEYS`, e.g.
    `pair_fit`) set from `overrides` (key -> value), so that an export recorded before
    a key existed, or with another value, is evaluated with it; any other key raises
    ValueError (it would not fit the checkpoint's variables)."""
    unknown = sorted(set(overrides) - set(model_lib.RUNTIME_KEYS))
    if unknown:
        raise ValueError(f"model keys {unknown} change the model's parameters; only "
                         f"{model_lib.RUNTIME_KEYS} can be set for a trained model")
    config = model.config.copy_and_resolve_references()
    config.update(overrides)
    run_config = model.run_config.copy_and_resolve_references()
    run_config.model = config
    return dataclasses.replace(model, config=config, run_config=run_config)


def name_models(models):
    """`models` with duplicate row names made unique by their checkpoint path."""
    counts = {}
    for m in models:
        counts[m.name] = counts.get(m.name, 0) + 1
    return [dataclasses.replace(m, name=f"{m.name} ({m.path})") if counts[m.name] > 1 else m
            for m in models]


@functools.cache
def _predictor(model_json):
    mesh = evaluation.single_device_mesh()
    model_config = ml_collections.ConfigDict(json.loads(model_json))
    model = model_lib.build_model(model_config, mesh.devices.flat)
    return evaluation.Predictor(model, mesh, inference.fit_head_input(model_config))


def predictor_for(model_config):
    """The cached `evaluation.Predictor` (one device) of a model config."""
    return _predictor(model_config.to_json())


def eval_config(run_config, evals, data_config=None):
    """The config an evaluator takes: the data keys of `data_config` (default: the
    checkpoint's `run_config`), the checkpoint's model keys and `evals`."""
    config = (run_config if data_config is None else data_config).copy_and_resolve_references()
    config.unlock()
    config.model = run_config.model
    config.evals = evals.copy_and_resolve_references()
    return config


def data_root(config, workdir):
    """The config's dataset root; for synthetic data with an empty root,
    `run_dir.synthetic_data_dir(workdir)` (where training generates it)."""
    if config.data.root:
        return pathlib.Path(config.data.root)
    if workdir is None:
        raise ValueError("config.data.root is empty and the checkpoint's workdir is unknown")
    return run_dir.synthetic_data_dir(workdir)
