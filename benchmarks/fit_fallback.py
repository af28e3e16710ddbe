"""When `pair_fit` should keep the head's rotation: the fit's inlier share against its
error, on pairs files made from validation frames (`earnet_jax.evaluation.wide_pairs`).

    python -m earnet_jax.evaluation.wide_pairs --root ../shared/data/hololens-sample \
        --frame_range 255:303 --out /tmp/val_pairs/hololens.txt
    python benchmarks/fit_fallback.py --workdir runs/real \
        --pairs /tmp/val_pairs/hololens.txt=../shared/data/hololens-sample [--fit_size 240x320]

For every pair (a 2-image set, each image's K given), the head's `R_01` (no fit), the
fitted one and the fit's inlier share (`pair_fit_confidence="inliers"`: the share of the
matches read that the fit holds within 1 px, both ways averaged). Then, for each share
threshold, the pairs below it take the head's rotation: median, mean and AUC@5/10/20 of
the errors (degrees), and how many fell back. `models.earnet.MIN_FIT_SHARE` is chosen
from this table on validation pairs, not on test pairs. Writes JSON (`--json`).
"""

import argparse
import json
import pathlib
import sys

import numpy as np
from absl import flags

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from earnet_jax import inference, run_dir  # noqa: E402
from earnet_jax.data import intrinsics, prepare  # noqa: E402
from earnet_jax.evaluation import pair_protocol  # noqa: E402
from earnet_jax.models import earnet as model_lib  # noqa: E402

THRESHOLDS = (0.0, 0.02, 0.05, 0.1, 0.15, 0.2, 0.3)


def pair_estimates(loaded, pairs, root, fit_size):
    """`(head errors [P], fit errors [P], shares [P])` in degrees over the pairs."""
    methods = {}
    for name, overrides in (("head", dict(pair_fit=None)),
                            ("fit", dict(pair_fit_confidence="inliers",
                                         fit_image_size=fit_size))):
        config = loaded.model_config.copy_and_resolve_references()
        config.update(overrides)
        methods[name] = config
    predict_fit = inference.make_predict_fn(loaded.variables, methods["fit"])
    predict_head = inference.make_predict_fn(loaded.variables, methods["head"])
    size = inference.fit_input_size(methods["fit"]) or prepare.image_hw(
        loaded.model_config.image_size)
    keep = bool(loaded.model_config.keep_aspect_ratio)
    model_lib.MIN_FIT_SHARE = 0.0  # every fit as it came out; the table applies thresholds
    head, fit, shares = [], [], []
    for pair in pairs:
        images, ks, gt = pair_protocol.load_pair(pair, root)
        batch = pair_protocol.resize_for_model(images, size, keep)[None]
        k = np.stack([intrinsics.resized_intrinsics(kk, image.shape[:2], size, keep)
                      for kk, image in zip(ks, images, strict=True)])[None]
        out = predict_fit(batch, k)
        fit.append(pair_protocol.angle_deg(np.asarray(out.relative_rotations[0, 0, 1],
                                                      np.float64), gt))
        shares.append(float(out.confidences[0, 0, 1]))
        rel = np.asarray(predict_head(batch).relative_rotations[0, 0, 1], np.float64)
        head.append(pair_protocol.angle_deg(rel, gt))
    return np.array(head), np.array(fit), np.array(shares)


def main(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--stage", default="e2e")
    parser.add_argument("--pairs", action="append", required=True,
                        help="PAIRS_FILE=ROOT (repeat for several files)")
    parser.add_argument("--fit_size", default="", help="HxW fit size (empty: the model's)")
    parser.add_argument("--json", default="")
    args = parser.parse_args(argv[1:])
    flags.FLAGS(argv[:1], known_only=True)
    loaded = run_dir.load_model_and_config(run_dir.model_dir(args.workdir, args.stage))
    fit_size = prepare.parse_image_size(args.fit_size) if args.fit_size else None
    results = {}
    print("| pairs | share below which the head is kept | fell back | median | mean | "
          "AUC@5 | AUC@10 | AUC@20 |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for entry in args.pairs:
        file, _, root = entry.partition("=")
        pairs = pair_protocol.read_pairs(file)
        head, fit, shares = pair_estimates(loaded, pairs, root, fit_size)
        rows = [dict(threshold="head only", fell_back=len(head), errors=head)]
        for t in THRESHOLDS:
            back = shares < t
            rows.append(dict(threshold=t, fell_back=int(back.sum()),
                             errors=np.where(back, head, fit)))
        for row in rows:
            errors = row.pop("errors")
            auc = pair_protocol.pose_auc(errors)
            row.update(median=float(np.median(errors)), mean=float(np.mean(errors)), auc=auc)
            print(f"| {pathlib.Path(file).name} ({len(pairs)}) | {row['threshold']} | "
                  f"{row['fell_back']} | {row['median']:.2f} | {row['mean']:.2f} | "
                  + " | ".join(f"{100 * a:.1f}" for a in auc) + " |", flush=True)
        results[file] = dict(rows=rows, shares=shares.tolist(), head=head.tolist(),
                             fit=fit.tolist())
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main(sys.argv)
