"""The fit at a resolution of its own: accuracy and time per set of an exported model's
predictor by `model.fit_image_size`, on a run's validation or test sets, read from the
cameras' images as a user's `load_predictor` reads them, with and without their K.

    python benchmarks/fit_size.py --workdir runs/real --split val \
        --sizes 120x160,240x320,360x480 [--matches 1024,2048] [--stage e2e] [--sift] \
        [--json out.json]

For every source of the split (the run's own sets, `data/<split>/<source>/sets.npz`), the
median and mean of the per-camera errors (degrees, after gauge alignment, as the test
tables score them) of the predictor with the fit at each size, with the images' K
(`predict(images, intrinsics)`; at the first size also without: a camera of
`model.match_focal` widths, for the fit and, with `model.match_intrinsics`, the head's
match base), and
the seconds a set takes (compiled; images decoded beforehand), NS / NT the sets solved of
those scored (the errors are over the solved ones); identity, and with
`--sift` the classical SIFT + 5-point + IRLS row on the same sets at the images' own
resolution (`engine.evaluate_classical`). The head always reads the model's
`image_size`: only the fit's matches change, so one trained model serves every size.
Choose a size on `--split val`; the test split is for reporting it.

`--sets NAME=FILE` (repeatable) scores sets indices of one's own instead of the run's
split, e.g. wide-baseline sets (`python -m earnet_jax.evaluation.wide_pairs --set_size 7`);
their images are read by the dataset, root, split and frame range of each index's meta
(a relative root from the folder this runs in):

    python benchmarks/fit_size.py --workdir runs/real --sizes 240x320 --sift \
        --sets hololens=/tmp/wide_sets/hololens.npz --json /tmp/wide_sets/fit.json
"""

import argparse
import json
import pathlib
import sys
import time

import numpy as np
from absl import flags

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from earnet_jax import inference, run_dir  # noqa: E402
from earnet_jax.data import make_sets, prepare, sources  # noqa: E402
from earnet_jax.evaluation import classical_frames, metrics  # noqa: E402
from earnet_jax.evaluation import engine as evaluation  # noqa: E402


def index_sources(specs):
    """`[(name, index file, source)]` of `--sets NAME=FILE` entries, the source (dataset,
    root, split, frame_range) from each index's meta. Raises ValueError for a malformed
    entry, a repeated name, a missing file or root, or an index without sets."""
    entries = []
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not (sep and name and path):
            raise ValueError(f"--sets takes NAME=FILE, got {spec!r}")
        if name in (n for n, _, _ in entries):
            raise ValueError(f"--sets: name {name!r} given twice")
        if not pathlib.Path(path).is_file():
            raise ValueError(f"--sets {name}: no sets index {path}")
        index = make_sets.load_index(path)
        meta = index["meta"]
        if not pathlib.Path(meta["root"]).is_dir():
            raise ValueError(f"--sets {name}: the index's root {meta['root']} is not a folder")
        if not len(index["rotations"]):
            raise ValueError(f"--sets {name}: {path} holds no set")
        frame_range = tuple(meta["frame_range"]) if meta["frame_range"] else None
        entries.append((name, path, dict(dataset=meta["dataset"], root=meta["root"],
                                         split=meta["split"], frame_range=frame_range)))
    return entries


def load_sets(index_file, source, max_sets):
    """`(images [S, N, H, W, 3] uint8, K [S, N, 3, 3], rotations [S, N, 3, 3], index,
    lookup)` of the sets of an index file of `source`'s frames, at the cameras'
    resolution; the `FrameLookup` also serves the SIFT row."""
    index = make_sets.load_index(index_file)
    lookup = classical_frames.FrameLookup.from_split(source["dataset"], source["root"],
                                                     source["split"], source["frame_range"])
    count = len(index["rotations"]) if max_sets < 0 else min(max_sets, len(index["rotations"]))
    loaded = [[lookup.load(path) for path in index["image_paths"][s]] for s in range(count)]
    images = np.stack([[image for image, _ in views] for views in loaded])
    ks = np.stack([[k for _, k in views] for views in loaded])
    return images, ks, np.asarray(index["rotations"][:count]), index, lookup


def score(predict, images, ks, rotations):
    """`(summary dict, seconds a set)` of a predictor over sets, one set a call."""
    np.asarray(predict(images[:1], ks[:1]).rotations)  # compile
    acc, seconds = metrics.ErrorAccumulator(), 0.0
    for s in range(len(images)):
        start = time.perf_counter()
        out = predict(images[s:s + 1], ks[s:s + 1])
        estimate = np.asarray(out.rotations)
        seconds += time.perf_counter() - start
        errors = metrics.rotation_errors_deg(estimate, rotations[s:s + 1])
        acc.add(np.asarray(errors), np.asarray(out.ok))
    return acc.summary(), seconds / len(images)


