"""Rotation-averaging benchmark on synthetic view graphs: accuracy and time per graph.

Solvers: dense CARA (jitted, batched over image sets of N=7), sparse CARA
(edge list, CG) on k-NN graphs at large N, the classical robust averager
(Chatterjee & Govindu, NumPy/SciPy), a plain NumPy/SciPy loop baseline (the
same tree + weighted Lie-algebra steps as CAO, one graph at a time), and,
when installed, pycolmap rotation averaging and gtsam Shonan averaging.

Synthetic graphs: uniform random ground-truth rotations; each edge is
perturbed by `exp(w)`, w ~ N(0, sigma^2 I_3) (sigma = the noise level, per
axis: the model under which weighted L2 is maximum likelihood); a fraction
of edges are replaced by uniform random rotations (outliers). Weights:
oracle (1 inlier / 0 outlier), noisy (U(0.5, 1) inliers, U(0, 0.3)
outliers) or uniform (all 1). Errors are per-camera degrees after gauge
alignment; failed graphs count in NT, not NS, and their errors are
excluded. Times are wall seconds per graph after a warm-up call (no
compile), for the solve only (graph construction excluded). External
solvers and the loop baselines run on the first `--external-sets` sets at N=7.

    python benchmarks/averaging.py [--sets 1000] [--json benchmarks/averaging.json]
"""

import argparse
import json
import os
import time

# Read when pycolmap / gtsam load (lazily, below): one OpenMP thread per solver
# keeps their timings stable on a shared machine; glog level 2 silences per-call logs.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("GLOG_minloglevel", "2")

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from earnet_jax import view_pairs as pairs
from earnet_jax.averaging import dense as averaging
from earnet_jax.averaging import sparse as sparse_averaging
from earnet_jax.evaluation import metrics

SCENARIOS = [(2.0, 0.0), (2.0, 0.1), (5.0, 0.2), (3.0, 0.4)]  # (noise deg, outlier fraction)
WEIGHTINGS = ("oracle", "noisy", "uniform")


def knn_edges(num_images, k, rng):
    """Undirected k-NN edges (i < j) of random points in the unit cube. `[E], [E]`."""
    points = rng.uniform(size=(num_images, 3))
    _, nb = cKDTree(points).query(points, k + 1)
    e = np.sort(np.stack([np.repeat(np.arange(num_images), k), nb[:, 1:].ravel()], 1), 1)
    e = np.unique(e, axis=0)
    return e[:, 0].astype(np.int32), e[:, 1].astype(np.int32)


def make_graphs(num_sets, num_images, edge_i, edge_j, noise_deg, outlier_frac, rng):
    """Ground truth `[S, N, 3, 3]`, measurements `[S, E, 3, 3]` and weights dict of `[S, E]`."""
    gt = Rotation.random(num_sets * num_images, random_state=rng).as_matrix()
    gt = gt.reshape(num_sets, num_images, 3, 3)
    rel = gt[:, edge_j] @ np.swapaxes(gt[:, edge_i], -1, -2)
    num_edges = len(edge_i)
    noise = rng.normal(0, np.radians(noise_deg), (num_sets * num_edges, 3))
    rel = Rotation.from_rotvec(noise).as_matrix().reshape(rel.shape) @ rel
    num_out = int(round(outlier_frac * num_edges))
    outlier = np.zeros((num_sets, num_edges), bool)
    for s in range(num_sets):
        outlier[s, rng.choice(num_edges, num_out, replace=False)] = True
    rel[outlier] = Rotation.random(int(outlier.sum()), random_state=rng).as_matrix()
    weights = dict(
        oracle=(~outlier).astype(np.float64),
        noisy=np.where(outlier, rng.uniform(0, 0.3, outlier.shape),
                       rng.uniform(0.5, 1.0, outlier.shape)),
        uniform=np.ones(outlier.shape),
    )
    return gt, rel, weights


