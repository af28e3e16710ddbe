"""Classical multi-stage baseline: SIFT + mutual nearest neighbours + 5-point RANSAC,
then Chatterjee-Govindu robust rotation averaging (paper Table 1, 'SIFT+MNN').

Per image set:
1. SIFT keypoints and descriptors once per image (`cv2.SIFT_create`).
2. Per edge (i, j): mutual nearest-neighbour matches (L2, `BFMatcher` with
   cross-check), pixel coordinates normalised by each image's K (so the two
   images may have different intrinsics), essential matrix by the 5-point
   algorithm in RANSAC (`cv2.findEssentialMat`), rotation by the cheirality
   check (`cv2.recoverPose`).
3. `recoverPose(E, x_i, x_j)` returns R with `X_j = R X_i + t`, i.e. it maps
   camera-i coordinates to camera-j coordinates: exactly the project's
   `R_ij = R_j R_i^T` (checked against 7-Scenes ground truth in the tests).
4. The number of RANSAC inliers passing the cheirality check (depth limit
   1e4 baselines, so that small-baseline pairs keep their points) is the
   pair's inlier count; `inlier_confidence` maps it to a [0, 1) confidence proxy. A pair
   fails (confidence 0, counted in `num_failed_pairs`) when there are fewer
   than `min_inliers` inliers or RANSAC finds no model.
5. Absolute rotations: `sparse_averaging.classical_robust_averaging_edges`
   (spanning tree -> L1 -> IRLS with Geman-McClure) on the surviving edges,
   weighted uniformly (the classical setting) or by the inlier confidence.
   If the surviving edges do not connect all images, `ok` is False.
"""

import dataclasses
import time

import cv2
import numpy as np

from earnet_jax import view_pairs as pairs
from earnet_jax.averaging.sparse import classical_robust_averaging_edges

# Cheirality depth limit of recoverPose, in baselines (see `relative_rotation`).
_DISTANCE_THRESH = 1e4


@dataclasses.dataclass
class Features:
    """SIFT output of one image: keypoints `[M, 2]` (x, y pixels), descriptors `[M, 128]`."""

    keypoints: np.ndarray
    descriptors: np.ndarray


@dataclasses.dataclass
class PairEstimates:
    """Relative rotations of E edges.

    rotations: `[E, 3, 3]` float64 `R_ij` (identity where the pair failed).
    inliers: `[E]` int, points passing RANSAC and the cheirality check.
    matches: `[E]` int, mutual nearest-neighbour matches.
    ok: `[E]` bool, False where the pair failed.
    """

    rotations: np.ndarray
    inliers: np.ndarray
    matches: np.ndarray
    ok: np.ndarray

    @property
    def num_failed(self):
        return int(np.sum(~self.ok))


@dataclasses.dataclass
class ClassicalResult:
    """Classical baseline on one image set of N images with E edges.

    rotations: `[N, 3, 3]` world-to-camera (up to the global gauge).
    ok: the surviving edges connect all images and the result is finite.
    pair_estimates: the per-edge relative rotations and inlier counts.
    confidences: `[E]` `inlier_confidence` of the inliers (0 on failed pairs).
    edge_i, edge_j: `[E]` the edges.
    model_seconds: SIFT + matching + 5-point time; averaging_seconds: IRLS time.
    """

    rotations: np.ndarray
    ok: bool
    pair_estimates: PairEstimates
    confidences: np.ndarray
    edge_i: np.ndarray
    edge_j: np.ndarray
    model_seconds: float
    averaging_seconds: float

    @property
    def num_failed_pairs(self):
        return self.pair_estimates.num_failed


def to_gray(image):
    """uint8 `[H, W, 3]` RGB or `[H, W]` grey -> uint8 `[H, W]` grey."""
    image = np.asarray(image)
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    return image


def detect(images, num_features=2000):
    """SIFT on each image. images: sequence of uint8 `[H, W, 3]` or `[H, W]` -> list[Features]."""
    sift = cv2.SIFT_create(nfeatures=num_features)
    out = []
    for image in images:
        kps, desc = sift.detectAndCompute(to_gray(image), None)
        pts = np.array([kp.pt for kp in kps], np.float64).reshape(-1, 2)
        desc = np.zeros((0, 128), np.float32) if desc is None else desc
        out.append(Features(pts, desc))
    return out


def mutual_nn_matches(desc_a, desc_b):
    """Mutual nearest neighbours in L2. `[Ma, 128], [Mb, 128] -> (idx_a [K], idx_b [K])` int."""
    if len(desc_a) == 0 or len(desc_b) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_L2, crossCheck=True)
    matches = matcher.match(desc_a, desc_b)
    idx_a = np.array([m.queryIdx for m in matches], np.int64)
    idx_b = np.array([m.trainIdx for m in matches], np.int64)
    return idx_a, idx_b


def normalize_points(points, k):
    """Pixels `[M, 2]` -> normalised image coordinates `K^-1 [u, v, 1]`, `[M, 2]`."""
    homog = np.concatenate([points, np.ones((len(points), 1))], -1)
    rays = homog @ np.linalg.inv(k).T
    return rays[:, :2] / rays[:, 2:]