def main(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--stage", default="e2e")
    parser.add_argument("--split", default="val", choices=("val", "test"))
    parser.add_argument("--sizes", default="120x160,240x320,360x480",
                        help="comma-separated HxW fit sizes")
    parser.add_argument("--matches", default="",
                        help="comma-separated pair_fit_matches to try (empty: the model's)")
    parser.add_argument("--max_sets", type=int, default=-1, help="first sets a source (-1 all)")
    parser.add_argument("--sift", action="store_true", help="add the classical SIFT row")
    parser.add_argument("--sets", action="append", default=[], metavar="NAME=FILE",
                        help="score this sets index instead of the run's split (repeatable)")
    parser.add_argument("--json", default="")
    args = parser.parse_args(argv[1:])
    try:
        entries = index_sources(args.sets) if args.sets else None
    except ValueError as error:
        parser.error(str(error))
    flags.FLAGS(argv[:1], known_only=True)

    loaded = run_dir.load_model_and_config(run_dir.model_dir(args.workdir, args.stage))
    sizes = [prepare.parse_image_size(text) for text in args.sizes.split(",")]
    match_counts = ([int(m) for m in args.matches.split(",")] if args.matches
                    else [loaded.model_config.pair_fit_matches])
    results = {}
    if entries is None:
        entries = [(name, run_dir.sets_file(args.workdir, args.split, name), source)
                   for name, source in sources.data_sources(loaded.run_config, args.workdir,
                                                             args.split)]
    what = ", ".join(f"{n} {f}" for n, f, _ in entries) if args.sets else f"{args.split} sets"
    print(f"{args.workdir} {args.stage}, {what}; model image_size "
          f"{tuple(loaded.model_config.image_size)}")
    # NS / NT: the errors are over the sets a method solved (SIFT's can fail on wide sets).
    print("| source | method | fit size | matches | K | median (deg) | mean (deg) | NS / NT "
          "| s / set |")
    print("|---|---|---|---:|---|---:|---:|---:|---:|")
    for name, index_file, source in entries:
        images, ks, rotations, index, lookup = load_sets(index_file, source, args.max_sets)
        rows = []
        for size in sizes:
            for matches in match_counts:
                config = loaded.model_config.copy_and_resolve_references()
                config.update(fit_image_size=size, pair_fit_matches=matches)
                predict = inference.make_predict_fn(loaded.variables, config)
                # Without K once, at the first size: what the images' K are worth.
                for with_k in (True, False) if size == sizes[0] else (True,):
                    print(f"{name}: fit at {size}, {matches} matches, K {with_k}",
                          file=sys.stderr, flush=True)
                    summary, seconds = score(
                        lambda x, k, p=predict, w=with_k: p(x, k if w else None),
                        images, ks, rotations)
                    rows.append(dict(method="EAR-Net", fit_size=list(size), matches=matches,
                                     intrinsics=with_k, seconds_per_set=seconds, **summary))
        identity = metrics.ErrorAccumulator()
        identity.add(np.asarray(evaluation.identity_errors_deg(rotations)),
                     np.ones(len(rotations), bool))
        rows.append(dict(method="identity", **identity.summary()))
        if args.sift:
            table, failed, total = evaluation.evaluate_classical(
                index, lookup, max_sets=len(rotations), num_features=2000)
            summary = table.summary()
            rows.append(dict(method="SIFT", failed_pairs=failed, total_pairs=total,
                             seconds_per_set=table.model_seconds / max(table.num_sets, 1),
                             **summary))
        for row in rows:
            size = "x".join(map(str, row["fit_size"])) if "fit_size" in row else "-"
            k = {True: "yes", False: "no"}.get(row.get("intrinsics"), "-")
            seconds = f"{row['seconds_per_set']:.3f}" if "seconds_per_set" in row else "-"
            print(f"| {name} ({len(rotations)} sets) | {row['method']} | {size} | "
                  f"{row.get('matches', '-')} | {k} | "
                  f"{row['median']:.2f} | {row['mean']:.2f} | {row['ns']}/{row['nt']} | "
                  f"{seconds} |", flush=True)
        results[name] = rows
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(dict(
            workdir=args.workdir, stage=args.stage, split=None if args.sets else args.split,
            sets={n: str(f) for n, f, _ in entries}, sources=results),
            indent=1))


if __name__ == "__main__":
    main(sys.argv)
