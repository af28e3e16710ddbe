"""How to average the pairs that `model.pair_fit` refits: the confidences and the robust loss
of the model's CARA, scored on validation sets, so that the choice is made off the test
splits and across seeds.

    python benchmarks/fit_weighting.py --workdir runs/real0 --workdir runs/real1 \
        --workdir runs/real2 [--stage pretrain --stage e2e] [--split val] [--json out.json]

For every exported stage model of every run (trained with `model.pair_fit` or not: the fit
has no parameters) and every source of the split, the set-level median and mean of the
per-camera errors (degrees, after gauge alignment, as the test tables score them) of:

  head            the head's rotations without the fit, uniform weights, no robust loss
  fit uniform     the fitted rotations, uniform weights, no robust loss (training's
                  "pretrained + uniform" row of a model with the fit)
  fit head        the fitted rotations with the head's confidences (`pair_fit_confidence`
                  "head", the fit of session 37)
  fit inliers     ... with the fit's inlier shares (`pair_fit_confidence="inliers"`)

each once without a robust loss and once with `--robust` (default gm; its alpha is the
model's `robust_alpha_deg`, robust start on). Rows per run and stage, then each column's
mean and spread (min-max) over the runs. Writes JSON (`--json`).
"""

import argparse
import json
import pathlib
import sys

import numpy as np
from absl import flags

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from earnet_jax import run_dir  # noqa: E402
from earnet_jax import sharding as sharding_lib  # noqa: E402
from earnet_jax.averaging.options import CaraOptions, fitted_pairs_robust  # noqa: E402
from earnet_jax.data import sources  # noqa: E402
from earnet_jax.evaluation import engine as evaluation  # noqa: E402
from earnet_jax.models import earnet as model_lib  # noqa: E402

# column -> (pair_fit, pair_fit_confidence, weighting)
PREDICTIONS = {"head": (None, "head", "uniform"),
               "fit uniform": ("epipolar", "head", "uniform"),
               "fit head": ("epipolar", "head", "confidence"),
               "fit inliers": ("epipolar", "inliers", "confidence")}


def stage_medians(workdir, stage, split, robust, batch_size):
    """`{source: {column: (median, mean)}}` of one run's exported `stage` model."""
    loaded = run_dir.load_model_and_config(run_dir.model_dir(workdir, stage))
    mesh = sharding_lib.make_mesh()
    variables = sharding_lib.replicate(loaded.variables, mesh)
    names = [name for name, _ in sources.data_sources(loaded.run_config, workdir, split)]
    out = {name: {} for name in names}
    # One network pass per (pair_fit, pair_fit_confidence); the rows differ in CARA only.
    passes = dict.fromkeys((fit, conf) for fit, conf, _ in PREDICTIONS.values())
    for fit, confidence in passes:
        model_config = loaded.model_config.copy_and_resolve_references()
        model_config.update(pair_fit=fit, pair_fit_confidence=confidence, pair_fit_robust=None)
        predictor = evaluation.Predictor(model_lib.build_model(model_config, mesh.devices.flat),
                                         mesh)
        methods = {}
        for column, (f, c, weighting) in PREDICTIONS.items():
            if (f, c) != (fit, confidence):
                continue
            for loss in (None, robust):
                if column == "head" and loss is not None:
                    continue
                methods[f"{column}{' ' + loss if loss else ''}"] = evaluation.Method(
                    CaraOptions.from_model_config(model_config, weighting=weighting,
                                                  **(fitted_pairs_robust(loss)
                                                     or dict(robust=None))))
        for name in names:
            tables, _ = evaluation.evaluate_sets(
                predictor, variables,
                sources.eval_dataset(loaded.run_config, workdir, batch_size, name, split),
                methods, batch_size=batch_size)
            for column, table in tables.items():
                s = table.summary()
                out[name][column] = (s["median"], s["mean"])
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, type=pathlib.Path, action="append")
    parser.add_argument("--stage", action="append", default=None)
    parser.add_argument("--split", default="val")
    parser.add_argument("--robust", default="gm")
    parser.add_argument("--batch_size", type=int, default=8)
    parser.add_argument("--json", type=pathlib.Path, default=None)
    args = parser.parse_args()
    flags.FLAGS(sys.argv[:1], known_only=True)  # Grain reads absl flags
    stages = args.stage or ["pretrain", "e2e"]
    results = {f"{w} {s}": stage_medians(w, s, args.split, args.robust, args.batch_size)
               for w in args.workdir for s in stages}
    print(f"{args.split} sets: median (mean) of per-camera errors, degrees")
    for name in next(iter(results.values())):
        columns = list(next(iter(results.values()))[name])
        print(f"\n{name}\n| run | " + " | ".join(columns) + " |\n|---|" + "---:|" * len(columns))
        for run, tables in results.items():
            print(f"| {run} | " + " | ".join(
                f"{tables[name][c][0]:.2f} ({tables[name][c][1]:.2f})" for c in columns) + " |")
        for stage in stages:
            medians = np.array([[results[f"{w} {stage}"][name][c][0] for c in columns]
                                for w in args.workdir])
            print(f"| {stage}: mean [min, max] of medians | " + " | ".join(
                f"{m:.2f} [{lo:.2f}, {hi:.2f}]" for m, lo, hi in zip(
                    medians.mean(0), medians.min(0), medians.max(0), strict=True)) + " |")
    if args.json:
        args.json.write_text(json.dumps(dict(split=args.split, robust=args.robust,
                                             results=results), indent=1))


if __name__ == "__main__":
    main()
