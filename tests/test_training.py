"""Training loop: sharding, resume after SIGKILL / SIGTERM, overfitting, non-finite skips,
config errors.

All runs use configs/tiny_test.py on one tiny synthetic dataset (rendered once).
Each check runs in its own process (functions of this file, run through
`__main__`): the 8-device test needs that, and all of them then share a
persistent compilation cache and cheap XLA flags without touching the rest
of the test session.
"""

import inspect
import json
import os
import pathlib
import runpy
import shutil
import signal
import subprocess
import sys

import flax
import grain
import jax
import ml_collections
import numpy as np
import pytest
from absl import flags
from jax.sharding import Mesh

from earnet_jax import checkpointing, geometry, run_dir, sharding, training
from earnet_jax.averaging import dense as averaging
from earnet_jax.data import pipeline, sources
from earnet_jax.evaluation import engine as evaluation
from earnet_jax.models import earnet as model_lib

REPO = pathlib.Path(__file__).resolve().parents[1]
TINY = REPO / "configs" / "tiny_test.py"


def tiny_config(root, **overrides):
    config = runpy.run_path(str(TINY))["get_config"]()
    config.data.root = str(root)
    config.update(overrides)
    return config


def run_python(args, env, check=True):
    result = subprocess.run([sys.executable, *map(str, args)], cwd=REPO, env=env,
                            capture_output=True, text=True, timeout=300)
    if check and result.returncode != 0:
        raise AssertionError(f"{args} exited {result.returncode}:\n{result.stderr[-4000:]}")
    return result


def run_here(function, *args, env):
    """Runs `function(*args)` in a fresh Python process: its file run as a script, whose
    `__main__` block calls the function it names (as this file's does)."""
    return run_python([inspect.getfile(function), function.__name__, *args], env)


def test_unknown_config_key_is_rejected_with_valid_keys(tmp_path, subprocess_env):
    result = run_python(["train.py", "--config", TINY, "--config.data.imag_size=64",
                         "--workdir", tmp_path / "w"], subprocess_env, check=False)
    assert result.returncode != 0
    assert "unknown config key(s): data.imag_size" in result.stderr
    assert "data.image_size" in result.stderr and "e2e.learning_rate" in result.stderr
    assert not (tmp_path / "w").exists()


def sharded_step_check():
    """One pretraining step on 1 and on 8 devices from the same state and batch."""
    assert jax.device_count() == 8, jax.devices()
    config = tiny_config("")
    model = model_lib.build_model(config.model)
    size = config.data.image_size
    variables = model_lib.init_variables(model, jax.random.PRNGKey(0), 2, size)
    rng = np.random.default_rng(0)
    batch = dict(images=rng.uniform(0, 255, size=(8, 2, *size, 3)).astype(np.float32),
                 rotations=np.asarray(geometry.random_rotations(jax.random.PRNGKey(1), (8, 2))))
    tx = training.make_optimizer(config.pretrain, config.pretrain.num_steps)
    results = []
    for devices in (jax.devices()[:1], jax.devices()):
        mesh = Mesh(np.asarray(devices), (sharding.DATA_AXIS,))
        state = sharding.replicate(training.init_state(jax.device_get(variables), tx, 0), mesh)
        step = training.make_train_step(model, tx, training.PRETRAIN, mesh)
        state, _ = step(state, jax.device_put(batch, sharding.batch_sharding(mesh)))
        assert len(state.params["encoder"]["conv1"]["kernel"].devices()) == len(devices)
        results.append(jax.device_get((state.params, state.batch_stats)))
    moved = _max_abs_diff(results[0][0], variables["params"])
    assert moved > 1e-4, moved  # the step did update the parameters
    diff = _max_abs_diff(*results)
    assert diff < 1e-5, diff


def _max_abs_diff(a, b):
    return max(jax.tree.leaves(jax.tree.map(lambda x, y: float(np.max(np.abs(x - y))), a, b)))


