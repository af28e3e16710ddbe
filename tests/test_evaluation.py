"""Evaluation protocol and setups on a tiny checkpoint and tiny synthetic scans."""

import importlib.util
import json
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from earnet_jax import checkpointing, geometry, run_dir, training
from earnet_jax import view_pairs as pairs
from earnet_jax.data import pipeline, sources, synthetic
from earnet_jax.evaluation import engine as evaluation
from earnet_jax.evaluation import setups as evaluators
from earnet_jax.evaluation import tables, trained
from earnet_jax.models import earnet as model_lib

REPO = pathlib.Path(__file__).resolve().parents[1]
IMAGE_SIZE = 32
SET_SIZE = 4


def _tiny_config(data_root):
    """configs/tiny_test.py on our data: only the end-to-end stage, 2 steps."""
    spec = importlib.util.spec_from_file_location("tiny_test", REPO / "configs" / "tiny_test.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config = module.get_config()
    config.stages = "e2e"
    config.e2e.num_steps = 2
    # Validation on the last 10 frames of the train scans, which training does not see.
    config.data.update(root=str(data_root), train_sets_per_scan=1, test_sets_per_scan=2,
                       train_frame_range=(0, 20))
    config.data.val_sources = dict(val=dict(dataset="synthetic", root=str(data_root),
                                            split="train", frame_range=(20, 30),
                                            sets_per_scan=1))
    config.data.val_reversed = True  # and in reversed image order
    config.final_eval_reversed = True
    return config


# XLA:CPU's cheapest backend optimisation, as the training tests' subprocesses use (and
# test_layer_sets.CHEAP_COMPILE): for the fixture's initialisation and training step only.
CHEAP_COMPILE = {"xla_backend_optimization_level": 0}


def _compiled_cheaply(jitted):
    """`jitted` (a `jax.jit` function, called with one signature), compiled with
    CHEAP_COMPILE at its first call; its shardings and donation are the jit's own."""
    compiled = []

    def call(*args):
        if not compiled:
            compiled.append(jitted.lower(*args).compile(CHEAP_COMPILE))
        return compiled[0](*args)

    return call


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A training workdir of a tiny model (configs/tiny_test.py, 2 end-to-end steps) on
    10 synthetic scans (the last 2 are the test split).

    Its random initialisation and its training step are compiled cheaply: compiling
    dominates the fixture (the threefry initialisers alone take ~15 s at XLA's default
    optimisation, ~1 s at the cheapest), and no test compares the trained values with
    another run. Every evaluation, the training's validation and test tables included,
    is compiled as in the tests that compare with them."""
    base = tmp_path_factory.mktemp("run")
    data = synthetic.generate_dataset(base / "data", num_scans=10, num_frames=30,
                                      size=(64, 48), num_workers=1)
    config = _tiny_config(data)
    assert tuple(np.broadcast_to(config.data.image_size, 2)) == (IMAGE_SIZE, IMAGE_SIZE)
    assert config.data.set_size == SET_SIZE
    init, make_step = model_lib.init_variables, training.make_train_step
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(model_lib, "init_variables",
                      lambda *args, **kwargs: init(*args, **kwargs,
                                                   compiler_options=CHEAP_COMPILE))
        patch.setattr(training, "make_train_step",
                      lambda *args, **kwargs: _compiled_cheaply(make_step(*args, **kwargs)))
        training.train_and_evaluate(config, base / "workdir")
    return base / "workdir"


@pytest.fixture(scope="module")
def model(checkpoint):
    """The checkpoint's `TrainedModel`; evaluators share its cached predictor."""
    return trained.load_checkpoint(checkpoint)


def _evaluator(model, setup, out=None, **evals):
    """The evaluator of `setup` on the checkpoint's config, `config.evals` overridden;
    writes into `out` (default: the checkpoint's eval folder)."""
    config = trained.eval_config(model.run_config, model.run_config.evals)
    config.evals.update(dict(num_seeds=2, classical_max_sets=1, corruption_levels=(0, 2)),
                        **evals)
    return evaluators.make(setup, config, out or model.workdir / "eval", model.workdir)


def _run(model, setup, **evals):
    return _evaluator(model, setup, **evals).run(model.config, model.variables)


def _check_written(directory, names=("results.json", "results.md")):
    for name in names:
        path = pathlib.Path(directory) / name
        assert path.is_file() and path.stat().st_size > 0, path
    return json.loads((pathlib.Path(directory) / "results.json").read_text())


def test_locate_model(checkpoint):
    location = run_dir.locate_model(checkpoint)
    assert (location.model_dir, location.workdir) == (checkpoint / "models" / "e2e", checkpoint)
    assert run_dir.locate_model(checkpoint / "models" / "e2e").workdir == checkpoint
    with pytest.raises(FileNotFoundError):
        run_dir.locate_model(checkpoint / "data")


def test_runtime_keys_are_set_for_a_trained_model(model):
    """`trained.with_runtime_keys` (evaluate.py's --model_runtime) sets keys that change no
    parameter on a copy of the model, and refuses any other model key by name."""
    moved = trained.with_runtime_keys(model, {"pair_fit_matches": 512, "layers": "flax"})
    assert (moved.config.pair_fit_matches, moved.config.layers) == (512, "flax")
    assert moved.run_config.model.pair_fit_matches == 512
    assert model.config.pair_fit_matches == 1024 and moved.variables is model.variables
    with pytest.raises(ValueError, match=r"\['num_bins'\] change the model's parameters"):
        trained.with_runtime_keys(model, {"num_bins": 12, "layers": "flax"})


def test_training_exports_the_validation_selected_model(checkpoint, model):
    history = json.loads(run_dir.selection_file(checkpoint, "e2e").read_text())["history"]
    assert [h[0] for h in history] == [0, 2]  # the start and the last step
    selected = min(history, key=lambda h: h[1])
    with checkpointing.ocp.CheckpointManager(run_dir.model_dir(checkpoint, "e2e")) as m:
        assert m.latest_step() == selected[0]
    # The exported model, evaluated afresh on the validation sets (in index order, and
    # reversed: data.val_reversed), scores what was recorded; the criterion is the mean.
    median = _evaluate_afresh(model, checkpoint, "val", "val", model.variables)["median"]
    assert median == pytest.approx(selected[2]["val"], rel=1e-5)
    reversed_median = _evaluate_afresh(model, checkpoint, "val", "val", model.variables,
                                       reverse=True)["median"]
    assert reversed_median == pytest.approx(selected[2]["val reversed"], rel=1e-5)
    assert selected[1] == pytest.approx((median + reversed_median) / 2, rel=1e-5)


def _evaluate_afresh(model, checkpoint, split, source, variables, reverse=False):
    """Summary of `variables` (the model's end-to-end row) on a prepared split, by the
    pipeline and the evaluation engine directly; `reverse`: each set's images, with their
    rotations, reversed here."""
    config = model.run_config
    index = sources.prepared_index(config, checkpoint, split, source)
    batches = pipeline.make_dataset(index, image_size=config.data.image_size, batch_size=4,
                                    seed=0, train=False)
    if reverse:
        batches = [{k: np.asarray(v)[:, ::-1] for k, v in b.items()} for b in batches]
    accumulators, _ = evaluation.evaluate_sets(
        trained.predictor_for(model.config), variables, batches,
        {"m": training.eval_methods(config.model)["model"]}, batch_size=4)
    return accumulators["m"].summary()


def test_training_tests_the_last_step_beside_the_selected_model(checkpoint, model):
    """... and, with final_eval_reversed, both again on the sets with their images
    reversed."""
    summary = json.loads(run_dir.summary_file(checkpoint).read_text())["synthetic"]
    models = ["end-to-end (EAR-Net)", training.LAST_STEP_ROWS["e2e"]]
    reversed_rows = [f"{row}{training.REVERSED_ROW_SUFFIX}" for row in models]
    assert list(summary) == ["identity", *models, *reversed_rows]
    _, last = run_dir.load_model(run_dir.checkpoint_dir(checkpoint, "e2e"))
    for reverse, rows in ((False, models), (True, reversed_rows)):
        for row, variables in zip(rows, (model.variables, last), strict=True):
            fresh = _evaluate_afresh(model, checkpoint, "test", "synthetic", variables,
                                     reverse=reverse)
            assert fresh["median"] == pytest.approx(summary[row]["median"], rel=1e-5), row


def test_basic_setup(model):
    results = _run(model, "basic")
    out = model.workdir / "eval"
    written = _check_written(out / "basic",
                             ("results.json", "results.md", "error_vs_confidence.png",
                              "set_matrices.png"))
    rows = written["rows"]
    assert list(rows) == [*evaluation.VARIANTS, evaluation.IDENTITY_NAME,
                          evaluation.CLASSICAL_NAME]
    identity = rows[evaluation.IDENTITY_NAME]
    assert identity["nt"] == identity["ns"] == written["num_sets"] and identity["mean"] > 0
    assert written["num_sets"] == results["num_sets"] > 0
    for name in evaluation.VARIANTS:
        r = rows[name]
        assert r["nt"] == written["num_sets"]
        assert 0 <= r["mean"] <= 180 and 0 <= r["acc10"] <= 1
        assert r["model_s"] > 0 and r["averaging_s"] > 0
        assert r["total_s"] == pytest.approx(r["model_s"] + r["averaging_s"])
    assert rows["w/o CAI"]["seeds"] == 2 and len(rows["w/o CAI"]["mean_per_seed"]) == 2
    # The l2 variant (uniform weights, no robust loss) is the w/o-confidence variant.
    assert rows["EAR-Net-l2"]["mean"] == pytest.approx(rows["w/o confidence"]["mean"], abs=1e-3)
    assert rows[evaluation.CLASSICAL_NAME]["nt"] == 1
    assert sum(written["confidence_bins"]["count"]) == written["num_sets"] * 6
    md = (out / "basic" / "results.md").read_text()
    assert "| EAR-Net |" in md and "NS/NT" in md and "Averaging (s)" in md


def test_lowoverlap_setup(model):
    results = _run(model, "lowoverlap", classical_max_sets=0, variants=("EAR-Net",))
    written = _check_written(model.workdir / "eval" / "lowoverlap")
    assert written["overlap_range"] == [0.1, 0.2]
    assert written["rows"]["EAR-Net"]["nt"] == results["num_sets"]


def test_corrupted_setup(model):
    _run(model, "corrupted")
    out = model.workdir / "eval"
    written = _check_written(out / "corrupted", ("results.json", "results.md", "curve.png"))
    assert written["levels"] == [0, 2]
    curves = written["curves"]
    assert set(curves) == {*evaluation.CORRUPTION_VARIANTS, evaluation.IDENTITY_NAME,
                           evaluation.CLASSICAL_NAME}
    # The identity is scored on the original images only: the same at every level.
    assert len({c["mean"] for c in curves[evaluation.IDENTITY_NAME]}) == 1
    nts = {c["nt"] for name in evaluation.CORRUPTION_VARIANTS for c in curves[name]}
    assert len(nts) == 1 and nts.pop() > 0  # the same sets at every level
    assert (out / "corrupted" / "k2" / "set_matrices.png").is_file()


def test_cross_setup(model, seven_scenes_root):
    _run(model, "cross", sevenscenes_root=str(seven_scenes_root), cross_sets_per_scan=2,
         cross_frame_step=10, variants=("EAR-Net", "w/o confidence"))
    out = model.workdir / "eval"
    written = _check_written(out / "cross")
    rows = written["datasets"]["7scenes"]["rows"]
    assert rows["EAR-Net"]["nt"] == rows[evaluation.IDENTITY_NAME]["nt"] == 2
    classical_row = rows[evaluation.CLASSICAL_NAME]
    assert classical_row["nt"] == 1 and classical_row["total_pairs"] == 6
    assert (out / "cross" / "7scenes" / "set_matrices.png").is_file()


class _FixedOutputs:
    """Stands in for the network: returns fixed relative rotations and confidences."""

    def apply(self, variables, images, train, use_averaging):
        del images, train, use_averaging
        return model_lib.ModelOutput(None, variables["rel"], variables["conf"], None, None)


def _fixed_output_tables(rel, conf, batch, variants):
    """The engine's tables of `variants` (T = 3) on one batch, the network replaced by
    relative rotations `[B, P, 3, 3]` and confidences `[B, P]`."""
    model_config = model_lib.default_model_config()
    model_config.num_iterations = 3
    methods = {v: evaluation.variant_method(v, model_config) for v in variants}
    tables, _ = evaluation.evaluate_sets(evaluation.Predictor(_FixedOutputs()),
                                         dict(rel=rel, conf=conf), [batch], methods)
    return tables


def _identity_summary(index, **kwargs):
    """The engine's identity row on the sets of an index dict (rotations, outlier)."""
    tables, _ = evaluation.evaluate_sets(evaluation.Predictor(None), None, [index],
                                         {"identity": evaluation.IDENTITY}, **kwargs)
    return tables["identity"].summary()


def test_disconnected_set_counts_as_failed():
    """A set whose confidences cut image 3 off fails (NS < NT) under confidence weighting."""
    gt = geometry.random_rotations(jax.random.PRNGKey(1), (2, SET_SIZE))
    i, j = pairs.pair_indices(SET_SIZE)
    rel = geometry.relative_rotations(gt, i, j)
    conf = jnp.full((2, len(i)), 0.9).at[1].set(jnp.where((i == 3) | (j == 3), 0.0, 0.9))
    batch = dict(images=np.zeros((2, SET_SIZE, 8, 8, 3), np.float32), rotations=np.asarray(gt))
    rows = _fixed_output_tables(rel, conf, batch, ("EAR-Net", "w/o confidence"))
    full, uniform = rows["EAR-Net"].summary(), rows["w/o confidence"].summary()
    assert (full["ns"], full["nt"]) == (1, 2)
    assert (uniform["ns"], uniform["nt"]) == (2, 2)
    assert full["mean"] < 1e-2  # exact relative rotations: the surviving set is exact


def test_appended_outliers_are_not_scored():
    """Exact rotations for the 7 originals, garbage for 2 appended outliers: zero error."""
    n = SET_SIZE + 2
    gt = geometry.random_rotations(jax.random.PRNGKey(2), (1, n))
    i, j = pairs.pair_indices(n)
    rel = geometry.relative_rotations(gt, i, j)
    conf = jnp.where(j >= SET_SIZE, 0.0, 0.9)[None]  # outliers hang on zero-weight edges
    other_world = geometry.random_rotations(jax.random.PRNGKey(3), (1, 2))
    batch = dict(images=np.zeros((1, n, 8, 8, 3), np.float32),
                 rotations=np.asarray(gt.at[:, SET_SIZE:].set(other_world)),
                 outlier=np.arange(n)[None] >= SET_SIZE)
    rows = _fixed_output_tables(rel, conf, batch, ("w/o confidence",))
    summary = rows["w/o confidence"].summary()
    assert summary["ns"] == 1 and summary["mean"] < 1e-2


def test_identity_row_matches_closed_forms():
    """Two cameras: the alignment puts I halfway, each error is half the relative angle.
    Five cameras: the aligned identity is scipy's (chordal) mean of the ground truth."""
    gt2 = Rotation.random(6, random_state=0).as_matrix().reshape(3, 2, 3, 3)
    half = np.degrees(Rotation.from_matrix(gt2[:, 0] @ np.swapaxes(gt2[:, 1], -1, -2))
                      .magnitude()) / 2
    summary = _identity_summary(dict(rotations=gt2))
    assert (summary["ns"], summary["nt"]) == (3, 3)
    assert summary["mean"] == pytest.approx(half.mean(), abs=1e-3)
    assert summary["median"] == pytest.approx(np.median(half), abs=1e-3)

    gt5 = Rotation.random(5, random_state=1)
    errors = np.degrees((gt5.mean().inv() * gt5).magnitude())
    np.testing.assert_allclose(evaluation.identity_errors_deg(gt5.as_matrix()), errors,
                               atol=1e-3)
    # Appended outliers are neither aligned nor scored; max_sets / num_images cut the sets.
    other = Rotation.random(2, random_state=2).as_matrix()
    index = dict(rotations=np.stack([np.concatenate([gt5.as_matrix(), other])] * 2),
                 outlier=np.stack([np.arange(7) >= 5] * 2))
    summary = _identity_summary(index, max_sets=1)
    assert summary["nt"] == 1 and summary["mean"] == pytest.approx(errors.mean(), abs=1e-3)
    summary = _identity_summary(index, num_images=3)
    assert summary["nt"] == 2
    expected = np.degrees((gt5[:3].mean().inv() * gt5[:3]).magnitude())
    assert summary["mean"] == pytest.approx(expected.mean(), abs=1e-3)


def test_markdown_table_formats_rows():
    row = dict(mean=4.031, median=2.06, acc10=0.9418, ns=1485, nt=1485, model_s=0.072,
               averaging_s=0.004, total_s=0.076)
    md = tables.markdown_table([("EAR-Net", row)])
    assert "| EAR-Net | 4.03 | 2.06 | 94.18 | 1485/1485 | 0.0720 | 0.0040 | 0.0760 |" in md
    md = tables.markdown_table([("identity", dict(row, auc5=0.1946, model_s=None))],
                               ("acc10", "auc5", "model_s"))
    assert "AUC@5 (%)" in md and "| identity | 94.18 | 19.46 | - |" in md


def _large_config(tmp_path, checkpoint, data_root, num_frames):
    path = tmp_path / f"large_{num_frames}.py"
    path.write_text(
        "import json\nimport ml_collections\n\n\ndef get_config():\n"
        f"    c = ml_collections.ConfigDict(json.loads(open({str(checkpoint / 'config.json')!r})"
        ".read()))\n"
        f"    c.data.root = {str(data_root)!r}\n"
        "    c.data.test_split = 'train'\n"
        f"    c.data.test_frame_range = (0, {num_frames})\n"
        "    return c\n")
    return path


def test_large_setup_memory_does_not_grow(checkpoint, tmp_path, subprocess_env):
    """The CLI's large setup on 40 and 160 frames of one scan: files, and peak memory."""
    data = synthetic.generate_dataset(tmp_path / "large", num_scans=1, num_frames=160,
                                      size=(64, 48), num_workers=1)
    # Both runs share a compilation cache of their own (the encoder and pair head compile
    # once, in the first) and XLA's cheapest backend optimisation (conftest's
    # `subprocess_env`): the two runs compared here are compiled alike.
    env = dict(subprocess_env, JAX_COMPILATION_CACHE_DIR=str(tmp_path / "jax_cache"))
    peaks = {}
    for frames in (40, 160):
        out = tmp_path / f"eval_{frames}"
        cmd = [sys.executable, str(REPO / "evaluate.py"), "--checkpoint", str(checkpoint),
               "--config", str(_large_config(tmp_path, checkpoint, data, frames)),
               "--setup", "large", "--out", str(out), "--config.evals.large_min_frames=30"]
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300,
                              env=env)
        assert proc.returncode == 0, proc.stderr[-3000:]
        written = _check_written(out / "large")
        (rows,) = written["scans"].values()
        row = rows["EAR-Net"]
        assert rows["identity"]["nt"] == 1 and rows["identity"]["num_cameras"] == frames
        assert row["num_cameras"] == frames and row["nt"] == 1
        assert row["num_edges"] >= frames - 1 and row["time_s"] > 0
        assert (out / "large" / "frustums_scene0000_00.png").is_file()
        assert "| scene0000_00 EAR-Net |" in proc.stdout
        assert "| scene0000_00 identity |" in proc.stdout
        peaks[frames] = row["peak_rss_mb"]
    # 4x the frames: the peak may move by noise, not by the frame count.
    assert peaks[160] < 1.25 * peaks[40] + 64, peaks


