"""Rotation-averaging benchmark on SfM-like view graphs: accuracy, time, peak memory, failures.

Graphs: cameras at uniform random positions in the unit cube, each joined to its k
nearest neighbours (k set for about `--edges-per-camera` E/N, real scenes have 10-80),
uniform random ground-truth rotations, measurements `exp(n) R_j R_i^T` with n ~ N(0,
s^2 I_3) (s = the noise, per axis). Outlier scenarios (`SCENARIOS`): uniform random
rotations on 10 / 30 / 50 % of the edges; noise 1 and 5 deg; "bad cameras" (2 % of the
cameras with every edge random, on top of 10 %); "repeated" structure (20 % of the
edges off by the same 180 deg turn about y, on top of 5 %). Every solver gets uniform
weights: nothing tells it which edges are wrong.

Real graphs ("7scenes", "hololens": `earnet_jax.evaluation.view_graph`): SIFT two-view
rotations between the frames of the 7-Scenes and HoloLens samples (`--data-root`), each
frame paired with its next frames and a few far ones, with the real outliers of
RANSAC and the poses as ground truth; built once per run into a temporary folder (a
few minutes on two cores), one graph per row.

Solvers (`SOLVERS`): the robust sparse CARA (`sparse_cara(weighting="uniform",
robust="gm")`: cycle-consistency tree, IRLS-L1, the graduated GM steps, alpha
20 -> 10 deg and on until the steps settle; "robust_fixed": 3 GM steps at 5 deg, the
defaults before the graduated schedule; "robust10": 10 GM steps at 5 deg; "cauchy":
Cauchy, graduated),
the sparse CARA from the CAI tree with GM and without a robust loss (the paper's CAO,
10 steps), the classical Chatterjee-Govindu L1 + IRLS-GM (NumPy/SciPy), pycolmap's
rotation averaging and gtsam's Shonan averaging when installed (`pip install
pycolmap gtsam`; skipped otherwise; Shonan on one graph at 10 %, up to
`--shonan-max-n`); then the dense batched `cara` on image sets of N = 7 with and
without the robust start. The default rows are `default_jobs`; `--sizes` runs every
combination of sizes, `--edges-per-camera`, `--scenarios` and `--solvers` instead.

Measured: errors per camera (degrees, after chordal alignment) pooled over the seeds:
mean, median, acc10 (fraction under 10 deg); fail = runs that raised, returned
non-finite rotations, ok False or (pycolmap) no pose for some camera, out of the runs;
ms = wall time of one solve (the JAX solvers after a warm-up call on the same graph,
so compilation is excluded; median of `--repeats`; host solvers: one call); cold ms =
the JAX solvers' first call of the row (compilation included); peak MB =
the solver's process's peak resident memory above its resident memory just before the
solve (Linux VmHWM, reset through /proc/self/clear_refs; graph in memory before,
compilation and XLA buffers included). Each row runs in its own worker process; the
checks against pycolmap time the two solvers call by call, alternately, in one more
process per graph (`paired_speed`: the machine's speed drifts between processes). The
load average is printed with the table: the machine may be shared. `--phases` times
the parts of the robust solve and the info lines give its CG iterations.

    python benchmarks/averaging.py                                   # a few minutes
    python benchmarks/averaging.py --sizes 100000 --scenarios random10 --phases
    python benchmarks/averaging.py --sizes 1000 --edges-per-camera 10 40 80 \\
        --solvers robust classical pycolmap
"""

import argparse
import json
import os
import pathlib
import sys
import tempfile
import time

# Read when pycolmap / gtsam load (lazily, below): one OpenMP thread per solver keeps
# their timings stable on a shared machine; glog level 2 silences per-call logs.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("GLOG_minloglevel", "2")

import common  # puts the checkout on sys.path
import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

