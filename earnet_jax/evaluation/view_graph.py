"""A real view graph for rotation averaging: SIFT two-view rotations between real posed
frames (7-Scenes layout), with their real outliers and the poses as ground truth.

`real_view_graph(root)` takes every `stride`-th frame of the scan under `root` (one
`seq-*` folder, read by `earnet_jax.data.seven_scenes`), downsizes the images by
`scale`, and estimates the rotation of each pair of a view graph by SIFT, mutual nearest
neighbours and 5-point RANSAC (`earnet_jax.evaluation.classical`): the `near` next
frames of each frame (overlapping, small to large baselines) and `far` random frames
further away per frame (little or no overlap: where RANSAC still finds enough inliers,
these are the graph's gross outliers). Pairs that fail RANSAC are dropped, then the
cameras outside the largest connected component. The graph is what an SfM front end
hands a rotation averager, nothing is filtered by the ground truth.

Used by `benchmarks/averaging.py` to choose the robust sparse CARA's defaults next to
the synthetic graphs; these frames are test data of other benchmarks, so nothing is
trained on it. Building takes about a minute on two cores; `cache_dir` keeps the
result as .npz (a temporary folder of one run: never the repository).
"""

import dataclasses
import hashlib
import json
import multiprocessing
import pathlib

import cv2
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from earnet_jax.data import seven_scenes
from earnet_jax.evaluation import classical

# RANSAC samples per pair: a pair without a model otherwise runs OpenCV's 1000 (0.2 s).
RANSAC_MAX_ITERS = 200
# The benchmark's real graphs: name -> (folder under the data root, keyword arguments).
REAL_GRAPHS = {
    "7scenes": ("7scenes-sample", dict(stride=2, near=8, far=3)),
    "hololens": ("hololens-sample", dict(stride=1, near=6, far=3)),
}


@dataclasses.dataclass
class ViewGraph:
    """Edges `[E]` (i < j), measured rotations `[E, 3, 3]` (`~ R_j R_i^T`), ground truth
    `[N, 3, 3]` (world-to-camera), inlier counts `[E]`, the frame ids `[N]` and what the
    build found (`stats`: pairs tried, failed, outliers over 10 deg, ...)."""

    name: str
    edge_i: np.ndarray
    edge_j: np.ndarray
    rotations: np.ndarray
    ground_truth: np.ndarray
    inliers: np.ndarray
    frame_ids: np.ndarray
    stats: dict

    @property
    def num_images(self):
        return len(self.ground_truth)

    def edge_errors_deg(self):
        """Angle of each measurement from the ground truth `R_j R_i^T`, degrees `[E]`."""
        gt = self.ground_truth
        true = gt[self.edge_j] @ np.swapaxes(gt[self.edge_i], -1, -2)
        trace = np.einsum("eab,eab->e", self.rotations, true)
        return np.degrees(np.arccos(np.clip(0.5 * (trace - 1.0), -1.0, 1.0)))

    def save(self, path):
        np.savez(path, name=self.name, edge_i=self.edge_i, edge_j=self.edge_j,
                 rotations=self.rotations, ground_truth=self.ground_truth,
                 inliers=self.inliers, frame_ids=self.frame_ids, stats=json.dumps(self.stats))

    @classmethod
    def load(cls, path):
        with np.load(path) as z:
            return cls(str(z["name"]), z["edge_i"], z["edge_j"], z["rotations"],
                       z["ground_truth"], z["inliers"], z["frame_ids"],
                       json.loads(str(z["stats"])))


def view_graph_pairs(num_images, near, far, seed=0):
    """Pairs `[E, 2]` (i < j, each once): (i, i + d) for 1 <= d <= near, and `far` random
    partners j with |i - j| > near per frame i."""
    rng = np.random.default_rng(seed)
    i = np.arange(num_images)
    pairs = [np.stack([i[:-d], i[d:]], 1) for d in range(1, min(near, num_images - 1) + 1)]
    for _ in range(far):
        j = rng.integers(0, num_images, num_images)
        keep = np.abs(j - i) > near
        pairs.append(np.stack([i[keep], j[keep]], 1))
    pairs = np.sort(np.concatenate(pairs), 1)
    return np.unique(pairs, axis=0)


def _estimate(job):
    """Worker: `(features, intrinsics, edges)` -> (rotations, inliers, ok)."""
    features, k, edges = job
    cv2.setNumThreads(1)
    est = classical.estimate_relative_rotations(features, k, edges[:, 0], edges[:, 1],
                                                max_iters=RANSAC_MAX_ITERS)
    return est.rotations, est.inliers, est.ok


