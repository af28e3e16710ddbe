"""Relative rotations of image pairs: the ScanNet pair protocol of SuperGlue, LoFTR, LightGlue.

Pairs file (SuperGlue's `scannet_test_pairs_with_gt.txt`), one pair a line, 38
whitespace-separated fields:

    name0 name1 rot0 rot1 K0 (9, row-major) K1 (9) T_0to1 (16, row-major)

name0 / name1 are image paths relative to the pairs root. `T_0to1` maps
camera-0 coordinates to camera-1 coordinates, so its rotation block is the
project's `R_01 = R_1 R_0^T`. rot0 / rot1 are EXIF rotations in quarter
turns (0..3): the image is turned by `np.rot90(image, rot)` before use, and
its K and the pose turn with it (`rotate_view`, the convention of
SuperGlue's `rotate_intrinsics` / `rotate_pose_inplane`). Blank lines and
lines starting with '#' are ignored; any other line that does not parse
raises ValueError naming its line number.

Every pair is a 2-image set for each method (`model_method`, `sift_method`,
`identity_method`): a method maps the two (turned) original-resolution
images and their K to `R_01`, or None when it fails. The error is the
geodesic angle between the predicted and the true `R_01`, in degrees.
Summary (`summarize`): mean / median over the successful pairs; Acc@t (error
< t) and AUC@t (`pose_auc`) over all NT pairs, a failed pair counting as
infinite error; NS/NT. A pair whose image is missing or unreadable, or
whose K or pose is not finite, cannot be scored by any method: it is
skipped, logged and listed (`PairResults.skipped`), and not part of NT.
"""

import dataclasses
import logging
import pathlib
import time

import cv2
import jax
import numpy as np

from earnet_jax.data import intrinsics as data_intrinsics
from earnet_jax.data import prepare
from earnet_jax.evaluation import classical

log = logging.getLogger(__name__)

THRESHOLDS_DEG = (5, 10, 20)
NUM_FIELDS = 38

# One counter-clockwise quarter turn of the image turns the camera about its
# optical axis: camera coordinates X' = (Y, -X, Z) (SuperGlue: Rz(270 deg)).
_QUARTER_TURN = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@dataclasses.dataclass(frozen=True)
class Pair:
    """One line of a pairs file: line number (1-based), image names, EXIF quarter
    turns, K0 / K1 `[3, 3]` and T_0to1 `[4, 4]` float64 as written (unturned)."""

    line: int
    name0: str
    name1: str
    rot0: int
    rot1: int
    k0: np.ndarray
    k1: np.ndarray
    t_0to1: np.ndarray


class SkippedPair(Exception):
    """A pair that cannot be scored (missing image, non-finite K or pose)."""


def read_pairs(path):
    """Parses a pairs file into a list of `Pair` (see the module docstring)."""
    pairs = []
    for number, text in enumerate(pathlib.Path(path).read_text().splitlines(), start=1):
        fields = text.split()
        if not fields or fields[0].startswith("#"):
            continue
        where = f"{path}: line {number}"
        if len(fields) != NUM_FIELDS:
            raise ValueError(f"{where}: expected {NUM_FIELDS} fields (name0 name1 rot0 rot1 "
                             f"K0[9] K1[9] T_0to1[16]), got {len(fields)}")
        try:
            rot0, rot1 = int(fields[2]), int(fields[3])
            numbers = np.array([float(v) for v in fields[4:]])
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None
        if not (0 <= rot0 <= 3 and 0 <= rot1 <= 3):
            raise ValueError(f"{where}: rot0 / rot1 must be quarter turns in 0..3, "
                             f"got {rot0} {rot1}")
        pairs.append(Pair(number, fields[0], fields[1], rot0, rot1, numbers[:9].reshape(3, 3),
                          numbers[9:18].reshape(3, 3), numbers[18:].reshape(4, 4)))
    return pairs


def rotate_view(intrinsics, image_hw, rot):
    """K and camera turn of an `(H, W)` image turned by `np.rot90(image, rot)`.

    One counter-clockwise quarter turn moves pixel (u, v) to (v, W - 1 - u)
    (pixel centres at integer coordinates, as OpenCV's keypoints), and camera
    coordinates to `X' = P X` with `P = _QUARTER_TURN`; then `K' = A K P^T`
    with A that pixel map. Returns `(K' [3, 3], P [3, 3])` for `rot` turns.
    """
    k = np.asarray(intrinsics, np.float64)
    turn = np.eye(3)
    h, w = image_hw
    for _ in range(rot % 4):
        pixel_map = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, w - 1.0], [0.0, 0.0, 1.0]])
        k = pixel_map @ k @ _QUARTER_TURN.T
        turn = _QUARTER_TURN @ turn
        h, w = w, h
    return k, turn