def relative_rotation(points_i, points_j, k_i, k_j, *, threshold_px=1.0, confidence=0.999,
                      min_inliers=15, max_iters=1000):
    """5-point RANSAC rotation of one pair from matched pixels `[M, 2]` x 2 and K `[3, 3]` x 2.

    Returns `(R_ij [3, 3], inliers)`; `(identity, 0)` when the pair fails
    (fewer than 5 matches, no model or a degenerate sample, or fewer than
    `min_inliers` inliers).
    The RANSAC threshold is `threshold_px` divided by the mean focal length; RANSAC
    stops after `max_iters` samples at most (OpenCV's default 1000).
    """
    eye = np.eye(3)
    if len(points_i) < 5:
        return eye, 0
    x_i = normalize_points(points_i, k_i)
    x_j = normalize_points(points_j, k_j)
    focal = np.mean([k_i[0, 0], k_i[1, 1], k_j[0, 0], k_j[1, 1]])
    try:
        e, mask = cv2.findEssentialMat(x_i, x_j, eye, cv2.RANSAC, confidence,
                                       threshold_px / focal, maxIters=max_iters)
    except cv2.error:
        # Degenerate samples (e.g. near-duplicate matches) make the 5-point
        # polynomial solver assert; the pair then has no model.
        return eye, 0
    if e is None or e.shape != (3, 3):
        # No model, or several stacked 3x3 solutions without a RANSAC winner.
        return eye, 0
    # Points further than distanceThresh (in units of |t| = 1) fail the
    # cheirality check; OpenCV's default of 50 rejects nearly every point of
    # a small-baseline pair, which then picks the wrong twisted-pair rotation.
    inliers, r, _, _, _ = cv2.recoverPose(e, x_i, x_j, eye, distanceThresh=_DISTANCE_THRESH,
                                          mask=mask)
    if inliers < min_inliers or not np.all(np.isfinite(r)):
        return eye, 0
    return r.astype(np.float64), int(inliers)


def estimate_relative_rotations(features, intrinsics, edge_i, edge_j, **ransac_kwargs):
    """Relative rotations of the edges of one set.

    features: list of N `Features`; intrinsics: `[N, 3, 3]`; edge_i, edge_j: `[E]`.
    `ransac_kwargs` go to `relative_rotation`. Returns PairEstimates.
    """
    num_edges = len(edge_i)
    rotations = np.tile(np.eye(3), (num_edges, 1, 1))
    inliers = np.zeros(num_edges, np.int64)
    matches = np.zeros(num_edges, np.int64)
    for e, (i, j) in enumerate(zip(edge_i, edge_j, strict=True)):
        idx_i, idx_j = mutual_nn_matches(features[i].descriptors, features[j].descriptors)
        matches[e] = len(idx_i)
        rotations[e], inliers[e] = relative_rotation(
            features[i].keypoints[idx_i], features[j].keypoints[idx_j],
            intrinsics[i], intrinsics[j], **ransac_kwargs)
    return PairEstimates(rotations, inliers, matches, inliers > 0)


def inlier_confidence(inliers, half=50.0):
    """Confidence proxy `n / (n + half)` in [0, 1) of inlier counts `[E]` (0 for failed pairs)."""
    n = np.asarray(inliers, np.float64)
    return n / (n + half)


def classical_image_set(images, intrinsics, edges=None, *, num_features=2000,
                        weighting="uniform", averaging_kwargs=None, **ransac_kwargs):
    """SIFT+MNN+5-point relative rotations and robust averaging of one image set.

    images: N uint8 images `[H, W, 3]` (original resolution: K must match).
    intrinsics: `[N, 3, 3]` or `[3, 3]` (shared).
    edges: `[E, 2]` int pairs (i, j); None = all pairs of `pairs.pair_indices(N)`.
    weighting: "uniform" (classical, every surviving edge weighs 1) or
        "inliers" (`inlier_confidence`).
    averaging_kwargs: passed to `classical_robust_averaging_edges`.
    Returns ClassicalResult.
    """
    if weighting not in ("uniform", "inliers"):
        raise ValueError(f"weighting must be 'uniform' or 'inliers', got {weighting!r}")
    n = len(images)
    k = np.asarray(intrinsics, np.float64)
    k = np.broadcast_to(k, (n, 3, 3)) if k.ndim == 2 else k
    if edges is None:
        edge_i, edge_j = pairs.pair_indices(n)
    else:
        edges = np.asarray(edges, np.int64)
        edge_i, edge_j = edges[:, 0], edges[:, 1]

    start = time.perf_counter()
    feats = detect(images, num_features)
    est = estimate_relative_rotations(feats, k, edge_i, edge_j, **ransac_kwargs)
    model_seconds = time.perf_counter() - start

    conf = inlier_confidence(est.inliers)
    keep = est.ok
    weights = conf[keep] if weighting == "inliers" else np.ones(int(keep.sum()))
    start = time.perf_counter()
    if keep.any():
        result = classical_robust_averaging_edges(
            edge_i[keep], edge_j[keep], est.rotations[keep], weights, n,
            **(averaging_kwargs or {}))
        rotations = np.asarray(result.rotations, np.float64)
        ok = bool(result.ok) and bool(np.all(np.isfinite(rotations)))
    else:
        rotations, ok = np.tile(np.eye(3), (n, 1, 1)), False
    averaging_seconds = time.perf_counter() - start
    return ClassicalResult(rotations, ok, est, conf, np.asarray(edge_i), np.asarray(edge_j),
                           model_seconds, averaging_seconds)
