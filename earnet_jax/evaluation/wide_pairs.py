"""Wide-baseline image pairs of a posed dataset, written as a ScanNet pairs file, and
wide-baseline image sets, written as a sets index.

    python -m earnet_jax.evaluation.wide_pairs --dataset 7scenes \
        --root ../shared/data/hololens-sample --split all --frame_range 303:379 \
        --angle_min 20 --angle_max 45 --pairs 100 --out /tmp/wide/hololens.txt
    python evaluate.py --checkpoint runs/real --setup pairs \
        --config.evals.pairs_file=/tmp/wide/hololens.txt \
        --config.evals.pairs_root=../shared/data/hololens-sample

Pairs are 2-image sets of `make_sets.build_index` sampled by angle: the relative
rotation's angle in [angle_min, angle_max] degrees and, where the frames have depth, an
overlap in [overlap_min, overlap_max] (default 0.1-1: the pair must share some of the
scene to be solvable at all). Each line is SuperGlue's format (`pair_protocol`): image
paths relative to `--root`, no EXIF turn, K of each image file's pixel grid and the true
`T_0to1 = T_cw,1 T_wc,0` from the poses. `evaluate.py --setup pairs` then scores EAR-Net,
SIFT + MNN + 5-point and identity, with AUC@5/10/20. The file is made from the frames
given (a test range: never tune on it); nothing of it is committed.

With `--set_size N` (N > 2) the output is a sets index (`.npz`, `make_sets` format) of
N-image sets instead (`wide_sets`), scored by `benchmarks/fit_size.py --sets NAME=FILE`:

    python -m earnet_jax.evaluation.wide_pairs --root ../shared/data/hololens-sample \
        --frame_range 303:379 --set_size 7 --rule reference --sets 30 \
        --out /tmp/wide_sets/hololens.npz

What the angle range means for a set (`--rule`):
    pairs      every pair (i, j) of the set has its relative rotation angle (`R_j R_i^T`,
               `sampling.relative_angles`) and, with depth, its overlap in range
               (`make_sets.build_index(sampling="angle")`, the rule of the training sets).
               Along a camera path that turns mostly about one axis, three frames cannot
               all be 20-45 deg apart from each other, so short ranges hold few or no such
               sets.
    reference  the set's first image is its reference: each other image's rotation
               relative to it, and with depth its overlap with it, lies in range; the
               other images' angles to each other are free (they may be close)
               (`make_sets.build_index(sampling="reference")`).
A range that holds no set is an error, never a silently lowered range.
"""

import pathlib

import numpy as np
from absl import app, flags, logging

from earnet_jax.data import make_sets

# A set rule of `wide_sets` -> the `make_sets` sampling that draws by it.
SET_RULES = {"pairs": "angle", "reference": "reference"}


def check_frames(root, frame_range):
    """Raises ValueError for a missing root or an empty frame range `(a, b)`, a >= b."""
    if not pathlib.Path(root).is_dir():
        raise ValueError(f"dataset root {root} is not a folder")
    if frame_range is not None and frame_range[0] >= frame_range[1]:
        raise ValueError(f"frame range {frame_range[0]}:{frame_range[1]} holds no frame")


def wide_pairs(dataset, root, split, out, *, num_pairs, angle_range, overlap_range=(0.1, 1.0),
               frame_range=None, frame_step=1, seed=0):
    """Writes the pairs file `out` (module docstring); returns the number of pairs written,
    which is below `num_pairs` where the frames hold fewer distinct wide pairs."""
    check_frames(root, frame_range)
    out = pathlib.Path(out)
    index_file = make_sets.build_index(
        dataset, root, split, out.with_suffix(".sets.npz"), sets_per_scan=num_pairs, set_size=2,
        overlap_range=overlap_range, seed=seed, frame_range=frame_range,
        frame_step=frame_step, sampling="angle", angle_range=angle_range)
    index = make_sets.load_index(index_file)
    scans, _ = make_sets.read_split(dataset, root, split, frame_range)
    poses = {str(pathlib.Path(f.image_path).resolve()): f.pose for s in scans for f in s.frames}
    root = pathlib.Path(root).resolve()
    lines, seen = [], set()
    for paths, ks in zip(index["image_paths"], index["intrinsics"], strict=True):
        key = tuple(sorted(paths))
        if key in seen:
            continue
        seen.add(key)
        t_wc0, t_wc1 = (poses[str(pathlib.Path(p).resolve())] for p in paths)
        t_0to1 = np.linalg.inv(t_wc1) @ t_wc0
        names = [str(pathlib.Path(p).resolve().relative_to(root)) for p in paths]
        numbers = np.concatenate([ks[0].ravel(), ks[1].ravel(), t_0to1.ravel()])
        lines.append(" ".join([*names, "0", "0", *(f"{v:.9g}" for v in numbers)]))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("".join(line + "\n" for line in lines))
    logging.info("%s: %d wide pairs (%s-%s deg)", out, len(lines), *angle_range)
    return len(lines)