def project_to_rotation(m):
    """Nearest rotation to `[3, 3]` m (SVD): pose files' blocks are not exactly orthonormal."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def angle_deg(r1, r2):
    """Geodesic angle between `[3, 3]` rotations, degrees (atan2: accurate near 0)."""
    d = r1.T @ r2
    s = 0.5 * np.linalg.norm([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]])
    return float(np.degrees(np.arctan2(s, 0.5 * (np.trace(d) - 1.0))))


def _read_rgb(path):
    if not path.is_file():
        raise SkippedPair(f"missing image {path}")
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SkippedPair(f"cannot decode image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def load_pair(pair, root):
    """`(images [2 x uint8 [H, W, 3]], K [2, 3, 3], R_01 [3, 3])` of a pair, EXIF turns
    applied to images, K and pose. Raises SkippedPair when it cannot be scored."""
    if not (np.all(np.isfinite(pair.t_0to1)) and np.all(np.isfinite(pair.k0))
            and np.all(np.isfinite(pair.k1))):
        raise SkippedPair("non-finite K or T_0to1")
    root = pathlib.Path(root)
    images, ks, turns = [], [], []
    for name, rot, k in ((pair.name0, pair.rot0, pair.k0), (pair.name1, pair.rot1, pair.k1)):
        image = _read_rgb(root / name)
        k, turn = rotate_view(k, image.shape[:2], rot)
        images.append(np.ascontiguousarray(np.rot90(image, rot)))
        ks.append(k)
        turns.append(turn)
    # T'_0to1 = P1 T_0to1 P0^-1: only the rotation block matters here.
    gt = turns[1] @ project_to_rotation(pair.t_0to1[:3, :3]) @ turns[0].T
    return images, np.stack(ks), gt


# ----------------------------------------------------------------------------- methods


def resize_for_model(images, size_hw, keep_aspect_ratio=False):
    """uint8 images `[H_k, W_k, 3]` -> uint8 `[len(images), H, W, 3]` at the model's size,
    as the training data was prepared (`data.prepare.resize_image`).

    Done on the host rather than by the predictor because the two images of a
    pair may differ in size (EXIF turns): the predictor takes one size per call.
    """
    return np.stack([prepare.resize_image(image, size_hw, keep_aspect_ratio)
                     for image in images])


def model_method(variables, model_config):
    """The network's `R_01` (entry (0, 1) of `inference.make_predict_fn`'s relative
    rotations) on the pair resized to the largest size the predictor reads (the model's
    `image_size`, or the fit's `fit_image_size`), each image's K moved with its own
    resize (a model config normalised by `run_dir.model_config_from`). Compiles once
    here, so that per-pair times exclude compilation."""
    from earnet_jax import inference  # imports the model; keep this module light

    size = inference.fit_input_size(model_config) or prepare.image_hw(model_config.image_size)
    keep_aspect_ratio = bool(model_config.keep_aspect_ratio)
    predict = inference.make_predict_fn(variables, model_config)
    with_k = bool(model_config.get("pair_fit"))  # only the fit reads K
    warm_k = np.broadcast_to(np.array([[size[1], 0, size[1] / 2], [0, size[1], size[0] / 2],
                                       [0, 0, 1]]), (1, 2, 3, 3)) if with_k else None
    jax.block_until_ready(predict(np.zeros((1, 2, *size, 3), np.uint8), warm_k))

    def estimate(images, intrinsics):
        batch = resize_for_model(images, size, keep_aspect_ratio)[None]
        k = None
        if with_k:  # each image's K moved with its own resize (sizes may differ)
            k = np.stack([data_intrinsics.resized_intrinsics(kk, image.shape[:2], size,
                                                             keep_aspect_ratio)
                          for kk, image in zip(intrinsics, images, strict=True)])[None]
        rel = np.asarray(predict(batch, k).relative_rotations[0, 0, 1], np.float64)
        return rel if np.all(np.isfinite(rel)) else None

    return estimate


def sift_method(num_features=2000):
    """SIFT + mutual NN + 5-point RANSAC (`classical.py`) with the pair's K; None on failure."""

    def estimate(images, intrinsics):
        features = classical.detect(images, num_features)
        est = classical.estimate_relative_rotations(features, intrinsics, [0], [1])
        return est.rotations[0] if est.ok[0] else None

    return estimate


def identity_method(images, intrinsics):
    """`R_01 = I`: the floor a learned model must beat."""
    del images, intrinsics
    return np.eye(3)


# ----------------------------------------------------------------------------- metrics


def pose_auc(errors, thresholds=THRESHOLDS_DEG):
    """Area under the recall-vs-error curve up to each threshold, over the threshold.

    SuperGlue's `pose_auc`: the curve runs piecewise linearly through (0, 0)
    and (e_k, k / n) for the sorted errors e_1 <= ... <= e_n, and stays flat
    from the last error below t to t. Infinite errors (failed pairs) are never
    recalled. errors: `[n]` degrees. Returns a list of floats (NaN when n = 0).
    """
    errors = np.sort(np.asarray(errors, np.float64))
    n = len(errors)
    aucs = []
    for t in thresholds:
        if n == 0:
            aucs.append(float("nan"))
            continue
        below = errors[errors < t]
        x = np.concatenate([[0.0], below, [t]])
        y = np.concatenate([[0.0], np.arange(1, len(below) + 1) / n, [len(below) / n]])
        aucs.append(float(np.trapezoid(y, x) / t))
    return aucs


def summarize(errors, thresholds=THRESHOLDS_DEG):
    """dict(mean, median (successful pairs), acc<t>, auc<t> (fractions over all pairs,
    failures as infinite error), ns, nt) of errors `[n]` degrees, inf = failed.
    A value with nothing to average over is None (mean and median when no pair
    succeeded, the rest when there are no pairs): tables print it as "-"."""
    errors = np.asarray(errors, np.float64)
    ok = np.isfinite(errors)
    empty = not ok.any()
    out = dict(mean=None if empty else float(errors[ok].mean()),
               median=None if empty else float(np.median(errors[ok])))
    for t, auc in zip(thresholds, pose_auc(errors, thresholds), strict=True):
        out[f"acc{t}"] = float(np.mean(errors < t)) if len(errors) else None
        out[f"auc{t}"] = auc if len(errors) else None
    out.update(ns=int(ok.sum()), nt=len(errors))
    return out


@dataclasses.dataclass
class PairResults:
    """errors: method -> `[NT]` degrees (inf = failed); seconds: method -> `[NT]`;
    records: per scored pair dict(line, name0, name1, rot0, rot1, gt_angle_deg);
    skipped: dict(line, name0, name1, reason) per skipped pair."""

    errors: dict
    seconds: dict
    records: list
    skipped: list

    def summaries(self, thresholds=THRESHOLDS_DEG):
        """method -> `summarize` dict plus time_s (mean seconds per pair)."""
        return {name: dict(summarize(e, thresholds),
                           time_s=float(np.mean(self.seconds[name])) if len(e) else None)
                for name, e in self.errors.items()}


def evaluate_pairs(pairs, root, methods):
    """Runs every method on every pair. pairs: list of `Pair`; root: folder the
    image names are relative to; methods: name -> `fn(images, K [2, 3, 3]) -> R_01
    [3, 3] or None`. Returns PairResults."""
    errors = {name: [] for name in methods}
    seconds = {name: [] for name in methods}
    records, skipped = [], []
    for pair in pairs:
        info = dict(line=pair.line, name0=pair.name0, name1=pair.name1)
        try:
            images, ks, gt = load_pair(pair, root)
        except SkippedPair as e:
            log.warning("skipping pair on line %d (%s %s): %s", pair.line, pair.name0,
                        pair.name1, e)
            skipped.append(dict(info, reason=str(e)))
            continue
        records.append(dict(info, rot0=pair.rot0, rot1=pair.rot1,
                            gt_angle_deg=angle_deg(np.eye(3), gt)))
        for name, estimate in methods.items():
            start = time.perf_counter()
            rel = estimate(images, ks)
            seconds[name].append(time.perf_counter() - start)
            errors[name].append(float("inf") if rel is None else angle_deg(rel, gt))
    return PairResults({k: np.array(v) for k, v in errors.items()},
                       {k: np.array(v) for k, v in seconds.items()}, records, skipped)
