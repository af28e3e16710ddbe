"""Model selection on validation data (`earnet_jax.model_selection`, `training.train_stage`
with `validate`): which step is exported, what is recorded, and that a resumed stage
keeps its best."""

import math
import pathlib
import sys

import grain
import jax
import numpy as np
import pytest
from absl import flags

from earnet_jax import checkpointing, geometry, model_selection, run_dir, sharding, training
from earnet_jax.data import sources
from earnet_jax.models import earnet as model_lib
from tests.test_training import _ListSource, run_here, tiny_config


def _summary(median):
    return dict(mean=median, median=median, acc10=0.0, ns=1, nt=1)


def test_criterion_is_the_mean_of_the_source_medians_and_nan_is_worst():
    assert model_selection.criterion({"a": _summary(2.0), "b": _summary(5.0)}) == 3.5
    assert model_selection.criterion({"a": _summary(2.0), "b": _summary(math.nan)}) == math.inf
    assert model_selection.criterion({}) == math.inf


def test_selection_keeps_the_first_lowest_and_reads_back(tmp_path):
    config = tiny_config("")
    selection = model_selection.Selection(tmp_path, "pretrain")
    assert selection.best is None
    for step, median in [(0, 9.0), (2, 4.0), (4, 4.0), (6, 7.0)]:
        variables = {"params": {"w": np.full(3, float(step))}, "batch_stats": {}}
        selection.record(step, {"v": _summary(median)}, variables, config)
    assert selection.best == (2, 4.0)  # the tie at step 4 keeps the earlier step
    again = model_selection.Selection(tmp_path, "pretrain")
    assert again.history == selection.history and again.evaluated(4) and not again.evaluated(3)
    np.testing.assert_array_equal(again.best_variables()["params"]["w"], np.full(3, 2.0))
    report = again.report()
    assert (report["selected_step"], report["last_step"], report["last_value"]) == (2, 6, 7.0)
    # One saved best model, not one per improvement.
    assert [p.name for p in run_dir.best_model_dir(tmp_path, "pretrain").iterdir()
            if p.name.isdigit()] == ["2"]


def _distance(a, b):
    return math.sqrt(sum(float(np.sum((x - y) ** 2)) for x, y in
                         zip(jax.tree.leaves(a["params"]), jax.tree.leaves(b["params"]),
                             strict=True)))


def selection_check(root):
    """Pretraining validated by a scripted criterion, the parameters' distance from the
    start (the start itself excluded): a middle step, 2, is best. The stage exports the
    variables validation saw at step 2; a stage stopped after 3 batches and resumed ends
    with the same history and export."""
    results = [_validated_stage(pathlib.Path(root) / name, crash_after)
               for name, crash_after in (("a", 0), ("b", 3))]
    assert results[0][0] == results[1][0]
    jax.tree.map(np.testing.assert_array_equal, results[0][1], results[1][1])


def _validated_stage(workdir, crash_after):
    """`selection_check` in `workdir`: `(history, exported variables)`."""
    workdir.mkdir(parents=True)
    config = tiny_config("", eval_every_steps=2, checkpoint_every_steps=2)
    mesh = sharding.make_mesh()
    model = model_lib.build_model(config.model)
    size = config.data.image_size
    variables = model_lib.init_variables(model, jax.random.PRNGKey(0), 2, size)
    rng = np.random.default_rng(0)
    items = [dict(images=rng.uniform(0, 255, size=(2, *size, 3)).astype(np.float32),
                  rotations=np.asarray(geometry.random_rotations(jax.random.PRNGKey(k), (2,))))
             for k in range(config.pretrain.num_steps)]
    seen = []

    def validate(host_variables):
        seen.append(host_variables)
        distance = _distance(host_variables, variables)
        return {"v": _summary(distance if distance > 0 else math.nan)}

    def run(limit):
        source = _ListSource(items[:limit] if limit else items)
        sources.train_dataset = lambda *a, **k: grain.MapDataset.source(source).batch(
            1).to_iter_dataset()
        writer = training.MetricWriter(workdir)
        try:
            return training.train_stage(config, workdir, training.PRETRAIN, model, variables,
                                        mesh, writer, None, validate)
        finally:
            writer.close()

    if crash_after:
        with pytest.raises(StopIteration):
            run(crash_after)
    exported = run(0)
    history = model_selection.Selection(workdir, training.PRETRAIN).history
    assert [h[0] for h in history] == [0, 2, 4, 6], history
    assert history[0][1] == math.inf
    values = [h[1] for h in history[1:]]
    assert values == sorted(values) and values[0] > 0, values  # the distance grows
    assert model_selection.Selection(workdir, training.PRETRAIN).best[0] == 2
    step_2 = next(v for v in seen if _distance(v, variables) == values[0])
    assert _distance(exported, step_2) == 0.0
    on_disk = checkpointing.load_variables(run_dir.model_dir(workdir, training.PRETRAIN))
    jax.tree.map(np.testing.assert_array_equal, on_disk, step_2)
    return history, on_disk


def test_stage_exports_its_best_validated_step_and_resume_keeps_it(tmp_path, subprocess_env):
    run_here(selection_check, tmp_path, env=subprocess_env)


if __name__ == "__main__":
    flags.FLAGS(sys.argv[:1], known_only=True)  # Grain reads absl flags
    globals()[sys.argv[1]](*sys.argv[2:])