# name: (noise deg, random outlier fraction, bad camera fraction, repeated-structure fraction)
SCENARIOS = {
    "random10": (2.0, 0.1, 0.0, 0.0),
    "random30": (2.0, 0.3, 0.0, 0.0),
    "random50": (2.0, 0.5, 0.0, 0.0),
    "noise1": (1.0, 0.1, 0.0, 0.0),
    "noise5": (5.0, 0.1, 0.0, 0.0),
    "badcams": (2.0, 0.1, 0.02, 0.0),
    "repeated": (2.0, 0.05, 0.0, 0.2),
}
LARGE_SCENARIOS = ("random10", "random30")  # the default scenarios above 1000 cameras
# Alternating calls of `paired_speed`, at least: the per-round ratios scatter on a shared
# machine (20 rounds take ~8 s at N = 1000).
PAIRED_ROUNDS = 20
# Real view graphs (`view_graph.REAL_GRAPHS`): one graph each, sizes their own.
REAL_SCENARIOS = ("7scenes", "hololens")
# The turn of the repeated-structure outliers: the other side of a symmetric building.
REPEATED_TURN = Rotation.from_rotvec([0.0, np.pi, 0.0]).as_matrix()
# solver key: table name
SOLVERS = {
    "robust": "robust sparse CARA (GM)",
    "robust_fixed": "robust sparse CARA (GM, fixed T=3, 5 deg)",
    "robust10": "robust sparse CARA (GM, fixed T=10, 5 deg)",
    "cauchy": "robust sparse CARA (Cauchy)",
    "tree_gm": "sparse CARA (CAI tree, GM)",
    "plain": "sparse CARA (CAI tree, L2)",
    "classical": "classical L1+IRLS-GM (NumPy)",
    "pycolmap": "pycolmap rotation averaging",
    "shonan": "gtsam Shonan",
}
JAX_SOLVERS = ("robust", "robust_fixed", "robust10", "cauchy", "tree_gm", "plain")
# E/N of a k-NN graph of uniform points is about this fraction of k (mutual neighbours).
_EDGES_PER_K = 0.58


def knn_edges(num_images, k, rng):
    """Undirected k-NN edges (i < j) of random points in the unit cube. `[E], [E]`."""
    points = rng.uniform(size=(num_images, 3))
    _, nb = cKDTree(points).query(points, k + 1)
    e = np.sort(np.stack([np.repeat(np.arange(num_images), k), nb[:, 1:].ravel()], 1), 1)
    e = np.unique(e, axis=0)
    return e[:, 0].astype(np.int32), e[:, 1].astype(np.int32)


def make_graph(num_images, edges_per_camera, scenario, seed, graph_seed=0):
    """`(edge_i, edge_j, ground truth [N, 3, 3], measurements [E, 3, 3])` of a scenario.

    The view graph depends on (num_images, edges_per_camera, graph_seed) only, so that
    the seeds of a row vary rotations, noise and outliers on one graph (and the JAX
    solvers compile once per row).
    """
    noise_deg, random_frac, bad_frac, repeated_frac = SCENARIOS[scenario]
    k = max(2, round(edges_per_camera / _EDGES_PER_K))
    edge_i, edge_j = knn_edges(num_images, k, np.random.default_rng([graph_seed, num_images, k]))
    rng = np.random.default_rng([graph_seed, num_images, k, seed, list(SCENARIOS).index(scenario)])
    gt = Rotation.random(num_images, random_state=rng).as_matrix()
    noise = Rotation.from_rotvec(rng.normal(0, np.radians(noise_deg), (len(edge_i), 3)))
    rel = noise.as_matrix() @ gt[edge_j] @ np.swapaxes(gt[edge_i], -1, -2)
    bad_cameras = rng.permutation(num_images)[:round(bad_frac * num_images)]
    wrong = np.isin(edge_i, bad_cameras) | np.isin(edge_j, bad_cameras)
    wrong |= rng.uniform(size=len(edge_i)) < random_frac
    rel[wrong] = Rotation.random(int(wrong.sum()), random_state=rng).as_matrix()
    repeated = ~wrong & (rng.uniform(size=len(edge_i)) < repeated_frac / (1 - random_frac))
    rel[repeated] = REPEATED_TURN @ rel[repeated]
    return edge_i, edge_j, gt, rel