def pycolmap_solver():
    """`solve(edge_i, edge_j, rel, w, n) -> (rotations or None, seconds)`, or None if absent."""
    try:
        import pycolmap
    except ImportError:
        return None

    def solve(edge_i, edge_j, rel, w, n):
        rec = pycolmap.Reconstruction()
        rec.add_camera_with_trivial_rig(
            pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 500.0, 640, 480))
        for k in range(n):
            rec.add_image_with_trivial_frame(pycolmap.Image(name=str(k), camera_id=1,
                                                            image_id=k + 1))
        graph = pycolmap.PoseGraph()
        for m, (a, b) in enumerate(zip(edge_i, edge_j, strict=True)):
            e = pycolmap.PoseGraphEdge(pycolmap.Rigid3d(pycolmap.Rotation3d(rel[m]), np.zeros(3)))
            e.num_matches = int(1000 * w[m]) + 1
            graph.add_edge(int(a) + 1, int(b) + 1, e)
        opts = pycolmap.RotationEstimatorOptions()
        opts.random_seed = 0
        opts.reweighting = pycolmap.RotationAveragingReweighting.INLIER_MATCH_COUNT
        t = time.perf_counter()
        success = pycolmap.run_rotation_averaging(opts, graph, rec, [])
        dt = time.perf_counter() - t
        if not success:
            return None, dt
        try:  # images outside the kept component have no pose
            rot = np.stack([rec.image(k + 1).cam_from_world().rotation.matrix() for k in range(n)])
        except Exception:  # noqa: BLE001 - any missing pose is a failed graph
            return None, dt
        return rot, dt

    return solve


def shonan_solver():
    """gtsam Shonan averaging (edges of zero weight dropped), or None if gtsam is absent."""
    try:
        import gtsam
    except ImportError:
        return None

    def solve(edge_i, edge_j, rel, w, n):
        keep = w > 0
        meas = [gtsam.BinaryMeasurementRot3(int(b), int(a), gtsam.Rot3(r),
                                            gtsam.noiseModel.Isotropic.Sigma(3, 1 / np.sqrt(c)))
                for a, b, r, c in zip(edge_i[keep], edge_j[keep], rel[keep], w[keep],
                                      strict=True)]
        t = time.perf_counter()
        try:
            params = gtsam.ShonanAveragingParameters3(
                gtsam.LevenbergMarquardtParams.CeresDefaults(), "JACOBI")
            sh = gtsam.ShonanAveraging3(meas, params)
            vals, _ = sh.run(sh.initializeRandomly(), 3, 10)
            rot = np.stack([vals.atRot3(k).matrix().T for k in range(n)])
        except Exception:  # noqa: BLE001 - uncertified / disconnected: a failed graph
            return None, time.perf_counter() - t
        return rot, time.perf_counter() - t

    return solve


def numpy_loop_solver(num_iterations):
    """Tree + `num_iterations` weighted Lie-algebra steps in NumPy/SciPy (CAO, unbatched)."""
    def solve(edge_i, edge_j, rel, w, n):
        t = time.perf_counter()
        res = sparse_averaging.classical_robust_averaging_edges(
            edge_i, edge_j, rel, w, n, l1_iterations=0, robust=None,
            irls_iterations=num_iterations, tol=0.0)
        return (res.rotations if res.ok else None), time.perf_counter() - t
    return solve


def sparse_solver(robust):
    """Sparse CARA (tree + 10 CAO steps, CG) with an optional robust loss."""
    def solve(edge_i, edge_j, rel, w, n):
        t = time.perf_counter()
        rel32 = jnp.asarray(rel, jnp.float32)
        res = sparse_averaging.sparse_cara(edge_i, edge_j, rel32, w, n, num_iterations=10,
                                           robust=robust)
        rot = np.asarray(res.rotations)
        return (rot if bool(res.ok) else None), time.perf_counter() - t
    return solve


def classical_solver(edge_i, edge_j, rel, w, n):
    t = time.perf_counter()
    res = sparse_averaging.classical_robust_averaging_edges(edge_i, edge_j, rel, w, n)
    return (res.rotations if res.ok else None), time.perf_counter() - t


def summarise(pred, ok, gt):
    """Accumulates errors of `[S, N, 3, 3]` predictions; returns the summary dict."""
    acc = metrics.ErrorAccumulator()
    acc.add(np.asarray(metrics.rotation_errors_deg(jnp.asarray(pred), jnp.asarray(gt))), ok)
    return acc.summary()


