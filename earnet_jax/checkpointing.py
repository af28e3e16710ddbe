"""Orbax checkpoints: resumable training state (with the Grain iterator) and exported models.

What one saved directory holds; where those directories lie in a workdir is
`run_dir`'s. A training checkpoint dir is a CheckpointManager whose steps
hold items "state" (TrainState) and "data" (Grain iterator state). An
exported model dir is a CheckpointManager whose single item "state" holds
`{"params", "batch_stats"}`, with `config.json` beside the steps, written
last (`is_exported`).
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


def restore_train_state(manager, abstract_state, data_iterator, log=print):
    """Restores the newest readable checkpoint into the shapes and shardings of
    `abstract_state` (a pytree of `jax.ShapeDtypeStruct`) and moves `data_iterator` to
    the saved position.

    A checkpoint that fails to restore (truncated or half-written files) is
    reported through `log` and the next older one is tried; once one restores,
    the unreadable newer ones are deleted (so that training saves those steps
    again). Returns
    `(state, step)`, or `(None, None)` when there is no checkpoint; raises
    RuntimeError when checkpoints exist but none can be read.
    """
    steps = sorted(manager.all_steps(), reverse=True)
    failures, unreadable = [], []
    for step in steps:
        try:
            data_position = _resharded_data_position(pathlib.Path(manager.directory) / str(step))
            if data_position is None:
                restored = manager.restore(step, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract_state),
                    data=grain.checkpoint.CheckpointRestore(data_iterator)))
            else:
                restored = manager.restore(step, args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract_state)))
                data_iterator.set_state({"next_index": data_position})
                log(f"checkpoint at step {step} was written by another number of processes: "
                    f"this process's data position is now {data_position}")
        except Exception as error:  # noqa: BLE001 - any unreadable file means: try older
            failures.append(f"step {step}: {type(error).__name__}: {str(error)[:200]}")
            log(f"checkpoint at step {step} in {manager.directory} cannot be restored "
                f"({failures[-1]}); falling back to an older one")
            unreadable.append(step)
            continue
        for bad in unreadable:
            manager.delete(bad)
        if failures:
            log(f"resuming from step {step}, the newest complete checkpoint; deleted the "
                f"unreadable step(s) {unreadable}")
        return restored["state"], step
    if failures:
        raise RuntimeError(f"no checkpoint in {manager.directory} can be restored:\n  "
                           + "\n  ".join(failures))
    return None, None


def _resharded_data_position(step_dir):
    """This process's data position when the checkpoint in `step_dir` was written by
    another number of processes, else None.

    Process p of P reads the shard `[p::P]` of one global stream in batches
    of B / P (`data.pipeline`), so after k batches each, the P processes have
    consumed the first k global batches of B examples, whatever P is: every
    process of the new run continues at batch k. Only plain iterator states
    `{"next_index": k}` (no worker processes) are converted.
    """
    files = sorted((step_dir / "data").glob("process_*-of-*.json"))
    if not files:
        return None
    written_by = int(files[0].stem.rsplit("-of-", 1)[1])
    if written_by == jax.process_count():
        return None
    states = [json.loads(f.read_text()) for f in files]
    positions = {state.get("next_index") for state in states}
    if len(files) != written_by or any(set(st) != {"next_index"} for st in states) or \
            len(positions) != 1:
        raise ValueError(f"cannot reshard the data iterator states in {step_dir / 'data'} "
                         f"(written by {written_by} processes) to {jax.process_count()}")
    return positions.pop()


def abstract_like(tree):
    """Pytree of `jax.ShapeDtypeStruct` (with shardings) describing the arrays of `tree`."""
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)


def export_variables(directory, variables, config, step, max_to_keep=None):
    """Writes model `variables` ({"params", "batch_stats"}) and config.json to `directory`
    (keeping the newest `max_to_keep` steps there; None: all)."""
    directory = pathlib.Path(directory).absolute()
    with ocp.CheckpointManager(directory, options=ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep)) as manager:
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