def real_graph(scenario, cache_dir):
    """`(edge_i, edge_j, ground truth, measurements)` of a real graph (REAL_SCENARIOS),
    from the run's cache (`build_real_graphs`)."""
    from earnet_jax.evaluation import view_graph

    g = view_graph.ViewGraph.load(pathlib.Path(cache_dir) / f"{scenario}.npz")
    return g.edge_i, g.edge_j, g.ground_truth, g.rotations


def build_real_graphs(scenarios, data_root, cache_dir):
    """Builds the real graphs of `scenarios` into cache_dir (one .npz each); returns those
    built and prints what each holds (those whose data is missing are skipped)."""
    from earnet_jax.evaluation import view_graph

    built = []
    for key in scenarios:
        folder = pathlib.Path(data_root) / view_graph.REAL_GRAPHS[key][0]
        if not folder.is_dir():
            print(f"{folder} not found: real graph {key} skipped")
            continue
        start = time.perf_counter()
        graph = view_graph.benchmark_graph(key, data_root, processes=os.cpu_count() or 1)
        graph.save(pathlib.Path(cache_dir) / f"{key}.npz")
        print(f"real graph {key}: built in {time.perf_counter() - start:.0f} s: "
              + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                          for k, v in graph.stats.items()), flush=True)
        built.append(key)
    return built


def sparse_solver(key):
    """`solve(edge_i, edge_j, rel, n) -> (rotations or None, info dict)` for a JAX row:
    float32 measurements from numpy, as a user holds them."""
    from earnet_jax.averaging import sparse as sparse_averaging

    kwargs = dict(robust=dict(robust="gm"),
                  robust_fixed=dict(robust="gm", robust_schedule="fixed"),
                  robust10=dict(robust="gm", robust_schedule="fixed", num_iterations=10),
                  cauchy=dict(robust="cauchy"),
                  tree_gm=dict(robust="gm", robust_start=False, num_iterations=10),
                  plain=dict(num_iterations=10))[key]

    def solve(edge_i, edge_j, rel, n):
        res, info = sparse_averaging.sparse_cara(
            edge_i, edge_j, np.asarray(rel, np.float32), np.ones(len(edge_i), np.float32), n,
            weighting="uniform", return_info=True, **kwargs)
        rotations = np.asarray(res.rotations, np.float64)
        return (rotations if bool(res.ok) else None), info._asdict()

    return solve


def classical_solver(edge_i, edge_j, rel, n):
    from earnet_jax.averaging import sparse as sparse_averaging

    res = sparse_averaging.classical_robust_averaging_edges(edge_i, edge_j, rel,
                                                            np.ones(len(edge_i)), n)
    return (res.rotations if res.ok else None), {}


def pycolmap_solver():
    """pycolmap's rotation averaging (spanning tree, L1, IRLS-GM), or None if absent."""
    try:
        import pycolmap
    except ImportError:
        return None

    def solve(edge_i, edge_j, rel, n):
        rec = pycolmap.Reconstruction()
        rec.add_camera_with_trivial_rig(
            pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 500.0, 640, 480))
        for k in range(n):
            rec.add_image_with_trivial_frame(pycolmap.Image(name=str(k), camera_id=1,
                                                            image_id=k + 1))
        graph = pycolmap.PoseGraph()
        for m, (a, b) in enumerate(zip(edge_i, edge_j, strict=True)):
            e = pycolmap.PoseGraphEdge(pycolmap.Rigid3d(pycolmap.Rotation3d(rel[m]), np.zeros(3)))
            e.num_matches = 1001  # uniform: every edge the same weight
            graph.add_edge(int(a) + 1, int(b) + 1, e)
        opts = pycolmap.RotationEstimatorOptions()
        opts.random_seed = 0
        if not pycolmap.run_rotation_averaging(opts, graph, rec, []):
            return None, {}
        try:  # images outside the kept component have no pose
            rot = np.stack([rec.image(k + 1).cam_from_world().rotation.matrix() for k in range(n)])
        except Exception:  # noqa: BLE001 - any missing pose is a failed graph
            return None, {}
        return rot, {}

    return solve


