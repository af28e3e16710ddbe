"""The run directory: where training writes and what evaluation, inference and convert read.

Layout of a training workdir (the paths are the functions below):
    config.json                   the run config, written when training starts
    checkpoints/<stage>/<step>/   resumable training state: items "state" (TrainState)
                                  and "data" (Grain iterator position)
    models/<stage>/<step>/state   the exported model {"params", "batch_stats"} (the best
                                  on validation when the config has validation sources,
                                  else the last step's), with
    models/<stage>/config.json    the run config (written last: its presence marks a
                                  finished export, `checkpointing.is_exported`)
    selection/<stage>/            validation history (history.json) and the best model so
                                  far (best/), when the config has validation sources
    data/synthetic/               rendered synthetic scans (sources with an empty root)
    data/<split>/<source>/        sets.npz, prepared_<size tag>.npz (+ images_<tag>.npy),
                                  data_config.json (what they were built from)
    metrics.jsonl, tensorboard/   training metrics
    summary.json                  the final test tables
    eval/<setup>/                 evaluate.py's default output

What is inside one saved directory (orbax items, config.json) is
`checkpointing`'s; this module names the directories and finds a model in
them: `load_model(path) -> (model_config, variables)` takes a run workdir,
an exported model dir or a checkpoint dir (`locate_model`).
"""

import pathlib
from typing import NamedTuple

import ml_collections

from earnet_jax import checkpointing
from earnet_jax.data.prepare import image_hw, size_tag
from earnet_jax.models import earnet as model_lib

# Stages whose exported model `locate_model` takes from a workdir, in order of preference.
MODEL_STAGES = ("e2e", "pretrain")


def config_file(directory):
    """`directory/config.json`: the run config of a workdir, or an export's config."""
    return pathlib.Path(directory) / checkpointing.CONFIG_FILE


def checkpoint_dir(workdir, stage):
    """Orbax CheckpointManager dir of a stage's resumable training state."""
    return pathlib.Path(workdir) / "checkpoints" / stage


def model_dir(workdir, stage):
    """Exported model of a stage (what the next stage and `load_model` read)."""
    return pathlib.Path(workdir) / "models" / stage


def selection_file(workdir, stage):
    """A stage's validation history (`model_selection.Selection`)."""
    return pathlib.Path(workdir) / "selection" / stage / "history.json"


def best_model_dir(workdir, stage):
    """A stage's best model on validation so far (exported like `model_dir`)."""
    return pathlib.Path(workdir) / "selection" / stage / "best"


def synthetic_data_dir(workdir):
    """Where training renders the synthetic dataset of a source with an empty root."""
    return pathlib.Path(workdir) / "data" / "synthetic"


def index_dir(workdir, split, source):
    """Image-set index and prepared images of one data source of a split."""
    return pathlib.Path(workdir) / "data" / split / source


def sets_file(workdir, split, source):
    """The source's sampled image sets (`make_sets.build_index`)."""
    return index_dir(workdir, split, source) / "sets.npz"


def prepared_index_file(workdir, split, source, image_size, keep_aspect_ratio):
    """The source's sets decoded at `image_size` (the name `prepare.prepare` writes)."""
    tag = size_tag(image_size, keep_aspect_ratio)
    return index_dir(workdir, split, source) / f"prepared_{tag}.npz"


def data_stamp_file(workdir, split, source):
    """JSON of the data config the source's index and prepared images were built from."""
    return index_dir(workdir, split, source) / "data_config.json"


def metrics_file(workdir):
    """Training metrics, one JSON record a line."""
    return pathlib.Path(workdir) / "metrics.jsonl"


def tensorboard_dir(workdir):
    """TensorBoard event files of the training metrics."""
    return pathlib.Path(workdir) / "tensorboard"


def summary_file(workdir):
    """Final test tables `{test source: {row: summary}}`."""
    return pathlib.Path(workdir) / "summary.json"


def eval_dir(checkpoint):
    """Default output folder of evaluate.py for a `--checkpoint` path."""
    return pathlib.Path(checkpoint) / "eval"


class ModelLocation(NamedTuple):
    """Where a model's files are (`locate_model`).

    model_dir: orbax CheckpointManager dir whose item "state" of the latest
        step holds the variables (an export) or a TrainState (a training
        checkpoint).
    config_file: the config.json (run config, or `{"model": ...}`) it belongs to.
    workdir: the run workdir it lies in, None when that cannot be told.
    """

    model_dir: pathlib.Path
    config_file: pathlib.Path
    workdir: pathlib.Path | None


def has_steps(directory):
    """True when `directory` holds orbax step folders (`<step>/`, digits only)."""
    return any(p.is_dir() and p.name.isdigit() for p in directory.iterdir())


def _workdir_above(directory):
    """The workdir of a `model_dir` or `checkpoint_dir`, else None."""
    if len(directory.parents) < 2:
        return None
    workdir, stage = directory.parents[1], directory.name
    return workdir if directory in (model_dir(workdir, stage),
                                    checkpoint_dir(workdir, stage)) else None