def test_several_checkpoints_in_one_table(model, checkpoint, tmp_path):
    """evaluate.py with two --checkpoint: one basic table, a row per checkpoint named by the
    averaging it was trained with, each equal to that checkpoint's own evaluation (a
    Geman-McClure model's row is the confidence model's EAR-Net-GM variant: the model's
    own CARA options); the --config.evals overrides reach the evaluator."""
    gm_config = model.config.copy_and_resolve_references()
    gm_config.update(weighting="uniform", robust="gm")
    gm_dir = tmp_path / "gm"
    run_dir.save_model(gm_dir, model.variables, gm_config)
    out = tmp_path / "eval"
    overrides = ["--config.evals.variants=('EAR-Net',)", "--config.evals.max_sets=2",
                 "--config.evals.classical_max_sets=0"]
    cmd = [sys.executable, str(REPO / "evaluate.py"), "--checkpoint", str(checkpoint),
           "--checkpoint", str(gm_dir), "--out", str(out), *overrides]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = _check_written(out / "basic")["rows"]
    assert list(rows) == ["EAR-Net", "EAR-Net-gm", evaluation.IDENTITY_NAME]
    assert "| EAR-Net-gm |" in proc.stdout
    assert rows[evaluation.IDENTITY_NAME]["nt"] == 2  # evals.max_sets
    keys = ("mean", "median", "acc10", "ns", "nt")
    for path, name in ((checkpoint, "EAR-Net"), (gm_dir, "EAR-Net-gm")):
        single = trained.load_checkpoint(path)
        assert single.name == name
        variants = ("EAR-Net", "EAR-Net-GM")
        result = _evaluator(model, "basic", tmp_path / name, variants=variants, max_sets=2,
                            classical_max_sets=0).run(single.config, single.variables)
        for key in keys:
            assert rows[name][key] == pytest.approx(result["rows"]["EAR-Net"][key], abs=1e-5)
        if name == "EAR-Net":
            for key in keys:
                assert rows["EAR-Net-gm"][key] == pytest.approx(
                    result["rows"]["EAR-Net-GM"][key], abs=1e-5)
    renamed = trained.name_models([model, model])
    assert [m.name for m in renamed] == [f"EAR-Net ({checkpoint})"] * 2
    cmd = [*cmd[:6], "--setup", "corrupted"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0 and "takes one --checkpoint" in proc.stderr


def test_unknown_evals_key_is_rejected_with_valid_keys(tmp_path):
    """Before any checkpoint is read, a misspelt --config.evals key exits naming the valid
    keys (from configs/default.py, the config evaluate.py uses by default)."""
    cmd = [sys.executable, str(REPO / "evaluate.py"), "--checkpoint", str(tmp_path / "none"),
           "--config.evals.max_set=3"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode != 0
    assert "unknown config key(s): evals.max_set" in proc.stderr
    assert "evals.max_sets" in proc.stderr and "evals.pairs_root" in proc.stderr