def shonan_solver():
    """gtsam Shonan averaging (certified up to rank 10), or None if gtsam is absent."""
    try:
        import gtsam
    except ImportError:
        return None

    def solve(edge_i, edge_j, rel, n):
        noise = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
        meas = [gtsam.BinaryMeasurementRot3(int(b), int(a), gtsam.Rot3(r), noise)
                for a, b, r in zip(edge_i, edge_j, rel, strict=True)]
        params = gtsam.ShonanAveragingParameters3(
            gtsam.LevenbergMarquardtParams.CeresDefaults(), "JACOBI")
        sh = gtsam.ShonanAveraging3(meas, params)
        try:
            vals, _ = sh.run(sh.initializeRandomly(), 3, 10)
        except Exception:  # noqa: BLE001 - not certified by rank 10: a failed graph
            return None, {}
        return np.stack([vals.atRot3(k).matrix().T for k in range(n)]), {}

    return solve


def errors_deg(pred, gt):
    """Per-camera error after chordal alignment (scipy). `[N, 3, 3] x 2 -> [N]`."""
    s = Rotation.from_matrix(np.swapaxes(pred, -1, -2) @ gt).mean().as_matrix()
    return Rotation.from_matrix(np.swapaxes(pred @ s, -1, -2) @ gt).magnitude() * 180 / np.pi


def _status_kb(field):
    """A `kB` field of /proc/self/status (VmRSS, VmHWM), or None off Linux."""
    try:
        for line in pathlib.Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def _reset_peak_rss():
    """Sets VmHWM to the current RSS (Linux >= 4.0); False where that is not possible."""
    try:
        pathlib.Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def phases(edge_i, edge_j, rel, n):
    """Seconds of each part of the robust sparse CARA's default solve (as `sparse_cara`
    runs them, warm, but each part its own call): triangles and their scores, the tree
    and the band order, the L1 steps, the graduated GM steps."""
    import jax
    import jax.numpy as jnp

    from earnet_jax.averaging import laplacian, robust, sparse
    from earnet_jax.averaging.options import CaraOptions

    options = CaraOptions(weighting="uniform", robust="gm")
    rel32 = jnp.asarray(rel, jnp.float32)
    ones = np.ones(len(edge_i), np.float32)
    ei, ej = jnp.asarray(edge_i), jnp.asarray(edge_j)
    times = {}
    for _ in range(2):  # the first pass compiles
        start = time.perf_counter()
        scores, _ = robust.cycle_consistency(rel32, edge_i, edge_j, n, options.robust_alpha_deg)
        times["cycles_s"] = time.perf_counter() - start
        start = time.perf_counter()
        tree = sparse.SpanningTree(edge_i, edge_j, robust.tree_weights(ones, scores), n)
        band = laplacian.band_order(edge_i, edge_j, n)
        init = jax.block_until_ready(tree.start(rel32))
        times["tree_s"] = time.perf_counter() - start
        start = time.perf_counter()
        init, _, _ = jax.block_until_ready(sparse.l1_stage(ei, ej, rel32, jnp.asarray(ones), init,
                                                           options, num_images=n, band=band))
        times["l1_s"] = time.perf_counter() - start
        start = time.perf_counter()
        jax.block_until_ready(sparse.graduated_steps(
            ei, ej, rel32, jnp.asarray(ones), init, options.robust_alpha_start_deg,
            sparse.ROBUST_CG_TOL, options, n, band=band)[0])
        times["t_steps_s"] = time.perf_counter() - start
    return times


def load_graph(n, epc, scenario, seed, args):
    """`(edge_i, edge_j, ground truth, measurements, N)` of a row's graph."""
    if scenario in REAL_SCENARIOS:
        edge_i, edge_j, gt, rel = real_graph(scenario, args.real_cache)
    else:
        edge_i, edge_j, gt, rel = make_graph(n, epc, scenario, seed, args.seed)
    return edge_i, edge_j, gt, rel, len(gt)


