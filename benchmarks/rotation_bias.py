"""Signed bias of a trained model's relative rotations, per Euler axis, on a run's sets.

    python benchmarks/rotation_bias.py --workdir runs/real [--stage pretrain] [--split val]

For every source of `--split` in the run's config, every pair (i < j, the order in
which the evaluation gives the images) of every set is predicted by the model
exported from `--stage`; the predicted and true relative rotations `R_ij` are turned
into (yaw, pitch, roll) (`geometry.matrix_to_euler`), and per axis the table gives the
mean signed error (predicted - true), the least-squares slope of predicted on true
(1 = unbiased in scale, 0 = the prediction ignores that axis), the median absolute
error, and the mean true angle of the split's pairs and of each train source's pairs.
A model that learned the train pairs' mean as a prior shows a signed error where the
split's mean differs from it. A second table gives each source's median absolute error
(the stage's training evaluation row: uniform averaging after pretraining, the
model's own CARA end to end) with the sets in index order and with their images
reversed, and the mean of all those medians (`data.val_reversed`'s criterion on the
validation split). `--model KEY=VALUE` (repeatable) runs the same variables with a
model setting changed, for the settings that change no variable's shape, e.g.
`--model decoding_window=3 --model symmetric_pairs=True` (pretraining's loss reads
the logits only, so it is the same for any decoding). Prints both tables and writes
JSON (`--json`).
"""

import argparse
import ast
import json
import pathlib
import sys

import jax
import numpy as np
from absl import flags

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from earnet_jax import checkpointing, geometry, run_dir, training  # noqa: E402
from earnet_jax.data import make_sets, sources  # noqa: E402
from earnet_jax.evaluation import engine  # noqa: E402
from earnet_jax.losses import relative_targets  # noqa: E402
from earnet_jax.models import earnet as model_lib  # noqa: E402

AXES = ("yaw", "pitch", "roll")


def euler_deg(rotations):
    """`[..., 3, 3]` -> (yaw, pitch, roll) `[M, 3]` in degrees."""
    angles = geometry.matrix_to_euler(np.asarray(rotations, np.float32))
    return np.degrees(np.asarray(angles, np.float64)).reshape(-1, 3)


def label_mean(index_file):
    """Mean true (yaw, pitch, roll) of all pairs of an index's sets, degrees `[3]`."""
    rotations = make_sets.load_index(index_file)["rotations"].astype(np.float32)
    return euler_deg(relative_targets(rotations)).mean(0)


def bias_rows(config, workdir, model, variables, split):
    """`[{source, axis, ...}]` for every source of `split`."""
    predict = jax.jit(lambda v, x: model.apply(v, x, train=False, use_averaging=False))
    train_means = {name: label_mean(run_dir.sets_file(workdir, "train", name))
                   for name, _ in sources.data_sources(config, workdir, "train")}
    rows = []
    for name, _ in sources.data_sources(config, workdir, split):
        predicted, true = [], []
        for batch in sources.eval_dataset(config, workdir, config.eval_batch_size, name, split):
            predicted.append(euler_deg(predict(variables, batch["images"]).relative_rotations))
            true.append(euler_deg(relative_targets(np.asarray(batch["rotations"]))))
        predicted, true = np.concatenate(predicted), np.concatenate(true)
        error = predicted - true
        for a, axis in enumerate(AXES):
            rows.append(dict(
                source=name, axis=axis, pairs=len(true), mean_error=float(error[:, a].mean()),
                slope=float(predicted[:, a] @ true[:, a] / (true[:, a] @ true[:, a])),
                median_abs_error=float(np.median(np.abs(error[:, a]))),
                mean_true=float(true[:, a].mean()),
                **{f"train_mean_{t}": float(m[a]) for t, m in train_means.items()}))
    return rows


def order_medians(config, workdir, model, variables, stage, split):
    """`{source: {"index": median, "reversed": median}}` of the stage's evaluation row."""
    kind = training.STAGE_EVAL_KIND[stage]
    method = {kind: training.eval_methods(run_dir.model_config_from(config))[kind]}
    predictor = engine.Predictor(model)
    medians = {}
    for name, _ in sources.data_sources(config, workdir, split):
        medians[name] = {}
        for order, reverse in (("index", False), ("reversed", True)):
            tables, _ = engine.evaluate_sets(
                predictor, variables,
                sources.eval_dataset(config, workdir, config.eval_batch_size, name, split,
                                     reverse), method, batch_size=config.eval_batch_size)
            medians[name][order] = float(tables[kind].summary()["median"])
    return medians


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, type=pathlib.Path)
    parser.add_argument("--stage", default="pretrain")
    parser.add_argument("--split", default="val", choices=("val", "test", "train"))
    parser.add_argument("--model", action="append", default=[], metavar="KEY=VALUE",
                        help="model setting to change (Python literal), e.g. "
                             "decoding_window=3")
    parser.add_argument("--json", type=pathlib.Path, default=None)
    args = parser.parse_args()
    flags.FLAGS(sys.argv[:1], known_only=True)  # Grain reads absl flags
    config = checkpointing.read_config(args.workdir)
    model_config = run_dir.model_config_from(config)
    for setting in args.model:
        key, value = setting.split("=", 1)
        if key not in model_config:
            raise SystemExit(f"--model {setting}: no model setting {key!r}")
        model_config[key] = ast.literal_eval(value)
    model = model_lib.build_model(model_config)
    variables = checkpointing.load_variables(run_dir.model_dir(args.workdir, args.stage))
    rows = bias_rows(config, args.workdir, model, variables, args.split)
    train_keys = [k for k in rows[0] if k.startswith("train_mean_")]
    header = ["source", "axis", "pairs", "mean_error", "slope", "median_abs_error",
              "mean_true", *train_keys]
    changed = ", ".join(args.model) or "the run's model settings"
    print(f"{args.workdir} ({args.stage}, {args.split} split, {changed}), degrees")
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for row in rows:
        print("| " + " | ".join(f"{row[k]:.2f}" if isinstance(row[k], float) else str(row[k])
                                for k in header) + " |")
    medians = order_medians(config, args.workdir, model, variables, args.stage, args.split)
    print(f"\nmedian error ({training.STAGE_EVAL_KIND[args.stage]} row), degrees")
    print("| source | index order | reversed |\n|---|---|---|")
    for name, m in medians.items():
        print(f"| {name} | {m['index']:.2f} | {m['reversed']:.2f} |")
    mean = np.mean([v for m in medians.values() for v in m.values()])
    print(f"mean of the medians (both orders): {mean:.3f}")
    if args.json:
        args.json.write_text(json.dumps(dict(
            model_settings=args.model, bias=rows, order_medians=medians,
            mean_of_medians=float(mean)), indent=1))


if __name__ == "__main__":
    main()