def test_sharded_step_on_8_devices_matches_1_device(subprocess_env):
    run_here(sharded_step_check, env=dict(subprocess_env, JAX_NUM_CPU_DEVICES="8"))


def interrupted_run(signal_name, at_step, *argv):
    """train.py, sent `signal_name` by itself at its e2e checkpoint of `at_step`: SIGKILL
    once the checkpoint is on disk, SIGTERM while it is still being written."""
    save = checkpointing.save_train_state

    def save_then_signal(manager, step, *args, **kwargs):
        saved = save(manager, step, *args, **kwargs)
        if saved and step == int(at_step) and training.E2E in str(manager.directory):
            if signal_name == "SIGKILL":
                manager.wait_until_finished()
            os.kill(os.getpid(), getattr(signal, signal_name))
        return saved

    checkpointing.save_train_state = save_then_signal
    sys.argv = ["train.py", *argv]
    runpy.run_path(str(REPO / "train.py"), run_name="__main__")


def test_resume_after_kill_and_sigterm_matches_uninterrupted_run(tmp_path, tiny_dataset_root,
                                                                  subprocess_env):
    # The moving average is part of the state a resumed run must restore.
    args = ["--config", TINY, f"--config.data.root={tiny_dataset_root}",
            "--config.final_eval=False", "--config.e2e.ema_decay=0.9", "--workdir",
            tmp_path / "b"]
    run_python(["train.py", *args[:-1], tmp_path / "a"], subprocess_env)
    # b starts where a finished pretraining (saves tracing it again): the signals hit e2e.
    for sub in ("data", "models/pretrain"):
        shutil.copytree(tmp_path / "a" / sub, tmp_path / "b" / sub)
    killed = run_python([__file__, "interrupted_run", "SIGKILL", 2, *args], subprocess_env,
                        check=False)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    assert not checkpointing.is_exported(tmp_path / "b" / "models" / "e2e")
    # Resumes at 2; SIGTERM while step 4 is being saved: a clean exit after the save.
    stopped = run_python([__file__, "interrupted_run", "SIGTERM", 4, *args], subprocess_env,
                         check=False)
    assert stopped.returncode == 128 + signal.SIGTERM, stopped.stderr[-3000:]
    assert "[pretrain] already trained" in stopped.stderr
    assert "[e2e] resumed" in stopped.stderr and "at step 2" in stopped.stderr
    assert "checkpoint saved at step 4" in stopped.stderr
    ckpt_dir = tmp_path / "b" / "checkpoints" / "e2e"
    _restore_state(ckpt_dir, 4)  # the checkpoint written during the signal is complete
    # Truncate the newest checkpoint's files: resume falls back to step 2 and says so.
    for path in (ckpt_dir / "4").rglob("*"):
        if path.is_file() and path.stat().st_size > 64:
            path.write_bytes(path.read_bytes()[:path.stat().st_size // 2])
    resumed = run_python(["train.py", *args], subprocess_env)
    assert "checkpoint at step 4" in resumed.stderr and "cannot be restored" in resumed.stderr
    assert "resuming from step 2, the newest complete checkpoint" in resumed.stderr
    assert "[e2e] resumed" in resumed.stderr and "at step 2" in resumed.stderr
    final_a = checkpointing.load_variables(tmp_path / "a" / "models" / "e2e")
    final_b = checkpointing.load_variables(tmp_path / "b" / "models" / "e2e")
    jax.tree.map(np.testing.assert_array_equal, final_a, final_b)


def test_resume_with_changed_model_config_names_the_keys(tmp_path, subprocess_env):
    config = tiny_config(tmp_path / "data")
    training.record_model_settings(config)
    checkpointing.write_config(tmp_path / "w", config)
    result = run_python(["train.py", "--config", TINY, "--config.model.pfa_width=24",
                         "--config.data.image_size=(48, 48)", "--workdir", tmp_path / "w"],
                        subprocess_env, check=False)
    assert result.returncode != 0
    assert "another model config" in result.stderr
    assert "model.pfa_width: 16 -> 24" in result.stderr
    assert "model.image_size: [32, 32] -> [48, 48]" in result.stderr


def test_resume_reads_a_model_key_the_run_predates_as_its_default(tmp_path):
    """A run written before `model.correlation_layout` existed resumes with the default
    layout, and refuses the other one."""
    config = tiny_config(tmp_path / "data")
    training.record_model_settings(config)
    checkpointing.write_config(tmp_path / "w", config)
    path = run_dir.config_file(tmp_path / "w")
    saved = json.loads(path.read_text())
    del saved["model"]["correlation_layout"]
    path.write_text(json.dumps(saved))
    training.check_resumable(tmp_path / "w", config)
    config.model.correlation_layout = "displacements"
    with pytest.raises(ValueError, match="model.correlation_layout: 'positions' -> "
                                         "'displacements'"):
        training.check_resumable(tmp_path / "w", config)


def overfit_check(root, workdir):
    """The tiny model, trained end to end on one batch of 4 sets, fits them to < 2 deg."""
    config = tiny_config(root)
    sources.prepare_data(config, workdir)
    index = sources.prepared_index(config, workdir, "train")
    batch = next(iter(pipeline.make_dataset(index, image_size=config.data.image_size,
                                            batch_size=4, seed=0, train=False)))
    assert batch["images"].shape[:2] == (4, config.data.set_size)
    mesh = sharding.make_mesh()
    model = model_lib.build_model(config.model)
    variables = model_lib.init_variables(model, jax.random.PRNGKey(0), config.data.set_size,
                                         config.data.image_size)
    tx = training.make_optimizer(config.e2e, config.e2e.num_steps)
    state = sharding.replicate(training.init_state(variables, tx, 0), mesh)
    step = training.make_train_step(model, tx, training.E2E, mesh)
    host_batch = {k: batch[k] for k in ("images", "rotations")}
    batch = sharding.global_batch(host_batch, mesh)
    for _ in range(120):
        state, _ = step(state, batch)
    # Scored by the evaluation engine with the model's own averaging, as training does.
    tables, _ = evaluation.evaluate_sets(
        evaluation.Predictor(model, mesh), {"params": state.params,
                                            "batch_stats": state.batch_stats},
        [host_batch], {"model": training.eval_methods(config.model)["model"]}, batch_size=4)
    summary = tables["model"].summary()
    assert summary["ns"] == summary["nt"] == 4
    assert summary["mean"] < 2.0, summary


def test_tiny_model_overfits_four_sets(tmp_path, tiny_dataset_root, subprocess_env):
    run_here(overfit_check, tiny_dataset_root, tmp_path, env=subprocess_env)


class _ListSource(grain.sources.RandomAccessDataSource):
    def __init__(self, items):
        self._items = items

    def __len__(self):
        return len(self._items)

    def __getitem__(self, i):
        return self._items[i]


def _restore_state(directory, step):
    with checkpointing.train_manager(directory, 1) as manager:
        return manager.restore(step, args=checkpointing.ocp.args.Composite(
            state=checkpointing.ocp.args.StandardRestore()))["state"]


def nonfinite_check(root, workdir):
    """Pair batches good, NaN, good, NaN, NaN: three skips counted, abort on the second in
    a row (max_consecutive_nonfinite=2), parameters untouched by the skipped steps."""
    workdir = pathlib.Path(workdir)
    # Metrics reach the host at log lines: logging every step makes the abort immediate.
    config = tiny_config(root, max_consecutive_nonfinite=2, checkpoint_every_steps=1,
                         log_every_steps=1)
    config.pretrain.ema_decay = 0.5  # checkpointed with the state; skipped steps keep it
    mesh = sharding.make_mesh()
    model = model_lib.build_model(config.model)
    size = config.data.image_size
    variables = model_lib.init_variables(model, jax.random.PRNGKey(0), 2, size)
    rng = np.random.default_rng(0)
    good = dict(images=rng.uniform(0, 255, size=(2, *size, 3)).astype(np.float32),
                rotations=np.asarray(geometry.random_rotations(jax.random.PRNGKey(1), (2,))))
    bad = dict(good, images=np.where(rng.random(good["images"].shape) < 0.01, np.nan,
                                     good["images"]).astype(np.float32))
    batches = grain.MapDataset.source(_ListSource([good, bad, good, bad, bad, good])).batch(
        1).to_iter_dataset()
    sources.train_dataset = lambda *args, **kwargs: batches
    writer = training.MetricWriter(workdir)
    with pytest.raises(FloatingPointError, match="non-finite for 2 consecutive steps"):
        training.train_stage(config, workdir, training.PRETRAIN, model, variables, mesh,
                             writer, eval_fn=None)
    writer.close()
    ckpt_dir = workdir / "checkpoints" / training.PRETRAIN
    last, before = _restore_state(ckpt_dir, 5), _restore_state(ckpt_dir, 4)
    assert int(last["nonfinite_total"]) == 3 and int(last["nonfinite_run"]) == 2
    assert int(before["nonfinite_total"]) == 2 and int(before["nonfinite_run"]) == 1
    jax.tree.map(np.testing.assert_array_equal, last["params"], before["params"])
    jax.tree.map(np.testing.assert_array_equal, last["ema"], before["ema"])
    assert _max_abs_diff(last["ema"]["params"], last["params"]) > 0
    assert _max_abs_diff(last["params"], variables["params"]) > 0  # good steps did update
    assert (workdir / "metrics.jsonl").read_text().count('"nonfinite": 1') == 3


def test_nonfinite_batches_are_skipped_counted_and_abort(tmp_path, tiny_dataset_root,
                                                         subprocess_env):
    run_here(nonfinite_check, tiny_dataset_root, tmp_path, env=subprocess_env)


def e2e_weighting_check(root):
    """The check of `test_e2e_weighting_trains_the_ablation_it_names`."""
    config = tiny_config(root)
    config.e2e.weighting = "gm"
    training.record_model_settings(config)
    assert (config.model.weighting, config.model.robust) == ("uniform", "gm")
    model = model_lib.build_model(config.model)
    size, n = config.data.image_size, config.data.set_size
    variables = model_lib.init_variables(model, jax.random.PRNGKey(0), n, size)
    images = np.random.default_rng(0).integers(0, 256, (4, n, *size, 3), np.uint8)
    out = model.apply(variables, images, train=False)
    kwargs = dict(num_iterations=config.model.num_iterations, weighting="uniform")
    gm = averaging.cara(out.relative_rotations, out.confidences, robust="gm", **kwargs)
    plain = averaging.cara(out.relative_rotations, out.confidences, **kwargs)
    np.testing.assert_allclose(out.rotations, gm.rotations, atol=1e-6)
    assert np.max(np.abs(np.asarray(gm.rotations) - np.asarray(plain.rotations))) > 1e-4
    mesh = sharding.make_mesh()
    tx = training.make_optimizer(config.e2e, 1)
    state = sharding.replicate(training.init_state(variables, tx, 0), mesh)
    rotations = np.asarray(geometry.random_rotations(jax.random.PRNGKey(1), (4, n)))
    batch = sharding.global_batch(dict(images=images, rotations=rotations), mesh)
    _, step_metrics = training.make_train_step(model, tx, training.E2E, mesh)(state, batch)
    assert bool(step_metrics["finite"]) and float(step_metrics["grad_norm"]) > 0
    config.e2e.weighting = "huber"
    with pytest.raises(ValueError, match="e2e.weighting must be one of"):
        training.record_model_settings(config)


def test_e2e_weighting_trains_the_ablation_it_names(tiny_dataset_root, subprocess_env):
    """`e2e.weighting=gm` makes the model average with uniform weights and Geman-McClure
    IRLS (the paper's EAR-Net-GM): its output equals `averaging.cara` run that way, differs
    from plain uniform averaging, and trains with finite gradients; unknown names fail."""
    # In its own process, as the checks above: compiling the model and its training step
    # dominates, and the subprocesses' cheap XLA flags make that several times faster.
    run_here(e2e_weighting_check, tiny_dataset_root, env=subprocess_env)


if __name__ == "__main__":
    flags.FLAGS(sys.argv[:1], known_only=True)  # Grain reads absl flags
    globals()[sys.argv[1]](*sys.argv[2:])


class _PairLogits(flax.linen.Module):
    """A pair model small enough to compile in a second: BatchNorm over the images'
    channel means, then a Dense layer to Euler-bin logits (what pretraining needs)."""

    num_bins: int = 12

    @flax.linen.compact
    def __call__(self, images, train, use_averaging=True):
        x = flax.linen.BatchNorm(use_running_average=not train)(images.mean(axis=(2, 3)))
        logits = flax.linen.Dense(3 * self.num_bins)(x.reshape(x.shape[0], -1))
        return model_lib.ModelOutput(logits.reshape(-1, 1, 3, self.num_bins), None, None,
                                     None, None)


def test_moving_average_follows_its_recursion_and_skips_nonfinite_steps():
    """With ema_decay, each finite step moves the state's average of params and batch
    statistics to `d * average + (1 - d) * new variables`, d = min(decay, (1 + k) /
    (10 + k)) after k steps (recomputed here in float64 from the fetched variables), a
    NaN batch leaves it unchanged, and `state_model` (what stages evaluate and export) is
    the average."""
    decay = 0.3  # reached at k = 2: the schedule's two regimes within 5 steps
    model = _PairLogits()
    rng = np.random.default_rng(0)
    images = rng.uniform(0, 255, size=(4, 2, 8, 8, 3)).astype(np.float32)
    variables = jax.device_get(model.init(jax.random.PRNGKey(0), images, train=False))
    mesh = sharding.make_mesh()
    stage = ml_collections.ConfigDict(dict(
        learning_rate=1e-2, schedule="constant", encoder_lr_scale=1.0, grad_clip_norm=0.0))
    tx = training.make_optimizer(stage, 5)
    state = sharding.replicate(training.init_state(variables, tx, 0, decay), mesh)
    step = training.make_train_step(model, tx, training.PRETRAIN, mesh, decay)
    rotations = np.asarray(geometry.random_rotations(jax.random.PRNGKey(1), (4, 2)))
    expected = jax.tree.map(np.float64, variables)
    for k in range(5):
        batch = dict(images=images if k != 3 else np.full_like(images, np.nan),
                     rotations=rotations)
        state, metrics = step(state, sharding.global_batch(batch, mesh))
        assert bool(metrics["finite"]) == (k != 3)
        if k != 3:
            d = min(decay, (1 + k) / (10 + k))
            current = jax.device_get({"params": state.params, "batch_stats": state.batch_stats})
            expected = jax.tree.map(lambda e, v, d=d: d * e + (1 - d) * v, expected, current)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7),
                     jax.device_get(state.ema), expected)
    averaged = jax.device_get(training.state_model(state))
    jax.tree.map(np.testing.assert_array_equal, averaged, jax.device_get(state.ema))
    for kind in ("params", "batch_stats"):
        assert _max_abs_diff(averaged[kind], jax.device_get(getattr(state, kind))) > 1e-3
    plain = training.init_state(variables, tx, 0)
    assert plain.ema == {} and training.state_model(plain)["params"] is plain.params


def test_cosine_schedule_needs_steps_after_warmup():
    """A warmup as long as the stage stops with a message naming both, before optax's own
    error about decay_steps."""
    stage = ml_collections.ConfigDict(dict(
        learning_rate=1e-3, schedule="cosine", warmup_steps=50, final_lr_fraction=0.05,
        encoder_lr_scale=1.0, grad_clip_norm=0.0))
    with pytest.raises(ValueError, match=r"warmup_steps \(50\).*num_steps \(50\)"):
        training.make_optimizer(stage, 50)
    training.make_optimizer(stage, 51)  # one decay step after the warmup: builds