def locate_model(path):
    """The model of `path`: a run workdir (its exported `models/e2e`, else
    `models/pretrain`), an exported model dir, or a checkpoint dir (orbax
    steps, e.g. `<workdir>/checkpoints/<stage>`).

    The config is the dir's config.json, else its parent's, else (a
    `checkpoint_dir`) its workdir's. Raises FileNotFoundError naming what was
    looked for when `path` is missing, holds neither an export nor checkpoint
    steps, or has no config.json.
    """
    path = pathlib.Path(path)
    exports = [model_dir(path, stage) for stage in MODEL_STAGES]
    wanted = (f"expected a run workdir with {' or '.join(str(config_file(e)) for e in exports)}"
              f", or an exported model / checkpoint dir: orbax <step>/ folders and "
              f"{checkpointing.CONFIG_FILE} there or in its parent")
    if not path.is_dir():
        raise FileNotFoundError(f"no model at {path}: no such directory ({wanted})")
    for exported in exports:
        if checkpointing.is_exported(exported):
            return ModelLocation(exported, config_file(exported), path)
    if not has_steps(path):
        stages = sorted(p.name for p in path.glob("checkpoints/*") if p.is_dir())
        hint = (f"; it has training checkpoints of {stages}: pass "
                f"{checkpoint_dir(path, '<stage>')} to load one" if stages else "")
        raise FileNotFoundError(f"no model in {path} ({wanted}){hint}")
    workdir = _workdir_above(path)
    candidates = [config_file(path), config_file(path.parent)]
    if workdir is not None and path == checkpoint_dir(workdir, path.name):
        candidates.append(config_file(workdir))  # training checkpoints carry no config
    for candidate in candidates:
        if candidate.is_file():
            return ModelLocation(path, candidate, workdir)
    raise FileNotFoundError(f"checkpoint steps in {path} but no config: looked for "
                            + ", ".join(map(str, candidates)))


def model_config_from(config):
    """Model ConfigDict of a run config (key "model") or of a bare model config (a
    ConfigDict or the dict of its JSON), as `model.build_model` takes it.

    Keys an older config lacks get their `model.default_model_config()`
    values, JSON lists become tuples again, and a run config whose model has
    no `image_size` (written before models recorded it) takes
    `data.image_size` as `(H, W)`. A retired key (`model.RETIRED_KEYS`, recorded before
    its retirement) is dropped when it is off, and refused when it is on
    (`model.drop_retired_keys`).
    """
    data = config.to_dict() if isinstance(config, ml_collections.ConfigDict) else dict(config)
    # Runs recorded before an option's retirement hold it, mostly at its off value: that
    # is today's model, so the key goes; a model trained with it on does not load.
    model = model_lib.drop_retired_keys(data.get("model", data))
    cfg = model_lib.default_model_config()
    for key, value in model.items():
        cfg[key] = tuple(value) if isinstance(value, list) else value
    if "image_size" not in model and "image_size" in data.get("data", {}):
        cfg.image_size = image_hw(data["data"]["image_size"])
    return cfg


def model_variables(state):
    """`{"params", "batch_stats"}` of a restored "state" item: an export's variables,
    or a training checkpoint's TrainState, whose moving average is its model when it
    keeps one (`training.state_model`) and whose optimizer state and counters are
    dropped (a model without BatchNorm has no "batch_stats")."""
    state = state.get("ema") or state
    return {k: state[k] for k in ("params", "batch_stats") if k in state}


class LoadedModel(NamedTuple):
    """A model and the config it was saved with (`load_model_and_config`).

    location: where its files are (`locate_model`).
    run_config: its config.json as stored (a run config, or `{"model": ...}`).
    model_config: the model keys normalised by `model_config_from`.
    variables: `{"params", "batch_stats"}` of its latest step.
    """

    location: ModelLocation
    run_config: ml_collections.ConfigDict
    model_config: ml_collections.ConfigDict
    variables: dict


def load_model_and_config(path):
    """The `LoadedModel` at `path` (`locate_model`): located once and its config.json read
    once, for callers that need the run config as well as the model."""
    location = locate_model(path)
    run_config = checkpointing.read_config(location.config_file.parent)
    variables = checkpointing.load_variables(location.model_dir)
    return LoadedModel(location, run_config, model_config_from(run_config),
                       model_variables(variables))


def load_model(path):
    """`(model_config, {"params", "batch_stats"})` of the model at `path` (`locate_model`):
    the latest step of its checkpoint dir, the config normalised by `model_config_from`."""
    loaded = load_model_and_config(path)
    return loaded.model_config, loaded.variables


def save_model(directory, variables, model_config, step=0):
    """Exports `variables` with config `{"model": model_config}` to `directory`, in the
    layout `load_model` reads (training exports carry the whole run config instead)."""
    config = ml_collections.ConfigDict({"model": model_config.to_dict()})
    checkpointing.export_variables(directory, model_variables(variables), config, step)