def wide_sets(dataset, root, split, out, *, num_sets, angle_range, set_size=7, rule="pairs",
              overlap_range=(0.1, 1.0), frame_range=None, frame_step=1, seed=0):
    """Samples up to `num_sets` wide-baseline sets of `set_size` images per scan by `rule`
    (module docstring) and writes them as a `make_sets` index `out` (`.npz`; meta holds the
    resolved root and the rule's `sampling`). Returns the number of sets, logged with the
    range.

    Raises ValueError for a missing root, an empty frame range, an unknown rule, or when
    no set lies in range (nothing is written then).
    """
    check_frames(root, frame_range)
    if rule not in SET_RULES:
        raise ValueError(f"unknown rule {rule!r} ({', '.join(SET_RULES)})")
    if set_size < 2:
        raise ValueError(f"a set needs at least 2 images, got set_size={set_size}")
    root, out = pathlib.Path(root).resolve(), pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    make_sets.build_index(dataset, root, split, out, sets_per_scan=num_sets, set_size=set_size,
                          overlap_range=overlap_range, seed=seed, frame_range=frame_range,
                          frame_step=frame_step, sampling=SET_RULES[rule],
                          angle_range=angle_range)
    count = len(make_sets.load_index(out)["scan"])
    frames = "all" if frame_range is None else "{}:{}".format(*frame_range)
    where = f"{root} frames {frames} (step {frame_step})"
    if not count:  # the frame count tells an empty range from one without wide sets
        out.unlink()
        scans, _ = make_sets.read_split(dataset, root, split, frame_range)
        read = sum(len(s.frames[::frame_step]) for s in scans)
        raise ValueError(f"no {set_size}-image set of rule {rule!r} at {angle_range[0]}-"
                         f"{angle_range[1]} deg (overlap {overlap_range[0]}-"
                         f"{overlap_range[1]}) in {where}: {read} frames read")
    logging.info("%s: %d wide %d-image sets (rule %s, %s-%s deg) of %s", out, count,
                 set_size, rule, *angle_range, where)
    return count


def main(argv):
    del argv
    cfg = flags.FLAGS
    common = dict(angle_range=(cfg.angle_min, cfg.angle_max),
                  overlap_range=(cfg.overlap_min, cfg.overlap_max),
                  frame_range=make_sets.parse_range(cfg.frame_range),
                  frame_step=cfg.frame_step, seed=cfg.seed)
    if cfg.set_size == 2:
        count = wide_pairs(cfg.dataset, cfg.root, cfg.split, cfg.out, num_pairs=cfg.pairs,
                           **common)
        print(f"{cfg.out}: {count} pairs")
    else:
        try:
            count = wide_sets(cfg.dataset, cfg.root, cfg.split, cfg.out, num_sets=cfg.sets,
                              set_size=cfg.set_size, rule=cfg.rule, **common)
        except ValueError as error:  # bad input or no set in range: the message, no trace
            raise SystemExit(f"error: {error}") from None
        print(f"{cfg.out}: {count} {cfg.set_size}-image sets (rule {cfg.rule}, "
              f"{cfg.angle_min}-{cfg.angle_max} deg; {cfg.sets} asked per scan)")


if __name__ == "__main__":
    flags.DEFINE_string("dataset", "7scenes", "scannet | synthetic | 7scenes | dtu")
    flags.DEFINE_string("root", None, "Dataset root (pair names are relative to it).")
    flags.DEFINE_string("split", "all", "Dataset split.")
    flags.DEFINE_string("frame_range", "", "first:end frame numbers (empty: all).")
    flags.DEFINE_integer("frame_step", 1, "Keep every k-th frame.")
    flags.DEFINE_integer("pairs", 100, "Pairs to draw per scan (distinct ones are kept).")
    flags.DEFINE_integer("set_size", 2, "Images a set: 2 writes a pairs file, more a sets "
                         "index (.npz).")
    flags.DEFINE_enum("rule", "pairs", list(SET_RULES), "With set_size > 2: which angles lie "
                      "in range, every pair's or each image's to the set's reference.")
    flags.DEFINE_integer("sets", 30, "With set_size > 2: sets to draw per scan.")
    flags.DEFINE_float("angle_min", 20.0, "Lowest relative rotation angle, degrees.")
    flags.DEFINE_float("angle_max", 45.0, "Highest relative rotation angle, degrees.")
    flags.DEFINE_float("overlap_min", 0.1, "Lowest overlap (frames with depth).")
    flags.DEFINE_float("overlap_max", 1.0, "Highest overlap.")
    flags.DEFINE_integer("seed", 0, "Sampling seed.")
    flags.DEFINE_string("out", None, "Pairs file or (set_size > 2) sets index to write.")
    flags.mark_flags_as_required(["root", "out"])
    app.run(main)
