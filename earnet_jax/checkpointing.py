"""Orbax checkpoints: resumable training state (with the Grain iterator) and exported models.

Layout of a training workdir:
    config.json                   the run's config
    checkpoints/<stage>/<step>/   {"state": TrainState, "data": Grain iterator state}
    models/<stage>/<step>/state   {"params", "batch_stats"}; models/<stage>/config.json

`models/<stage>` is what `load_predictor` and the next stage read: an orbax
CheckpointManager directory whose single item "state" holds the variables.
"""

import json
import pathlib

import grain
import jax
import ml_collections
import orbax.checkpoint as ocp

CONFIG_FILE = "config.json"


def write_config(directory, config):
    """Writes `config` as `directory/config.json` (primary process only)."""
    if jax.process_index() != 0:
        return
    path = pathlib.Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    (path / CONFIG_FILE).write_text(config.to_json(indent=2, sort_keys=True) + "\n")


def read_config(directory):
    """The ConfigDict stored as `directory/config.json`."""
    data = json.loads((pathlib.Path(directory) / CONFIG_FILE).read_text())
    return ml_collections.ConfigDict(data)


def train_manager(directory, save_every_steps, max_to_keep=2):
    """CheckpointManager for the training state of one stage, saving every `save_every_steps`."""
    options = ocp.CheckpointManagerOptions(
        save_interval_steps=save_every_steps, max_to_keep=max_to_keep, create=True)
    return ocp.CheckpointManager(pathlib.Path(directory).absolute(), options=options)


def save_train_state(manager, step, state, data_iterator, force=False):
    """Saves state and iterator position if `step` is due (or `force`) and not saved yet.
    Returns True if saved.

    Asynchronous: call `manager.wait_until_finished()` before the process exits.
    """
    if manager.latest_step() == step:
        return False
    args = ocp.args.Composite(
        state=ocp.args.StandardSave(state), data=grain.checkpoint.CheckpointSave(data_iterator))
    return manager.save(step, args=args, force=force)


def restore_train_state(manager, abstract_state, data_iterator):
    """Restores the latest checkpoint into the shapes and shardings of `abstract_state`
    (a pytree of `jax.ShapeDtypeStruct`) and moves `data_iterator` to the saved position.

    Returns `(state, step)`, or `(None, None)` when there is no checkpoint.
    """
    step = manager.latest_step()
    if step is None:
        return None, None
    restored = manager.restore(step, args=ocp.args.Composite(
        state=ocp.args.StandardRestore(abstract_state),
        data=grain.checkpoint.CheckpointRestore(data_iterator)))
    return restored["state"], step


def abstract_like(tree):
    """Pytree of `jax.ShapeDtypeStruct` (with shardings) describing the arrays of `tree`."""
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)


def export_variables(directory, variables, config, step):
    """Writes model `variables` ({"params", "batch_stats"}) and config.json to `directory`."""
    directory = pathlib.Path(directory).absolute()
    with ocp.CheckpointManager(directory) as manager:
        manager.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(variables)),
                     force=True)
        manager.wait_until_finished()
    write_config(directory, config)


def is_exported(directory):
    """True when `directory` holds a finished export (its config.json is written last)."""
    return (pathlib.Path(directory) / CONFIG_FILE).is_file()


def load_variables(directory, abstract_variables=None):
    """Latest exported variables in `directory`, as saved, or laid out as `abstract_variables`."""
    directory = pathlib.Path(directory).absolute()
    with ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(
            create=False)) as manager:
        step = manager.latest_step()
        if step is None:
            raise FileNotFoundError(f"no checkpoint in {directory}")
        restore = (ocp.args.StandardRestore(abstract_variables)
                   if abstract_variables is not None else ocp.args.StandardRestore())
        return manager.restore(step, args=ocp.args.Composite(state=restore))["state"]