def paired_speed(args):
    """The robust sparse CARA and pycolmap timed call by call, alternately, on a row's
    first graph: prints one JSON line (medians of `--repeats` calls each, and the median
    of the per-round ratios). The shared machine's speed drifts by tens of percent
    between the rows' worker processes; calls made side by side share its state."""
    edge_i, edge_j, _, rel, n = load_graph(args.worker_n, args.worker_epc,
                                           args.worker_scenario, 0, args)
    ours, theirs = sparse_solver("robust"), pycolmap_solver()
    ours(edge_i, edge_j, rel, n)  # compiles
    theirs(edge_i, edge_j, rel, n)
    times = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        ours(edge_i, edge_j, rel, n)
        middle = time.perf_counter()
        theirs(edge_i, edge_j, rel, n)
        times.append((middle - start, time.perf_counter() - middle))
    ours_s, theirs_s = np.array(times).T
    print(json.dumps(dict(n=n, edges_per_camera=len(edge_i) / n, scenario=args.worker_scenario,
                          ms=1e3 * float(np.median(ours_s)),
                          pycolmap_ms=1e3 * float(np.median(theirs_s)),
                          speedup=float(np.median(theirs_s / ours_s)), rounds=args.repeats)))


def worker(args):
    """One solver on one (size, E/N, scenario), every seed: prints one JSON row."""
    n, epc, scenario, key = args.worker_n, args.worker_epc, args.worker_scenario, args.worker
    if key in JAX_SOLVERS:
        solve = sparse_solver(key)
    else:
        solve = dict(classical=classical_solver, pycolmap=pycolmap_solver(),
                     shonan=shonan_solver())[key]
    errors, fails, times, peaks, infos, cold = [], 0, [], [], [], []
    real = scenario in REAL_SCENARIOS
    for seed in range(1 if real else args.seeds):
        edge_i, edge_j, gt, rel, n = load_graph(n, epc, scenario, seed, args)
        rss_before = _status_kb("VmRSS")
        measured = _reset_peak_rss()
        try:
            if key in JAX_SOLVERS:
                start = time.perf_counter()
                solve(edge_i, edge_j, rel, n)  # warm-up: compiles (on the first graph)
                cold.append(time.perf_counter() - start)
                runs = []
                for _ in range(args.repeats):
                    start = time.perf_counter()
                    rot, info = solve(edge_i, edge_j, rel, n)
                    runs.append(time.perf_counter() - start)
                seconds = float(np.median(runs))
            else:
                start = time.perf_counter()
                rot, info = solve(edge_i, edge_j, rel, n)
                seconds = time.perf_counter() - start
        except Exception as error:  # noqa: BLE001 - a solver that raises has failed
            print(f"{key} raised on {scenario} seed {seed}: {error!r}", file=sys.stderr)
            rot, info, seconds = None, {}, float("nan")
        if measured and rss_before is not None:
            peaks.append((_status_kb("VmHWM") - rss_before) / 1024)
        times.append(seconds)
        infos.append(info)
        if rot is None or not np.all(np.isfinite(rot)):
            fails += 1
        else:
            errors.append(errors_deg(rot, gt))
        if args.phases and key == "robust" and seed == 0:
            phase_times = phases(edge_i, edge_j, rel, n)
    err = np.concatenate(errors) if errors else np.array([np.nan])
    info = {k: float(np.mean([i[k] for i in infos if k in i])) for k in (infos[0] or {})}
    if args.phases and key == "robust":
        info.update(phase_times)
    print(json.dumps(dict(
        n=n, edges=len(edge_i), edges_per_camera=len(edge_i) / n, scenario=scenario,
        solver=SOLVERS[key], key=key, mean=float(np.mean(err)), median=float(np.median(err)),
        acc10=float(np.mean(err < 10)), fails=fails, runs=1 if real else args.seeds,
        ms=1e3 * float(np.nanmean(times)), cold_ms=1e3 * cold[0] if cold else None,
        peak_mb=float(np.max(peaks)) if peaks else None,
        info=info)))


