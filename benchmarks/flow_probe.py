"""Linear probe of a trained encoder: how well do soft-match flow statistics of its
features predict the relative rotations of new frames, next to the trained head?

    python benchmarks/flow_probe.py --workdir runs/real [--stage pretrain] [--batches 8]

For the first `--batches` evaluation batches of every train and validation source of
the run, each pair's correlation volume (`model.correlation_volume` of the exported
encoder's features) gives `model.match_flow`'s five channels at several softmax scales
(`--log_scales`); their mean over positions, plain and weighted by the match's peak
probability, make the pair's probe features. A ridge regression from those features to
the true (yaw, pitch, roll) (`geometry.matrix_to_euler`, degrees) is fitted on all train
pairs and applied to the validation pairs. Per validation source and axis the table
gives the median absolute error and the least-squares slope of predicted on true angle
for the trained head (pretraining's pair output) and for the probe.

A probe that beats the head on an axis says that the features carry that rotation in a
form that transfers to new frames (a shift or turn of the matches), and that the head
does not read it; a probe that trails says the head reads more than the matches' mean
motion. Prints the table and writes JSON (`--json`).
"""

import argparse
import json
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
from absl import flags

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from earnet_jax import checkpointing, run_dir  # noqa: E402
from earnet_jax.data import sources  # noqa: E402
from earnet_jax.losses import relative_targets  # noqa: E402
from earnet_jax.models import earnet as model_lib  # noqa: E402
from earnet_jax.view_pairs import pair_indices  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from rotation_bias import AXES, euler_deg  # noqa: E402


def pair_features(model, variables, log_scales):
    """Jitted `images [B, N, H, W, 3]` -> (probe features `[B P, 10 S]`, the head's
    relative rotations `[B, P, 3, 3]`, spread and peaks `[1 + S]`), S = len(log_scales):
    the correlations' standard deviation over the second image's positions and the mean
    peak probability at each scale, both averaged over the batch's positions."""
    correlation = model.correlation

    @jax.jit
    def run(images):
        b, n = images.shape[:2]
        feats = model.apply(variables, images.reshape(b * n, *images.shape[2:]),
                            method=model_lib.EARNet.encode)
        feats = feats.reshape(b, n, *feats.shape[1:])
        i, j = pair_indices(n)
        f_i, f_j = (feats[:, k].reshape(-1, *feats.shape[2:]) for k in (i, j))
        q = model_lib.correlation_volume(f_i, f_j, correlation)
        stats, peaks = [], [jnp.std(q, -1).mean()]
        for log_scale in log_scales:
            flow = model_lib.match_flow(q, log_scale)  # [M, h, w, 5]
            stats.append(model_lib.pooled_flow(flow))
            peaks.append(flow[..., 2].mean())
        out = model.apply(variables, images, train=False, use_averaging=False)
        return jnp.concatenate(stats, -1), out.relative_rotations, jnp.stack(peaks)

    return run


def collect(config, workdir, run, split, batches):
    """`{source: (features [M, F], true [M, 3], head [M, 3], spread and peaks [1 + S])}`,
    angles in degrees."""
    result = {}
    for name, _ in sources.data_sources(config, workdir, split):
        xs, true, head, peaks = [], [], [], []
        dataset = sources.eval_dataset(config, workdir, config.eval_batch_size, name, split)
        for k, batch in enumerate(dataset):
            if k == batches:
                break
            x, rel, peak = run(jnp.asarray(batch["images"]))
            xs.append(np.asarray(x, np.float64))
            peaks.append(np.asarray(peak)[None])
            head.append(euler_deg(rel))
            true.append(euler_deg(relative_targets(np.asarray(batch["rotations"]))))
        result[name] = (*(np.concatenate(a) for a in (xs, true, head)),
                        np.concatenate(peaks).mean(0))
    return result


def fit_ridge(x, y, ridge):
    """Ridge regression on standardised features with an intercept: -> predict(x)."""
    mean, std = x.mean(0), x.std(0) + 1e-9
    z = np.c_[(x - mean) / std, np.ones(len(x))]
    penalty = ridge * len(z) * np.diag([1.0] * x.shape[1] + [0.0])
    weights = np.linalg.solve(z.T @ z + penalty, z.T @ y)
    return lambda x: np.c_[(x - mean) / std, np.ones(len(x))] @ weights


def rows_for(val, predict):
    rows = []
    for name, (x, true, head, _) in val.items():
        for reader, predicted in (("head", head), ("probe", predict(x))):
            error = np.abs(predicted - true)
            for a, axis in enumerate(AXES):
                rows.append(dict(source=name, reader=reader, axis=axis, pairs=len(true),
                                 median_abs_error=float(np.median(error[:, a])),
                                 slope=float(predicted[:, a] @ true[:, a]
                                             / (true[:, a] @ true[:, a]))))
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", required=True, type=pathlib.Path)
    parser.add_argument("--stage", default="pretrain")
    parser.add_argument("--batches", type=int, default=8,
                        help="evaluation batches per source and split")
    parser.add_argument("--log_scales", default="0,1,2",
                        help="match_flow softmax log-scales, comma-separated")
    parser.add_argument("--ridge", type=float, default=1e-3)
    parser.add_argument("--json", type=pathlib.Path, default=None)
    args = parser.parse_args()
    flags.FLAGS(sys.argv[:1], known_only=True)  # Grain reads absl flags
    config = checkpointing.read_config(args.workdir)
    model = model_lib.build_model(run_dir.model_config_from(config))
    variables = checkpointing.load_variables(run_dir.model_dir(args.workdir, args.stage))
    log_scales = tuple(float(s) for s in args.log_scales.split(","))
    run = pair_features(model, variables, log_scales)
    train = collect(config, args.workdir, run, "train", args.batches)
    val = collect(config, args.workdir, run, "val", args.batches)
    predict = fit_ridge(np.concatenate([v[0] for v in train.values()]),
                        np.concatenate([v[1] for v in train.values()]), args.ridge)
    rows = rows_for(val, predict)
    train_pairs = {name: len(v[0]) for name, v in train.items()}
    print(f"{args.workdir} ({args.stage}); probe fitted on train pairs {train_pairs}, "
          f"log-scales {log_scales}; validation, degrees")
    print("| source | axis | pairs | head median | probe median | head slope | probe slope |")
    print("|---|---|---|---|---|---|---|")
    by_key = {(r["source"], r["axis"], r["reader"]): r for r in rows}
    for name in val:
        for axis in AXES:
            head, probe = by_key[name, axis, "head"], by_key[name, axis, "probe"]
            print(f"| {name} | {axis} | {head['pairs']} | {head['median_abs_error']:.2f} | "
                  f"{probe['median_abs_error']:.2f} | {head['slope']:.2f} | "
                  f"{probe['slope']:.2f} |")
    matches = {name: dict(correlation_spread=float(v[3][0]),
                          mean_peak=[float(p) for p in v[3][1:]]) for name, v in val.items()}
    for name, m in matches.items():
        peaks = ", ".join(f"{p:.2f}" for p in m["mean_peak"])
        print(f"{name}: correlation spread over positions {m['correlation_spread']:.1f}, "
              f"mean peak probability at the log-scales {peaks}")
    if args.json:
        args.json.write_text(json.dumps(dict(train_pairs=train_pairs, log_scales=log_scales,
                                             rows=rows, matches=matches), indent=1))


if __name__ == "__main__":
    main()
