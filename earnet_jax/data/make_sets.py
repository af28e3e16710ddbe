"""Samples image sets of every scan of a split and writes the index file.

    python -m earnet_jax.data.make_sets --dataset scannet --root DIR --split train \
        --out sets.npz [--frame_range 0:500] [--frame_step 10] [--sets_per_scan 150] \
        [--overlap_min 0.4 --overlap_max 0.8] [--sampling auto|overlap|angle|reference] \
        [--angle_min 5 --angle_max 30] [--num_outliers 0] [--seed 0]

Sampling (`build_index`): "overlap" keeps sets whose pairwise overlaps lie in
overlap_range; "angle" sets whose pairwise relative rotation angles lie in
angle_range (degrees, `sampling.relative_angles`) and, where the frames have
depth, whose overlaps lie in overlap_range as well (so that wide pairs still
share content; `overlap_range=(0, 1)` drops that); "reference" the same for each
image and the set's first only (`sampling.sample_sets_by_reference`: wide sets along
paths where no set is wide in every pair). Without a choice, datasets
without depth (DTU) are sampled by angle, the others by overlap.

Index file (npz, no pickles; `load_index` reads it), with S sets of N images
(N = set_size + num_outliers):
    scan        `[S]` str      scan id
    frame_ids   `[S, N]` int   frame numbers
    image_paths `[S, N]` str   absolute image paths
    rotations   `[S, N, 3, 3]` float64 absolute rotations, world-to-camera
    intrinsics  `[S, N, 3, 3]` float64 K on the image files' pixel grid (`data.intrinsics`)
    outlier     `[S, N]` bool  True for the appended other-scan images
    overlaps    `[S, set_size, set_size]` float32 symmetric overlap of the inliers
                (without depth: against a plane at the frame's nominal depth)
    angles      `[S, set_size, set_size]` float32 relative rotation angles of the
                inliers, degrees
    meta        JSON string: arguments, per-scan set counts, skipped frames, missing scans
"""

import json
import logging
import pathlib
import time
import zlib

import numpy as np
from absl import app, flags

from earnet_jax.data import intrinsics as intrinsics_lib
from earnet_jax.data import overlap as overlap_lib
from earnet_jax.data import sampling as sampling_lib

log = logging.getLogger(__name__)


def read_split(dataset, root, split, frame_range=None):
    """Dispatches to the dataset's reader: `(scans, missing)`."""
    if dataset in ("scannet", "synthetic"):
        from earnet_jax.data import scannet as reader
    elif dataset == "7scenes":
        from earnet_jax.data import seven_scenes as reader
    elif dataset == "dtu":
        from earnet_jax.data import dtu as reader
    else:
        raise ValueError(f"unknown dataset {dataset!r} (scannet, synthetic, 7scenes, dtu)")
    return reader.read_split(root, split, frame_range)


SAMPLINGS = ("overlap", "angle", "reference")
DEFAULT_ANGLE_RANGE = (5.0, 30.0)  # degrees, of the "angle" sampling


def resolve_sampling(sampling, scans):
    """`sampling` checked, or (None / "auto") "angle" when no frame has depth, else "overlap"."""
    if sampling in (None, "auto"):
        has_depth = any(f.depth_path is not None for s in scans for f in s.frames)
        return "overlap" if has_depth else "angle"
    if sampling not in SAMPLINGS:
        raise ValueError(f"unknown sampling {sampling!r} (auto, {', '.join(SAMPLINGS)})")
    return sampling


def _scan_seed(seed, scan_id):
    # Stable per-scan stream: adding or removing scans leaves the others' sets unchanged.
    return np.random.default_rng([seed, zlib.crc32(scan_id.encode())])


def scan_sets(scan, *, sets_per_scan, set_size, overlap_range, seed, grid_width, rel_tol,
              sampling, angle_range):
    """The sets of one scan (`build_index` arguments; `sampling` resolved):
    `[(rows [set_size], overlaps [set_size, set_size], angles [set_size, set_size])]`.
    Drawn from the scan's own seed (`_scan_seed`), so a scan's sets do not depend on
    which other scans are indexed with it (`data.shards` prepares scans one by one)."""
    if len(scan.frames) < set_size:
        log.warning("%s: only %d frames, no sets", scan.scan_id, len(scan.frames))
        return []
    clouds = overlap_lib.frame_clouds(scan, grid_width)
    matrix = overlap_lib.overlap_matrix(clouds, rel_tol)
    rotations = np.stack([f.rotation for f in scan.frames])
    angles = sampling_lib.relative_angles(rotations)
    rng = _scan_seed(seed, scan.scan_id)
    if sampling == "overlap":
        chosen = sampling_lib.sample_sets(matrix, sets_per_scan, set_size, overlap_range, rng)
    else:
        allowed = (sampling_lib.pairs_in_range(matrix, overlap_range)
                   if clouds.has_depth.all() else None)
        sampler = (sampling_lib.sample_sets_by_angle if sampling == "angle"
                   else sampling_lib.sample_sets_by_reference)
        chosen = sampler(rotations, sets_per_scan, set_size, angle_range, rng, allowed=allowed)
    if len(chosen) < sets_per_scan:
        log.warning("%s: only %d of %d sets found", scan.scan_id, len(chosen), sets_per_scan)
    return [(row, matrix[np.ix_(row, row)], angles[np.ix_(row, row)]) for row in chosen]


