"""Run directory: layout paths, locating and loading a model from a workdir, an export
or a training checkpoint, and the errors when there is none."""

import json

import grain
import jax
import ml_collections
import numpy as np
import pytest

from earnet_jax import checkpointing, run_dir, training
from earnet_jax.models import earnet as model_lib

N, SIZE = 3, 32


def tiny_run_config():
    """A run config (model and data keys) of a tiny model, as training records it."""
    model = model_lib.default_model_config()
    model.update(widths=(8, 8, 16), pfa_width=16, rotation_hidden=16, confidence_hidden=(16, 8),
                 num_bins=36, image_size=(SIZE, SIZE))
    return ml_collections.ConfigDict(dict(model=model.to_dict(),
                                          data=dict(image_size=(SIZE, SIZE))))


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """`(workdir, variables)`: a workdir laid out as training leaves it after its e2e stage
    (run config, the training checkpoint at the last step and the export of its
    variables), written with training's own functions."""
    workdir = tmp_path_factory.mktemp("run") / "workdir"
    config = tiny_run_config()
    net = model_lib.build_model(run_dir.model_config_from(config))
    variables = model_lib.init_variables(net, jax.random.key(0, impl="rbg"), N, (SIZE, SIZE))
    checkpointing.write_config(workdir, config)
    tx = training.make_optimizer(ml_collections.ConfigDict(dict(
        learning_rate=1e-3, schedule="constant", encoder_lr_scale=1.0, grad_clip_norm=0.0)), 1)
    state = training.init_state(variables, tx, seed=0)
    data = iter(grain.MapDataset.range(4).to_iter_dataset())
    manager = checkpointing.train_manager(run_dir.checkpoint_dir(workdir, "e2e"), 1)
    assert checkpointing.save_train_state(manager, 2, state, data, force=True)
    manager.wait_until_finished()
    manager.close()
    checkpointing.export_variables(run_dir.model_dir(workdir, "e2e"), variables, config, 2)
    return workdir, jax.device_get(variables)


def test_layout_paths(tmp_path):
    w = tmp_path
    assert run_dir.config_file(w) == w / "config.json"
    assert run_dir.checkpoint_dir(w, "e2e") == w / "checkpoints" / "e2e"
    assert run_dir.model_dir(w, "pretrain") == w / "models" / "pretrain"
    assert run_dir.synthetic_data_dir(w) == w / "data" / "synthetic"
    assert run_dir.index_dir(w, "test", "scannet") == w / "data" / "test" / "scannet"
    assert run_dir.sets_file(w, "train", "a") == w / "data" / "train" / "a" / "sets.npz"
    assert run_dir.prepared_index_file(w, "train", "a", 32, False) == \
        w / "data" / "train" / "a" / "prepared_32x32.npz"
    assert run_dir.prepared_index_file(w, "test", "a", (24, 32), True) == \
        w / "data" / "test" / "a" / "prepared_24x32_crop.npz"
    assert run_dir.data_stamp_file(w, "test", "a") == w / "data" / "test" / "a" / "data_config.json"
    assert run_dir.metrics_file(w) == w / "metrics.jsonl"
    assert run_dir.tensorboard_dir(w) == w / "tensorboard"
    assert run_dir.summary_file(w) == w / "summary.json"
    assert run_dir.eval_dir(w) == w / "eval"


def test_load_model_from_workdir_export_and_checkpoint(workdir):
    workdir, variables = workdir
    paths = {"workdir": workdir, "export": run_dir.model_dir(workdir, "e2e"),
             "checkpoint": run_dir.checkpoint_dir(workdir, "e2e")}
    locations = {name: run_dir.locate_model(path) for name, path in paths.items()}
    assert locations["workdir"] == (paths["export"], run_dir.config_file(paths["export"]),
                                    workdir)
    assert locations["export"] == locations["workdir"]
    # The training checkpoint's config is the workdir's.
    assert locations["checkpoint"] == (paths["checkpoint"], run_dir.config_file(workdir),
                                       workdir)
    for name, path in paths.items():
        model_config, loaded = run_dir.load_model(path)
        assert set(loaded) == {"params", "batch_stats"}, name  # no optimizer state
        jax.tree.map(np.testing.assert_array_equal, loaded, variables)
        assert model_config.widths == (8, 8, 16) and model_config.image_size == (SIZE, SIZE)