def dense_rows(args):
    """The batched dense cara on `--dense-sets` image sets of N = 7 (in this process)."""
    import jax
    import jax.numpy as jnp

    from earnet_jax import view_pairs as pairs
    from earnet_jax.averaging import dense as averaging

    n = 7
    edge_i, edge_j = pairs.pair_indices(n)
    rows = []
    for scenario in ("random10", "random30"):
        noise_deg, frac, _, _ = SCENARIOS[scenario]
        rng = np.random.default_rng(args.seed)
        gt = Rotation.random(args.dense_sets * n, random_state=rng).as_matrix()
        gt = gt.reshape(args.dense_sets, n, 3, 3)
        rel = gt[:, edge_j] @ np.swapaxes(gt[:, edge_i], -1, -2)
        noise = Rotation.from_rotvec(rng.normal(0, np.radians(noise_deg), (rel.size // 9, 3)))
        rel = noise.as_matrix().reshape(rel.shape) @ rel
        wrong = rng.uniform(size=rel.shape[:2]) < frac
        rel[wrong] = Rotation.random(int(wrong.sum()), random_state=rng).as_matrix()
        rel32 = jnp.asarray(rel, jnp.float32)
        ones = jnp.ones(rel.shape[:2], jnp.float32)
        for name, kwargs in (("dense cara (GM, robust start)", dict(robust_start=True)),
                             ("dense cara (GM, CAI tree)", {})):
            def solve(rel32=rel32, ones=ones, kwargs=kwargs):
                return jax.block_until_ready(averaging.cara(
                    rel32, ones, weighting="uniform", robust="gm", num_iterations=10, **kwargs))

            solve()  # warm-up: compiles
            start = time.perf_counter()
            res = solve()
            seconds = (time.perf_counter() - start) / args.dense_sets
            ok = np.asarray(res.ok)
            err = np.concatenate([errors_deg(np.asarray(res.rotations[s], np.float64), gt[s])
                                  for s in np.flatnonzero(ok)] or [np.array([np.nan])])
            rows.append(dict(n=n, edges=len(edge_i), edges_per_camera=len(edge_i) / n,
                             scenario=scenario, solver=name, key="dense", mean=float(err.mean()),
                             median=float(np.median(err)), acc10=float(np.mean(err < 10)),
                             fails=int((~ok).sum()), runs=args.dense_sets, ms=1e3 * seconds,
                             peak_mb=None, info={}))
    return rows


def format_row(row):
    peak = "-" if row["peak_mb"] is None else f"{row['peak_mb']:.0f}"
    cold = "-" if row.get("cold_ms") is None else f"{row['cold_ms']:.0f}"
    return (f"| {row['n']} | {row['edges_per_camera']:.1f} | {row['scenario']} | {row['solver']} "
            f"| {row['mean']:.2f} | {row['median']:.2f} | {row['acc10']:.3f} "
            f"| {row['fails']}/{row['runs']} | {row['ms']:.1f} | {cold} | {peak} |")


def checks(rows):
    """The issue's targets at N = 1000, 10 % and 30 %: robust sparse CARA's median at most
    1.1x the classical's, and at least 5x faster; lines of text."""
    lines = []
    for epc, scenario in sorted({(r["edges_per_camera"], r["scenario"]) for r in rows
                                 if r["n"] == 1000 and r["scenario"] in LARGE_SCENARIOS}):
        pick = {r["key"]: r for r in rows if r["n"] == 1000 and r["scenario"] == scenario
                and r["edges_per_camera"] == epc and r["key"] in ("robust", "classical")}
        if len(pick) < 2:
            continue
        ours, ref = pick["robust"], pick["classical"]
        ratio, speedup = ours["median"] / ref["median"], ref["ms"] / ours["ms"]
        verdict = "PASS" if ratio <= 1.1 and speedup >= 5 else "FAIL"
        lines.append(f"check N=1000 {scenario} E/N={ours['edges_per_camera']:.1f}: robust sparse "
                     f"CARA median {ours['median']:.2f} deg = {ratio:.2f}x classical "
                     f"{ref['median']:.2f}, {speedup:.1f}x faster ({ours['ms']:.0f} vs "
                     f"{ref['ms']:.0f} ms): {verdict}")
    return lines


def pycolmap_pairs(rows):
    """The rows `pycolmap_checks` compares: `{scenario: (ours, pycolmap)}`, on the real
    graphs and at N = 1000, E/N 10, 10 and 30 %."""
    pairs = {}
    for scenario in (*REAL_SCENARIOS, *LARGE_SCENARIOS):
        pick = {r["key"]: r for r in rows if r["scenario"] == scenario
                and (scenario in REAL_SCENARIOS
                     or (r["n"] == 1000 and round(r["edges_per_camera"]) == 10))
                and r["key"] in ("robust", "pycolmap")}
        if len(pick) == 2:
            pairs[scenario] = (pick["robust"], pick["pycolmap"])
    return pairs


def pycolmap_checks(rows, paired):
    """The targets against pycolmap (`pycolmap_pairs`): the robust sparse CARA's median
    at most pycolmap's, and at least 5x faster in the alternating calls of `paired`
    (`{scenario: paired_speed's row}`; the rows' own times are printed beside it)."""
    lines = []
    for scenario, (ours, ref) in pycolmap_pairs(rows).items():
        side = paired[scenario]
        median_ok = ours["median"] <= ref["median"] or np.isnan(ref["median"])
        lines.append(f"check vs pycolmap N={ours['n']} {scenario}: robust sparse CARA median "
                     f"{ours['median']:.2f} deg vs {ref['median']:.2f} "
                     f"({'PASS' if median_ok else 'FAIL'}), {side['speedup']:.1f}x faster in "
                     f"{side['rounds']} alternating calls ({side['ms']:.0f} vs "
                     f"{side['pycolmap_ms']:.0f} ms: {'PASS' if side['speedup'] >= 5 else 'FAIL'}"
                     f"; the rows: {ref['ms'] / ours['ms']:.1f}x)")
    return lines


def default_jobs():
    """The default run: `(n, E/N, scenario, solver)`. N = 1000 at E/N = 10 with every
    scenario (Cauchy on four, the CAI-tree rows, which fail everywhere, on one); N =
    1000 at E/N = 4 (k = 7: the graph of the first version of this benchmark) and N =
    10 000 at E/N = 10 at 10 and 30 %."""
    jobs = [(1000, 10.0, sc, key) for key in ("robust", "classical", "pycolmap", "shonan")
            for sc in SCENARIOS]
    jobs += [(1000, 10.0, sc, "cauchy") for sc in ("random10", "random30", "random50", "noise5")]
    jobs += [(1000, 10.0, "random10", key) for key in ("tree_gm", "plain")]
    jobs += [(1000, 10.0, sc, "robust_fixed") for sc in LARGE_SCENARIOS]
    jobs += [(0, 0.0, sc, key) for sc in REAL_SCENARIOS
             for key in ("robust", "robust_fixed", "classical", "pycolmap")]
    jobs += [(1000, 4.0, sc, key) for key in ("robust", "classical", "pycolmap")
             for sc in LARGE_SCENARIOS]
    jobs += [(10000, 10.0, sc, key) for key in ("robust", "pycolmap") for sc in LARGE_SCENARIOS]
    return jobs


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="*",
                        help="with --edges-per-camera, --scenarios and --solvers: every "
                             "combination (default: `default_jobs`)")
    parser.add_argument("--edges-per-camera", type=float, nargs="*", default=[10.0])
    parser.add_argument("--scenarios", nargs="*", choices=(*SCENARIOS, *REAL_SCENARIOS),
                        default=list(LARGE_SCENARIOS))
    parser.add_argument("--solvers", nargs="*", choices=tuple(SOLVERS), default=["robust"])
    parser.add_argument("--classical-max-n", type=int, default=1000)
    parser.add_argument("--shonan-max-n", type=int, default=1000)
    parser.add_argument("--seeds", type=int, default=2, help="graphs per row")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls of JAX solvers")
    parser.add_argument("--phases", action="store_true",
                        help="time the parts of the robust sparse CARA (first graph)")
    parser.add_argument("--dense-sets", type=int, default=500,
                        help="image sets of N = 7 for the dense cara (0: skip)")
    parser.add_argument("--json", default="benchmarks/averaging.json")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data-root", default=str(common.ROOT.parent / "shared" / "data"),
                        help="folder of the 7scenes-sample and hololens-sample frames")
    for name, kind in (("worker", str), ("worker-n", int), ("worker-epc", float),
                       ("worker-scenario", str), ("real-cache", str)):
        parser.add_argument(f"--{name}", type=kind, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker == "paired":
        return paired_speed(args)
    if args.worker:
        return worker(args)

    print(f"cpu: {common.cpu_name()}, {os.cpu_count()} cores, OMP_NUM_THREADS="
          f"{os.environ.get('OMP_NUM_THREADS')}, load average {os.getloadavg()}")
    missing = [name for name, solver in (("pycolmap", pycolmap_solver),
                                         ("shonan", shonan_solver)) if solver() is None]
    for name in missing:
        print(f"{name} not installed: skipped")
    jobs = default_jobs() if args.sizes is None else [
        (n, epc, sc, key) for n in args.sizes for epc in args.edges_per_camera
        for key in args.solvers for sc in args.scenarios]
    # A real graph's row does not depend on the size or E/N asked for: once each.
    jobs = list(dict.fromkeys((0, 0.0, sc, key) if sc in REAL_SCENARIOS else (n, epc, sc, key)
                              for n, epc, sc, key in jobs))
    cache = tempfile.TemporaryDirectory(prefix="earnet_view_graphs_")
    real = build_real_graphs(sorted({sc for _, _, sc, _ in jobs if sc in REAL_SCENARIOS},
                                    key=REAL_SCENARIOS.index), args.data_root, cache.name)
    print("| N | E/N | scenario | solver | mean | median | acc10 | fail | ms | cold ms | peak MB |"
          "\n|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|")
    rows = []
    for n, epc, scenario, key in jobs:
        # Shonan takes tens of seconds per graph at N = 1000 (and fails with outliers):
        # one graph at 10 %.
        if scenario in REAL_SCENARIOS and scenario not in real:
            continue
        if (key in missing or (key == "classical" and n > args.classical_max_n)
                or (key == "shonan" and (n > args.shonan_max_n or scenario != "random10"))):
            continue
        argv = [f"--worker-n={n}", f"--worker-epc={epc}", f"--worker-scenario={scenario}",
                f"--seeds={1 if key == 'shonan' else args.seeds}", f"--repeats={args.repeats}",
                f"--seed={args.seed}", f"--real-cache={cache.name}",
                *(["--phases"] if args.phases else [])]
        row = common.run_worker(__file__, key, argv)
        rows.append(row)
        print(format_row(row), flush=True)
    if args.dense_sets:
        for row in dense_rows(args):
            rows.append(row)
            print(format_row(row), flush=True)
    paired = {}
    for scenario, (ours, _) in pycolmap_pairs(rows).items():
        paired[scenario] = common.run_worker(__file__, "paired", [
            f"--worker-n={ours['n']}", "--worker-epc=10",  # the E/N pycolmap_pairs compares
            f"--worker-scenario={scenario}", f"--repeats={max(args.repeats, PAIRED_ROUNDS)}",
            f"--seed={args.seed}", f"--real-cache={cache.name}"])
    cache.cleanup()
    for line in checks(rows) + pycolmap_checks(rows, paired):
        print(line)
    for row in rows:
        if row["info"]:
            print(f"{row['n']} E/N {row['edges_per_camera']:.1f} {row['scenario']} "
                  f"{row['solver']}: " + ", ".join(
                      f"{k} {v:.2f}" if k.endswith("_s") else f"{k} {v:.0f}"
                      for k, v in row["info"].items()))
    print(f"load average {os.getloadavg()}")
    with open(args.json, "w") as f:
        json.dump(dict(cpu=common.cpu_name(), cores=os.cpu_count(), rows=rows, paired=paired), f,
                  indent=1)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