def set_arrays(sets, scans, pool, *, set_size, num_outliers, seed):
    """The index arrays (module docstring, all but `meta`) of `sets`:
    `[(scan_idx, rows, overlaps, angles)]` of `scans`; outliers come from `pool`
    (`scans` first)."""
    sizes = [len(s.frames) for s in pool]
    n = set_size + num_outliers
    num = len(sets)
    scan_col = np.array([scans[s[0]].scan_id for s in sets], dtype=str)
    frame_ids = np.zeros((num, n), np.int64)
    paths = np.empty((num, n), dtype=object)
    rotations = np.zeros((num, n, 3, 3))
    intrinsics, image_k = np.zeros((num, n, 3, 3)), {}  # image_k: pool scan -> its frames' K
    outlier = np.zeros((num, n), bool)
    overlaps = np.zeros((num, set_size, set_size), np.float32)
    angle_col = np.zeros((num, set_size, set_size), np.float32)
    for k, (scan_idx, row, ov, ang) in enumerate(sets):
        members = [(scan_idx, r) for r in row]
        if num_outliers:
            picks = sampling_lib.outlier_frames(np.random.default_rng([seed, 1, k]), sizes,
                                                scan_idx, num_outliers)
            members += [tuple(p) for p in picks]
            outlier[k, set_size:] = True
        for m, (s, r) in enumerate(members):
            fr = pool[s].frames[r]
            frame_ids[k, m] = fr.frame_id
            paths[k, m] = str(pathlib.Path(fr.image_path).resolve())
            rotations[k, m] = fr.rotation
            if s not in image_k:
                image_k[s] = intrinsics_lib.image_intrinsics(pool[s])
            intrinsics[k, m] = image_k[s][r]
        overlaps[k] = ov
        angle_col[k] = ang
    return dict(scan=scan_col, frame_ids=frame_ids, image_paths=paths.astype(str).reshape(num, n),
                rotations=rotations, intrinsics=intrinsics, outlier=outlier, overlaps=overlaps,
                angles=angle_col)


def build_index(dataset, root, split, out, *, sets_per_scan, set_size=7, overlap_range=(0.4, 0.8),
                seed=0, frame_range=None, frame_step=1, num_outliers=0, outlier_source=None,
                grid_width=40, rel_tol=0.1, sampling=None, angle_range=DEFAULT_ANGLE_RANGE):
    """Samples `sets_per_scan` sets per scan and writes the index. Returns `out`.

    sampling: "overlap", "angle", "reference" or None (by depth; module docstring);
    angle_range: `(lo, hi)` degrees of the "angle" and "reference" samplings.

    frame_range: `(a, b)`, frame numbers a <= k < b; frame_step: keep every
    k-th readable frame (ScanNet at 30 fps is very redundant: 10 is typical).
    num_outliers: images appended from other scans (corrupted sets, 0..10).
    outlier_source: optional `(dataset, root, split)` whose scans are added to
        the outlier pool (needed when the dataset itself has a single scan,
        like the 7-Scenes sample), except scans with the id of one of ours;
        sets are still drawn from `root` only.
    Deterministic from `seed`.
    """
    start = time.perf_counter()
    scans, missing = read_split(dataset, root, split, frame_range)
    for s in scans:
        s.frames = s.frames[::frame_step]
    sampling = resolve_sampling(sampling, scans)
    per_scan, sets = {}, []
    for scan_idx, scan in enumerate(scans):
        chosen = scan_sets(scan, sets_per_scan=sets_per_scan, set_size=set_size,
                           overlap_range=overlap_range, seed=seed, grid_width=grid_width,
                           rel_tol=rel_tol, sampling=sampling, angle_range=angle_range)
        per_scan[scan.scan_id] = len(chosen)
        sets += [(scan_idx, *row) for row in chosen]
    pool = list(scans)
    if outlier_source is not None:
        own = {scan.scan_id for scan in scans}
        pool += [scan for scan in read_split(*outlier_source)[0] if scan.scan_id not in own]
    arrays = set_arrays(sets, scans, pool, set_size=set_size, num_outliers=num_outliers,
                        seed=seed)
    meta = {
        "dataset": dataset, "root": str(root), "split": split, "set_size": set_size,
        "num_outliers": num_outliers,
        "outlier_source": list(map(str, outlier_source)) if outlier_source else None,
        "overlap_range": list(overlap_range), "sampling": sampling,
        "angle_range": list(angle_range), "seed": seed,
        "frame_range": list(frame_range) if frame_range else None, "frame_step": frame_step,
        "rel_tol": rel_tol, "grid_width": grid_width, "sets_per_scan": per_scan,
        "skipped_frames": {s.scan_id: s.skip_counts() for s in scans if s.skipped},
        "missing_scans": missing,
    }
    out = pathlib.Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "wb") as f:
        np.savez(f, **arrays, meta=np.array(json.dumps(meta)))
    log.info("%s: %d sets from %d scans in %.1f s", out, len(sets), len(scans),
             time.perf_counter() - start)
    return out