def _largest_component(edge_i, edge_j, n):
    """Vertices `[M]` of the largest connected component."""
    graph = scipy.sparse.coo_matrix((np.ones(len(edge_i)), (edge_i, edge_j)), (n, n))
    _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    return np.flatnonzero(labels == np.argmax(np.bincount(labels)))


def real_view_graph(root, *, stride=2, near=8, far=3, scale=0.5, num_features=1000, seed=0,
                    processes=2, cache_dir=None, name=None):
    """The view graph of the scan under `root` (module docstring): ViewGraph.

    stride: every stride-th frame; near / far: the pairs of `view_graph_pairs`; scale:
    image size factor (K scaled with it); num_features: SIFT keypoints per image;
    processes: worker processes of the pair estimates; cache_dir: folder of a cached
    .npz keyed by the arguments (None: no cache).
    """
    root = pathlib.Path(root)
    name = name or root.name
    key = dict(root=str(root.resolve()), stride=stride, near=near, far=far, scale=scale,
               num_features=num_features, seed=seed)
    cache = None
    if cache_dir is not None:
        digest = hashlib.sha1(json.dumps(key, sort_keys=True).encode()).hexdigest()[:12]
        cache = pathlib.Path(cache_dir) / f"view_graph_{name}_{digest}.npz"
        if cache.is_file():
            return ViewGraph.load(cache)
    seqs = sorted(p for p in root.glob("seq-*") if p.is_dir())
    if not seqs:
        raise FileNotFoundError(f"no seq-* folder under {root}")
    frames = seven_scenes.read_scan(seqs[0], root).frames[::stride]
    images = []
    for f in frames:
        image = cv2.imread(f.image_path, cv2.IMREAD_GRAYSCALE)
        if image is None:
            raise FileNotFoundError(f"cannot read {f.image_path}")
        images.append(cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA))
    # Pixel centres: x' = (x + 0.5) scale - 0.5.
    to_small = np.array([[scale, 0, 0.5 * scale - 0.5], [0, scale, 0.5 * scale - 0.5], [0, 0, 1]])
    k = np.stack([to_small @ f.intrinsics for f in frames])
    features = classical.detect(images, num_features)
    pairs = view_graph_pairs(len(frames), near, far, seed)
    chunks = np.array_split(pairs, max(1, 8 * processes))
    jobs = [(features, k, c) for c in chunks if len(c)]
    if processes > 1:
        with multiprocessing.get_context("spawn").Pool(processes) as pool:
            parts = pool.map(_estimate, jobs)
    else:
        parts = [_estimate(j) for j in jobs]
    rotations = np.concatenate([p[0] for p in parts])
    inliers = np.concatenate([p[1] for p in parts])
    ok = np.concatenate([p[2] for p in parts])
    gt = np.stack([f.rotation for f in frames])
    edge_i, edge_j = pairs[ok, 0], pairs[ok, 1]
    keep = _largest_component(edge_i, edge_j, len(frames))
    index = np.full(len(frames), -1)
    index[keep] = np.arange(len(keep))
    inside = (index[edge_i] >= 0) & (index[edge_j] >= 0)
    graph = ViewGraph(name, index[edge_i[inside]].astype(np.int32),
                      index[edge_j[inside]].astype(np.int32), rotations[ok][inside],
                      gt[keep], inliers[ok][inside],
                      np.array([f.frame_id for f in frames])[keep], {})
    err = graph.edge_errors_deg()
    near_edge = (edge_j - edge_i)[inside] <= near
    graph.stats = dict(
        frames=len(frames), cameras=graph.num_images, pairs=len(pairs),
        failed=int(np.sum(~ok)), edges=len(err), far_edges=int(np.sum(~near_edge)),
        outliers10=float(np.mean(err > 10)), outliers30=float(np.mean(err > 30)),
        median_edge_error_deg=float(np.median(err)))
    if cache is not None:
        cache.parent.mkdir(parents=True, exist_ok=True)
        graph.save(cache)
    return graph


def benchmark_graph(key, data_root, cache_dir=None, processes=2):
    """One of REAL_GRAPHS from the data root (the folder holding the samples)."""
    folder, kwargs = REAL_GRAPHS[key]
    return real_view_graph(pathlib.Path(data_root) / folder, name=key, cache_dir=cache_dir,
                           processes=processes, **kwargs)