def run_loop(solve, edge_i, edge_j, rel, w, gt, warmup=True):
    """Runs a per-graph solver over sets `[S, ...]`: summary and mean seconds per graph.

    The warm-up call compiles JAX solvers; it is skipped for slow host solvers of large graphs.
    """
    n = gt.shape[1]
    if warmup:
        solve(edge_i, edge_j, rel[0], w[0], n)
    preds, oks, times = [], [], []
    for s in range(rel.shape[0]):
        rot, dt = solve(edge_i, edge_j, rel[s], w[s], n)
        oks.append(rot is not None)
        preds.append(np.eye(3)[None].repeat(n, 0) if rot is None else rot)
        times.append(dt)
    return summarise(np.stack(preds), np.array(oks), gt), float(np.mean(times))


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=1000, help="image sets of N=7 per scenario")
    parser.add_argument("--external-sets", type=int, default=100,
                        help="sets of N=7 for the per-graph (loop and external) solvers")
    parser.add_argument("--sizes", type=int, nargs="*", default=[1000, 10000])
    parser.add_argument("--knn", type=int, default=7,
                        help="k of the k-NN graph (undirected degree ~1.4 k)")
    parser.add_argument("--shonan-max-n", type=int, default=1000,
                        help="skip Shonan above this N (it takes ~10 s per graph at N=1000)")
    parser.add_argument("--json", default="benchmarks/averaging.json")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    print(f"cpu cores: {os.cpu_count()}, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS')}, jax devices: {jax.devices()}")
    rng = np.random.default_rng(args.seed)
    externals = {"pycolmap": pycolmap_solver(), "gtsam-shonan": shonan_solver()}
    for name, solver in externals.items():
        if solver is None:
            print(f"{name} not installed: skipped")
    rows = []
    header = (f"{'N':>6} {'E':>6} {'noise':>5} {'outl':>5} {'weights':>8} {'solver':>22} "
              f"{'mean':>7} {'median':>7} {'acc10':>6} {'NS/NT':>9} {'ms/graph':>9}")
    print(header)

    def report(n, e, noise, frac, wname, solver, summary, seconds):
        row = dict(n=n, edges=e, noise_deg=noise, outliers=frac, weights=wname, solver=solver,
                   seconds_per_graph=seconds, **summary)
        rows.append(row)
        print(f"{n:>6} {e:>6} {noise:>5.1f} {frac:>5.2f} {wname:>8} {solver:>22} "
              f"{summary['mean']:>7.2f} {summary['median']:>7.2f} {summary['acc10']:>6.3f} "
              f"{summary['ns']:>4}/{summary['nt']:<4} {1e3 * seconds:>9.3f}", flush=True)

    # Dense image sets, N = 7.
    n = 7
    edge_i, edge_j = pairs.pair_indices(n)
    cara = jax.jit(averaging.cara)
    for noise, frac in SCENARIOS:
        gt, rel, weights = make_graphs(args.sets, n, edge_i, edge_j, noise, frac, rng)
        rel32 = jnp.asarray(rel, jnp.float32)
        sub = slice(0, args.external_sets)
        for wname in WEIGHTINGS:
            w32 = jnp.asarray(weights[wname], jnp.float32)
            jax.block_until_ready(cara(rel32, w32))  # compile / warm-up
            t = time.perf_counter()
            res = jax.block_until_ready(cara(rel32, w32))
            dt = (time.perf_counter() - t) / args.sets
            report(n, len(edge_i), noise, frac, wname, "cara (batched jit)",
                   summarise(res.rotations, res.ok, gt), dt)
            loops = {"numpy loop (tree+3 LS)": numpy_loop_solver(3),
                     "classical L1+IRLS-GM": classical_solver, **externals}
            for name, solver in loops.items():
                if solver is not None:
                    report(n, len(edge_i), noise, frac, wname, name,
                           *run_loop(solver, edge_i, edge_j, rel[sub], weights[wname][sub],
                                     gt[sub]))

    # Large scenes on k-NN graphs.
    for n in args.sizes:
        edge_i, edge_j = knn_edges(n, args.knn, rng)
        scenarios = SCENARIOS[:2] if n <= 1000 else SCENARIOS[1:2]
        for noise, frac in scenarios:
            gt, rel, weights = make_graphs(1, n, edge_i, edge_j, noise, frac, rng)
            for wname in WEIGHTINGS if n <= 1000 else ("oracle", "noisy"):
                w = weights[wname]

                loops = {"sparse cara (CG)": sparse_solver(None),
                         "sparse cara (CG, GM)": sparse_solver("gm"), "numpy loop (tree+10 LS)":
                         numpy_loop_solver(10), "classical L1+IRLS-GM": classical_solver,
                         **externals}
                if n > args.shonan_max_n or wname != "oracle":
                    loops.pop("gtsam-shonan")
                if wname == "oracle":
                    loops.pop("sparse cara (CG, GM)")
                if n > 1000:
                    loops.pop("classical L1+IRLS-GM")
                for name, solver in loops.items():
                    if solver is not None:
                        report(n, len(edge_i), noise, frac, wname, name,
                               *run_loop(solver, edge_i, edge_j, rel, w, gt,
                                         warmup=name.startswith("sparse cara")))

    with open(args.json, "w") as f:
        json.dump(dict(cpu_cores=os.cpu_count(), rows=rows), f, indent=1)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