def load_index(path):
    """Reads an index (or prepared index) file into a dict of arrays; `meta` is a dict."""
    with np.load(path, allow_pickle=False) as z:
        index = {k: z[k] for k in z.files}
    index["meta"] = json.loads(str(index["meta"]))
    return index


def parse_range(text):
    """`"a:b"` -> `(a, b)`; "" -> None (every frame)."""
    if not text:
        return None
    a, b = text.split(":")
    return int(a), int(b)


def main(argv):
    del argv
    cfg = flags.FLAGS
    logging.basicConfig(level=logging.INFO)
    out = build_index(cfg.dataset, cfg.root, cfg.split, cfg.out,
                      sets_per_scan=cfg.sets_per_scan, set_size=cfg.set_size,
                      overlap_range=(cfg.overlap_min, cfg.overlap_max), seed=cfg.seed,
                      frame_range=parse_range(cfg.frame_range), frame_step=cfg.frame_step,
                      num_outliers=cfg.num_outliers, sampling=cfg.sampling,
                      angle_range=(cfg.angle_min, cfg.angle_max))
    index = load_index(out)
    print(f"wrote {len(index['scan'])} sets to {out}; per scan: {index['meta']['sets_per_scan']}")


def _define_flags():
    """CLI flags, defined only when run as a script (other CLIs share names)."""
    flags.DEFINE_enum("dataset", "scannet", ["scannet", "synthetic", "7scenes", "dtu"], "Layout.")
    flags.DEFINE_string("root", None, "Dataset root.", required=True)
    flags.DEFINE_string("split", "train", "Split name (scannet: train/val/test/trainval).")
    flags.DEFINE_string("out", None, "Output index file (.npz).", required=True)
    define_set_flags()
    flags.DEFINE_integer("num_outliers", 0, "Images appended from other scans (0..10).")


def define_set_flags():
    """The flags of the set sampling (`build_index`'s arguments), shared with the sharded
    preparation's CLI (`shards`)."""
    flags.DEFINE_string("frame_range", "", "a:b, frame numbers a <= k < b.")
    flags.DEFINE_integer("frame_step", 1, "Keep every k-th frame.")
    flags.DEFINE_integer("sets_per_scan", 150, "Sets per scan (paper: 150 train, 15 test).")
    flags.DEFINE_integer("set_size", 7, "Images per set.")
    flags.DEFINE_float("overlap_min", 0.4, "Lowest pairwise overlap (low-overlap setup: 0.1).")
    flags.DEFINE_float("overlap_max", 0.8, "Highest pairwise overlap (low-overlap setup: 0.2).")
    flags.DEFINE_enum("sampling", "auto", ["auto", *SAMPLINGS],
                      "Set rule (auto: angle without depth, else overlap).")
    flags.DEFINE_float("angle_min", DEFAULT_ANGLE_RANGE[0], "Lowest pairwise angle, degrees.")
    flags.DEFINE_float("angle_max", DEFAULT_ANGLE_RANGE[1], "Highest pairwise angle, degrees.")
    flags.DEFINE_integer("seed", 0, "Random seed (train.py: data.index_seed + the split's).")


if __name__ == "__main__":
    _define_flags()
    app.run(main)
