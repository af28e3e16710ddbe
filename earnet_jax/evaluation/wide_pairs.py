"""Wide-baseline image pairs of a posed dataset, written as a ScanNet pairs file.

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
"""

import pathlib

import numpy as np
from absl import app, flags, logging

from earnet_jax.data import make_sets


def wide_pairs(dataset, root, split, out, *, num_pairs, angle_range, overlap_range=(0.1, 1.0),
               frame_range=None, frame_step=1, seed=0):
    """Writes the pairs file `out` (module docstring); returns the number of pairs written,
    which is below `num_pairs` where the frames hold fewer distinct wide pairs."""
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


def main(argv):
    del argv
    cfg = flags.FLAGS
    count = wide_pairs(cfg.dataset, cfg.root, cfg.split, cfg.out, num_pairs=cfg.pairs,
                       angle_range=(cfg.angle_min, cfg.angle_max),
                       overlap_range=(cfg.overlap_min, cfg.overlap_max),
                       frame_range=make_sets.parse_range(cfg.frame_range),
                       frame_step=cfg.frame_step, seed=cfg.seed)
    print(f"{cfg.out}: {count} pairs")


if __name__ == "__main__":
    flags.DEFINE_string("dataset", "7scenes", "scannet | synthetic | 7scenes | dtu")
    flags.DEFINE_string("root", None, "Dataset root (pair names are relative to it).")
    flags.DEFINE_string("split", "all", "Dataset split.")
    flags.DEFINE_string("frame_range", "", "first:end frame numbers (empty: all).")
    flags.DEFINE_integer("frame_step", 1, "Keep every k-th frame.")
    flags.DEFINE_integer("pairs", 100, "Pairs to draw per scan (distinct ones are kept).")
    flags.DEFINE_float("angle_min", 20.0, "Lowest relative rotation angle, degrees.")
    flags.DEFINE_float("angle_max", 45.0, "Highest relative rotation angle, degrees.")
    flags.DEFINE_float("overlap_min", 0.1, "Lowest overlap (frames with depth).")
    flags.DEFINE_float("overlap_max", 1.0, "Highest overlap.")
    flags.DEFINE_integer("seed", 0, "Sampling seed.")
    flags.DEFINE_string("out", None, "Pairs file to write.")
    flags.mark_flags_as_required(["root", "out"])
    app.run(main)