def test_workdir_prefers_e2e_then_pretrain(tmp_path):
    model_config = run_dir.model_config_from(tiny_run_config())
    net = model_lib.build_model(model_config)
    variables = model_lib.init_variables(net, jax.random.key(1, impl="rbg"), N, (SIZE, SIZE))
    run_dir.save_model(run_dir.model_dir(tmp_path, "pretrain"), variables, model_config)
    assert run_dir.locate_model(tmp_path).model_dir == run_dir.model_dir(tmp_path, "pretrain")
    # An e2e export that never finished (no config.json yet) is passed over.
    (run_dir.model_dir(tmp_path, "e2e") / "3").mkdir(parents=True)
    assert run_dir.locate_model(tmp_path).model_dir == run_dir.model_dir(tmp_path, "pretrain")
    run_dir.save_model(run_dir.model_dir(tmp_path, "e2e"), variables, model_config, step=4)
    assert run_dir.locate_model(tmp_path).model_dir == run_dir.model_dir(tmp_path, "e2e")
    # A bare export (save_model) lies in no workdir.
    run_dir.save_model(tmp_path / "bare", variables, model_config)
    assert run_dir.locate_model(tmp_path / "bare") == (
        tmp_path / "bare", run_dir.config_file(tmp_path / "bare"), None)


def test_errors_name_what_was_looked_for(tmp_path, workdir):
    with pytest.raises(FileNotFoundError, match=r"no such directory.*models/e2e/config\.json"):
        run_dir.load_model(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError,
                       match=r"no model in .*empty.*models/e2e/config\.json.*"
                             r"models/pretrain/config\.json.*<step>/"):
        run_dir.load_model(tmp_path / "empty")
    # A run killed before exporting: only training checkpoints, which the error points to.
    (tmp_path / "killed" / "checkpoints" / "e2e").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"training checkpoints of \['e2e'\]"):
        run_dir.load_model(tmp_path / "killed")
    # Checkpoint steps without a config anywhere the loader looks.
    (tmp_path / "noconfig" / "7").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"no config: looked for .*noconfig/config\.json"):
        run_dir.load_model(tmp_path / "noconfig")


def test_model_config_from_old_and_bare_configs():
    # A run config written before models recorded their input size: data's is used.
    old = json.loads(tiny_run_config().to_json())
    del old["model"]["image_size"], old["model"]["weighting"]
    old["data"]["image_size"] = 48
    cfg = run_dir.model_config_from(old)
    assert cfg.image_size == (48, 48) and cfg.weighting == "confidence"  # default filled in
    assert cfg.widths == (8, 8, 16) and cfg.confidence_hidden == (16, 8)  # lists -> tuples
    # A bare model config (ConfigDict or its JSON dict) gives the same config.
    bare = run_dir.model_config_from(tiny_run_config().model)
    assert bare.to_dict() == run_dir.model_config_from(tiny_run_config()).to_dict()
    assert bare.to_dict() == run_dir.model_config_from(json.loads(bare.to_json())).to_dict()


def test_model_config_from_drops_retired_keys_when_off_and_refuses_them_on():
    """A run recorded before options were retired holds them at their off values: it
    loads as today's model. One that trained with an option on names it and says why."""
    recorded = json.loads(tiny_run_config().to_json())
    recorded["model"].update(model_lib.RETIRED_KEYS)
    cfg = run_dir.model_config_from(recorded)
    assert cfg.to_dict() == run_dir.model_config_from(tiny_run_config()).to_dict()
    model_lib.build_model(cfg)
    for key, on in (("head_flow", True), ("pfa_flow", True), ("correlation", "cosine")):
        recorded["model"][key] = on
        with pytest.raises(ValueError, match=f"retired option.*{key}={on!r}.*Retired options"):
            run_dir.model_config_from(recorded)
        recorded["model"][key] = model_lib.RETIRED_KEYS[key]


@pytest.mark.parametrize("which", ["workdir", "export", "checkpoint"])
def test_load_checkpoint_reads_the_config_once(workdir, monkeypatch, which):
    """evaluation.trained.load_checkpoint locates the model and reads its config.json once,
    and keeps what it returned: the stored run config with normalised model keys."""
    from earnet_jax.evaluation import trained

    workdir, variables = workdir
    path = {"workdir": workdir, "export": run_dir.model_dir(workdir, "e2e"),
            "checkpoint": run_dir.checkpoint_dir(workdir, "e2e")}[which]
    reads, locates = [], []
    read_config, locate_model = checkpointing.read_config, run_dir.locate_model

    def counted_read(directory):
        reads.append(directory)
        return read_config(directory)

    def counted_locate(p):
        locates.append(p)
        return locate_model(p)

    monkeypatch.setattr(checkpointing, "read_config", counted_read)
    monkeypatch.setattr(run_dir, "locate_model", counted_locate)
    model = trained.load_checkpoint(path)
    assert len(reads) == 1 and len(locates) == 1, (reads, locates)
    expected = run_dir.config_file(run_dir.model_dir(workdir, "e2e") if which != "checkpoint"
                                   else workdir)
    assert reads[0] == expected.parent
    stored = json.loads(expected.read_text())
    assert list(model.run_config.data.image_size) == stored["data"]["image_size"]
    assert model.config.widths == tuple(stored["model"]["widths"]) == (8, 8, 16)
    assert model.run_config.model == model.config
    assert model.workdir == workdir and model.path == str(path)
    jax.tree.map(np.testing.assert_array_equal, model.variables, variables)
