"""The robust start and robust solve against independent references: brute-force triangles,
scipy sparse solves, scipy minimisation of the Geman-McClure objective, the NumPy
Chatterjee-Govindu averager, and known-truth graphs with outliers (one whose spanning
tree must cross them)."""

import jax
import jax.numpy as jnp
import jax.test_util
import numpy as np
import pytest
import scipy.optimize
import scipy.sparse
import scipy.sparse.linalg
from scipy.spatial.transform import Rotation

from earnet_jax import geometry
from earnet_jax import view_pairs as pairs
from earnet_jax.averaging import dense as averaging
from earnet_jax.averaging import laplacian, robust
from earnet_jax.averaging import sparse as sparse_averaging
from tests.test_sparse_averaging import _knn_edges


def _graph(seed, n, k, noise_deg, outlier_frac):
    """k-NN graph with ground truth `[N, 3, 3]`, measurements `[E, 3, 3]` (rotvec noise
    N(0, s^2 I), a random fraction replaced by uniform random rotations), outlier mask."""
    rng = np.random.default_rng(seed)
    i, j = _knn_edges(rng.uniform(size=(n, 3)), k)
    gt = Rotation.random(n, random_state=rng).as_matrix()
    rel = _measure(gt, i, j, rng, noise_deg)
    outlier = rng.permutation(len(i)) < round(outlier_frac * len(i))
    rel[outlier] = Rotation.random(int(outlier.sum()), random_state=rng).as_matrix()
    return i, j, gt, rel, outlier


def _measure(gt, edge_i, edge_j, rng, noise_deg):
    rel = gt[edge_j] @ np.swapaxes(gt[edge_i], -1, -2)
    noise = Rotation.from_rotvec(rng.normal(0, np.radians(noise_deg), (len(edge_i), 3)))
    return noise.as_matrix() @ rel


def _errors_deg(pred, gt):
    """Per-camera error after chordal alignment, via scipy. `[N, 3, 3] x 2 -> [N]`."""
    pred = np.asarray(pred, np.float64)
    s = Rotation.from_matrix(np.swapaxes(pred, -1, -2) @ gt).mean().as_matrix()
    return Rotation.from_matrix(np.swapaxes(pred @ s, -1, -2) @ gt).magnitude() * 180 / np.pi


def _robust(i, j, rel, n, **kw):
    """sparse_cara with uniform weights and its default robust solve for GM."""
    return sparse_averaging.sparse_cara(i, j, jnp.asarray(rel, jnp.float32), np.ones(len(i)), n,
                                        weighting="uniform", robust="gm", **kw)


@pytest.mark.parametrize("table", [True, False])
def test_triangles_match_brute_force(table, monkeypatch):
    if not table:  # the binary search of graphs too large for the table
        monkeypatch.setattr(robust, "_TABLE_MAX_ENTRIES", 0)
    rng = np.random.default_rng(0)
    n = 70
    i, j = _knn_edges(rng.uniform(size=(n, 3)), 7)
    tri = robust.triangles(i, j, n)
    edges, flips = tri.edges(), tri.reversed[tri.slots]
    neighbours = [set() for _ in range(n)]
    for a, b in zip(i, j, strict=True):
        neighbours[a].add(b)
        neighbours[b].add(a)
    brute = {frozenset((a, b, c)) for a in range(n) for b in neighbours[a]
             for c in neighbours[a] & neighbours[b]}
    # Each row is (u->v, u->w, v->w) once the flipped edges are reversed.
    ends = np.stack([np.where(flips, j[edges], i[edges]), np.where(flips, i[edges], j[edges])], -1)
    np.testing.assert_array_equal(ends[:, 0, 0], ends[:, 1, 0])  # u
    np.testing.assert_array_equal(ends[:, 0, 1], ends[:, 2, 0])  # v
    np.testing.assert_array_equal(ends[:, 1, 1], ends[:, 2, 1])  # w
    found = {frozenset(t) for t in ends.reshape(-1, 6)}
    assert len(found) == len(edges) and found == brute
    # With few out-edges per vertex only some triangles open, none twice.
    capped = robust.triangles(i, j, n, max_out_degree=2).edges()
    assert 0 < len(capped) < len(edges)
    assert {frozenset(np.r_[i[t], j[t]]) for t in capped} <= brute


def test_cycle_consistency_scores_match_scipy():
    n = 60
    i, j, gt, rel, outlier = _graph(1, n, 7, 1.0, 0.2)
    scores, count = robust.cycle_consistency(rel, i, j, n, alpha_deg=5.0)
    # Independently: every triangle (a, b, c) by brute force, its cycle angle by scipy.
    edge = {}
    for e, (a, b) in enumerate(zip(i, j, strict=True)):
        edge[a, b], edge[b, a] = e, e
    neighbours = [{b for (a, b) in edge if a == v} for v in range(n)]

    def r(a, b):  # R_b R_a^T as measured
        e = edge[a, b]
        return rel[e] if i[e] == a else rel[e].T

    expected, total = np.zeros(len(i)), 0
    scale = np.radians(robust.CYCLE_SCALE * 5.0)
    for a in range(n):
        for b in neighbours[a]:
            for c in neighbours[a] & neighbours[b]:
                if a < b < c:
                    total += 1
                    angle = Rotation.from_matrix(r(a, c).T @ r(b, c) @ r(a, b)).magnitude()
                    tri = [edge[a, b], edge[a, c], edge[b, c]]
                    expected[tri] += np.exp(-0.5 * (angle / scale) ** 2)
    assert count == total
    np.testing.assert_allclose(scores, expected, atol=1e-4)
    # Inliers score high, outliers near zero.
    assert np.median(scores[~outlier]) > 1.0 > 10 * np.median(scores[outlier])


def _laplacian_problem(seed=2, n=30):
    """A k-NN graph's weights, a right-hand side and numpy's solve of
    `(L_w + 11^T / N + 1e-6 I) x = rhs` from a dense Laplacian built here."""
    rng = np.random.default_rng(seed)
    i, j = _knn_edges(rng.uniform(size=(n, 3)), 4)
    w = rng.uniform(0.1, 2.0, len(i))
    rhs = rng.normal(size=(n, 3))
    lap = scipy.sparse.coo_matrix((np.r_[-w, -w, w, w], (np.r_[i, j, i, j], np.r_[j, i, i, j])),
                                  (n, n)).toarray()
    expected = np.linalg.solve(lap + np.full((n, n), 1.0 / n) + 1e-6 * np.eye(n), rhs)
    return i, j, w, rhs, expected


@pytest.mark.parametrize("direct", [False, True, None])
def test_laplacian_solve_matches_scipy(x64, direct):
    """CG, the dense Cholesky solve and the default for 30 cameras (direct: below
    DIRECT_MAX_N) against numpy's dense solve."""
    n = 30
    i, j, w, rhs, expected = _laplacian_problem(n=n)
    x, iterations = laplacian.solve(jnp.asarray(w), jnp.asarray(rhs), i, j, n, 1e-6, 1e-12, 500,
                                    direct=direct)
    np.testing.assert_allclose(x, expected, rtol=1e-8, atol=1e-9)
    if direct is False:
        assert 0 < int(iterations) <= 500
        x, iterations = laplacian.solve(jnp.asarray(w), jnp.asarray(rhs), i, j, n, 1e-6, 1e-12,
                                        3, direct=False)
        assert int(iterations) == 3 and not np.allclose(x, expected, atol=1e-3)
    else:
        assert int(iterations) == 0
    np.testing.assert_allclose(laplacian.dense_matrix(jnp.asarray(w), i, j, n, 1e-6) @ expected,
                               rhs, atol=1e-9)


def test_direct_solve_in_float32_matches_scipy():
    """The float32 Cholesky solve (the solver's default precision) against scipy's sparse
    float64 solve of the same system, to float32 rounding."""
    n = 300
    i, j, w, rhs, _ = _laplacian_problem(seed=4, n=n)
    lap = scipy.sparse.coo_matrix((np.r_[-w, -w, w, w], (np.r_[i, j, i, j], np.r_[j, i, i, j])),
                                  (n, n)).tocsc()
    # The gauge term 11^T / N only adds the mean of x, which is 0 where rhs sums to 0.
    rhs = rhs - rhs.mean(0)
    expected = scipy.sparse.linalg.spsolve(lap + 1e-6 * scipy.sparse.identity(n, format="csc"),
                                           rhs)
    expected -= expected.mean(0)
    x, _ = laplacian.solve(jnp.asarray(w, jnp.float32), jnp.asarray(rhs, jnp.float32), i, j, n,
                           1e-6, 1e-3, 10, direct=True)
    np.testing.assert_allclose(x, expected, atol=2e-4 * np.abs(expected).max())


@pytest.mark.parametrize("direct", [False, True])
def test_laplacian_solve_gradients(x64, direct):
    """Gradients in the weights and the right-hand side (custom_linear_solve: the
    transposed solve by CG or by the same Cholesky factor) against finite differences."""
    n = 12
    i, j, w, rhs, _ = _laplacian_problem(seed=5, n=n)

    def f(w, rhs):
        return laplacian.solve(w, rhs, i, j, n, 1e-6, 1e-13, 200, direct=direct)[0]

    jax.test_util.check_grads(f, (jnp.asarray(w), jnp.asarray(rhs)), order=1,
                              modes=("fwd", "rev"))


def test_cg_from_a_guess_reaches_the_same_solution(x64):
    """CG from a guess (scaled, `laplacian._pcg`) converges to numpy's solution, in fewer
    iterations when the guess is near it and no more than a few when it is 0."""
    n = 30
    i, j, w, rhs, expected = _laplacian_problem(n=n)
    rng = np.random.default_rng(6)
    args = (jnp.asarray(w), jnp.asarray(rhs), i, j, n, 1e-6, 1e-10, 500)
    _, cold = laplacian.solve(*args, direct=False)
    for guess, fewer in ((2.0 * expected + 1e-3 * rng.normal(size=expected.shape), True),
                         (np.zeros_like(expected), False)):
        x, warm = laplacian.solve(*args, direct=False, guess=jnp.asarray(guess))
        np.testing.assert_allclose(x, expected, rtol=1e-7, atol=1e-8)
        assert int(warm) < int(cold) if fewer else int(warm) == int(cold)


def _chain_problem(seed, n, near=3, far=4):
    """A video-like graph (each frame joined to its `near` next ones, plus `far` edges
    of frames 4-6 apart), its cameras shuffled; weights, a right-hand side with a mean
    (so that the gauge term counts), numpy's solve of `(L_w + 11^T / N + 1e-6 I) x =
    rhs`, and each camera's frame `[N]` (an ordering of band 6)."""
    rng = np.random.default_rng(seed)
    pairs_ = {(a, a + d) for a in range(n) for d in range(1, near + 1) if a + d < n}
    for start in rng.integers(0, n - 6, far):
        pairs_.add((int(start), int(start + rng.integers(4, 7))))
    i, j = (np.array(x, np.int32) for x in zip(*sorted(pairs_), strict=True))
    camera = rng.permutation(n).astype(np.int32)  # camera[frame]
    i, j = camera[i], camera[j]
    frame = np.argsort(camera).astype(np.int32)
    w = rng.uniform(0.01, 2.0, len(i))
    rhs = rng.normal(size=(n, 3)) + 0.5
    lap = scipy.sparse.coo_matrix((np.r_[-w, -w, w, w], (np.r_[i, j, i, j], np.r_[j, i, i, j])),
                                  (n, n)).toarray()
    expected = np.linalg.solve(lap + np.full((n, n), 1.0 / n) + 1e-6 * np.eye(n), rhs)
    return i, j, w, rhs, expected, frame


def test_band_order_puts_every_edge_in_one_block_or_the_next():
    """`band_order`: a permutation in which each edge joins rows of one block or of two
    consecutive blocks, on a shuffled video-like graph; None for a 1000-camera k-NN graph
    of random points (no narrow band) and for a few cameras (the dense solve)."""
    n = 400
    i, j, *_ = _chain_problem(0, n)
    band = laplacian.band_order(i, j, n)
    assert band is not None and band.block % 8 == 0 and -(-n // band.block) >= 5
    assert sorted(band.position) == list(range(n))
    blocks = np.asarray(band.position) // band.block
    assert np.all(np.abs(blocks[i] - blocks[j]) <= 1)
    rng = np.random.default_rng(1)
    assert laplacian.band_order(*_knn_edges(rng.uniform(size=(1000, 3)), 8), 1000) is None
    assert laplacian.band_order(i[:100], j[:100], 100) is None  # few cameras: dense


def test_band_solve_matches_numpy(x64):
    """The block-tridiagonal solve (pinned factor and Woodbury's gauge correction)
    against numpy's dense solve of the same system, a right-hand side with a mean."""
    n = 300
    i, j, w, rhs, expected, _ = _chain_problem(2, n)
    band = laplacian.band_order(i, j, n)
    assert band is not None
    x, iterations = laplacian.solve(jnp.asarray(w), jnp.asarray(rhs), i, j, n, 1e-6, 1e-3, 5,
                                    band=band)
    np.testing.assert_allclose(x, expected, rtol=1e-8, atol=1e-9)
    assert int(iterations) == 0


def test_band_solve_in_float32_matches_scipy():
    """In float32, as accurate as the dense factorisation (against scipy in float64) on
    a 400-camera chain, where the gauge correction meets the weakest-coupled modes."""
    n = 400
    i, j, w, rhs, expected, _ = _chain_problem(3, n)
    scale = np.abs(expected).max()
    args = (jnp.asarray(w, jnp.float32), jnp.asarray(rhs, jnp.float32), i, j, n, 1e-6, 1e-3, 5)
    banded, _ = laplacian.solve(*args, band=laplacian.band_order(i, j, n))
    dense, _ = laplacian.solve(*args, direct=True)
    band_error = np.abs(np.asarray(banded) - expected).max() / scale
    assert band_error < max(2 * np.abs(np.asarray(dense) - expected).max() / scale, 1e-5)


def test_band_solve_gradients(x64):
    """Gradients through the banded solve (custom_linear_solve: the transposed solve by
    the same factor) against finite differences."""
    n = 40
    i, j, w, rhs, _, frame = _chain_problem(4, n, far=2)
    band = laplacian.Band(frame, 8)  # frame order, blocks of 8: a valid band, small

    @jax.jit  # check_grads calls it many times: one compile, not an eager scan each
    def f(w, rhs):
        return laplacian.solve(w, rhs, i, j, n, 1e-6, 1e-13, 5, band=band)[0]

    jax.test_util.check_grads(f, (jnp.asarray(w), jnp.asarray(rhs)), order=1,
                              modes=("fwd", "rev"))


def test_sparse_cara_on_a_chain_is_the_same_with_and_without_the_band(monkeypatch):
    """A video-like graph with 10 % outliers: the default robust solve through the banded
    factorisation and through the dense one (band_order patched to None) agree."""
    n = 300
    i, j, *_ = _chain_problem(5, n, near=5, far=20)
    rng = np.random.default_rng(5)
    gt = Rotation.random(n, random_state=rng).as_matrix()
    rel = _measure(gt, i, j, rng, 1.0)
    wrong = rng.uniform(size=len(i)) < 0.1
    rel[wrong] = Rotation.random(int(wrong.sum()), random_state=rng).as_matrix()
    assert laplacian.band_order(i, j, n) is not None
    banded = _robust(i, j, rel, n)
    monkeypatch.setattr(laplacian, "band_order", lambda *args: None)
    dense = _robust(i, j, rel, n)
    assert bool(banded.ok) and bool(dense.ok)
    assert _errors_deg(banded.rotations, np.asarray(dense.rotations, np.float64)).max() < 0.01
    assert np.median(_errors_deg(banded.rotations, gt)) < 1.5


def _gm_objective(rotvecs, fixed, rel, i, j, alpha):
    """`sum_e r_e^2 / (r_e^2 + a^2)`, r_e the angle of `R_j^T R_e R_i`, `R = exp(x) fixed`.

    Written here from the trace and the skew part (not with the package's log), for
    jax.grad to give scipy an exact gradient.
    """
    x = rotvecs.reshape(-1, 3)
    theta = jnp.sqrt(jnp.sum(x * x, -1))[:, None, None]
    a, b, c = (x / theta[..., 0]).T
    zero = jnp.zeros_like(a)
    k = jnp.stack([zero, -c, b, c, zero, -a, -b, a, zero], -1).reshape(-1, 3, 3)  # hat(axis)
    rot = (jnp.eye(3) + jnp.sin(theta) * k + (1 - jnp.cos(theta)) * k @ k) @ fixed
    m = jnp.swapaxes(rot[j], -1, -2) @ rel @ rot[i]
    skew = jnp.stack([m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]])
    r = jnp.arctan2(0.5 * jnp.linalg.norm(skew, axis=0), 0.5 * (jnp.trace(m, 0, 1, 2) - 1))
    return jnp.sum(r**2 / (r**2 + alpha**2))


def test_robust_solve_is_the_geman_mcclure_minimum_scipy_finds(x64):
    """(a) The same robust objective minimised by scipy (L-BFGS on jax.grad) from the
    ground truth reaches the robust sparse CARA's solution from its tree start (the
    fixed schedule's T steps at alpha = 5 deg)."""
    n = 30
    i, j, gt, rel, _ = _graph(3, n, 6, 2.0, 0.2)
    res = sparse_averaging.sparse_cara(i, j, jnp.asarray(rel), np.ones(len(i)), n,
                                       weighting="uniform", robust="gm", num_iterations=150,
                                       robust_schedule="fixed", cg_tol=1e-12)
    assert bool(res.ok)
    objective = jax.jit(jax.value_and_grad(
        lambda x: _gm_objective(x, gt, rel, i, j, np.radians(5.0))))
    x0 = np.full(3 * n, 1e-9)  # off the rotation-vector origin, where theta / |x| is 0/0

    def fun(x):
        value, grad = objective(jnp.asarray(x))
        return float(value), np.asarray(grad)

    found = scipy.optimize.minimize(fun, x0, jac=True, method="L-BFGS-B",
                                    options=dict(gtol=1e-12, ftol=1e-16, maxiter=5000))
    ref = (Rotation.from_rotvec(found.x.reshape(-1, 3)) * Rotation.from_matrix(gt)).as_matrix()
    assert _errors_deg(res.rotations, ref).max() < 1e-3
    assert _errors_deg(ref, gt).max() > 1.0  # the noise moves the minimum away from the truth


@pytest.mark.parametrize("outlier_frac, max_gap_deg", [(0.1, 0.05), (0.3, 0.3)])
def test_robust_sparse_cara_matches_classical_l1_irls(outlier_frac, max_gap_deg):
    """(a) The NumPy/SciPy Chatterjee-Govindu averager (L1 + IRLS-GM, direct solves) and
    the jitted float32 solver reach the same rotations; plain L2 does not. (b) Every
    camera to the noise level (2 deg per axis)."""
    n, noise = 200, 2.0
    i, j, gt, rel, _ = _graph(4, n, 10, noise, outlier_frac)
    ours = _robust(i, j, rel, n)
    # The same objective: GM at the graduated schedule's final alpha (10 deg).
    alpha = sparse_averaging.resolve(robust="gm").graduated_alpha_end_deg()
    classical = sparse_averaging.classical_robust_averaging_edges(i, j, rel, np.ones(len(i)), n,
                                                                  robust_alpha_deg=alpha)
    assert bool(ours.ok) and classical.ok
    err, ref = _errors_deg(ours.rotations, gt), _errors_deg(classical.rotations, gt)
    assert np.median(err) <= 1.02 * np.median(ref)
    assert np.median(_errors_deg(ours.rotations, classical.rotations)) < max_gap_deg
    assert err.max() < 2 * noise
    plain = sparse_averaging.sparse_cara(i, j, rel, np.ones(len(i)), n, num_iterations=10)
    assert np.median(_errors_deg(plain.rotations, gt)) > 5.0


def test_l1_steps_stop_once_the_l1_cost_settles():
    """`l1_stage` with `l1_cost_tol` stops at the first step that lowered the L1 cost
    `sum_e |r_e|` (residual angles by scipy, float64) by less than that fraction of it,
    with the rotations of the same number of steps without the rule."""
    n = 120
    i, j, _, rel, _ = _graph(9, n, 8, 2.0, 0.3)
    rel32, ones = jnp.asarray(rel, jnp.float32), jnp.ones(len(i), jnp.float32)
    tree = sparse_averaging.SpanningTree(i, j, np.ones(len(i)), n)

    def run(start, **options):
        opts = sparse_averaging.resolve(robust="gm", l1_tol_deg=0.0, **options)
        rot, steps, _ = sparse_averaging.l1_stage(jnp.asarray(i), jnp.asarray(j), rel32, ones,
                                                  start, opts, num_images=n)
        return rot, int(steps)

    # One step at a time (120 cameras: direct solves, which the CG guess does not enter).
    paths = [tree.start(rel32)]
    for _ in range(21):
        paths.append(run(paths[-1], l1_cost_tol=0.0, l1_iterations=1)[0])
    paths = [np.asarray(r, np.float64) for r in paths]
    costs = np.array([Rotation.from_matrix(np.swapaxes(r[j], -1, -2) @ rel @ r[i]).magnitude().sum()
                      for r in paths])
    falls = (costs[:-1] - costs[1:]) / costs[:-1]  # falls[k]: the fraction step k + 1 took off
    # From a plain tree at 30 % outliers the falls first grow (L1 pulls whole subtrees
    # back), then shrink: the rule must not stop on the way.
    assert falls[2] > 2 * falls[0] and np.all(falls[:16] > 1e-3)
    first = int(np.argmax(falls < 1e-3))
    # A tolerance midway (geometrically) between that fall and all before it.
    tol = float(np.sqrt(falls[first] * falls[:first].min()))
    assert falls[first] < 0.8 * tol < tol < 0.8 * falls[:first].min()
    rot, steps = run(tree.start(rel32), l1_cost_tol=tol)
    assert steps == first + 1
    np.testing.assert_allclose(rot, paths[first + 1], atol=1e-5)


def _bridged_clusters(seed, noise_deg):
    """Two k-NN clusters of 30 cameras joined by 4 bridges of distinct ends (so no
    triangle holds a bridge): 3 inliers of confidence 0.5 and 1 outlier of confidence 1,
    the inner edges 0.9. Any spanning tree takes exactly one bridge: the heaviest, the
    outlier. Returns edges, ground truth, measurements, confidences, outlier bridge id."""
    rng = np.random.default_rng(seed)
    a_i, a_j = _knn_edges(rng.uniform(size=(30, 3)), 6)
    b_i, b_j = _knn_edges(rng.uniform(size=(30, 3)), 6)
    ends = rng.permutation(30)[:8]
    bridge_i, bridge_j = ends[:4], 30 + ends[4:]
    i = np.concatenate([a_i, b_i + 30, bridge_i]).astype(np.int32)
    j = np.concatenate([a_j, b_j + 30, bridge_j]).astype(np.int32)
    gt = Rotation.random(60, random_state=rng).as_matrix()
    rel = _measure(gt, i, j, rng, noise_deg)
    outlier = len(i) - 1
    rel[outlier] = Rotation.from_rotvec([0.0, 2.5, 0.0]).as_matrix() @ rel[outlier]
    conf = np.r_[np.full(len(a_i) + len(b_i), 0.9), 0.5, 0.5, 0.5, 1.0]
    return i, j, gt, rel, conf, outlier


def test_recovers_from_a_spanning_tree_through_an_outlier():
    """(b) The robust start's tree must take the outlier bridge (checked); its L1 steps
    bring the far cluster back to the noise level, which GM from the tree alone does not."""
    n, noise = 60, 1.0
    i, j, gt, rel, conf, outlier = _bridged_clusters(5, noise)
    scores, _ = robust.cycle_consistency(rel, i, j, n, alpha_deg=5.0)
    tree = sparse_averaging.SpanningTree(i, j, robust.tree_weights(conf, scores), n)
    assert outlier in tree.parent_edge
    rel32 = jnp.asarray(rel, jnp.float32)
    res, info = sparse_averaging.sparse_cara(i, j, rel32, conf, n, robust="gm", return_info=True)
    assert bool(res.ok) and info.l1_steps > 0
    assert _errors_deg(res.rotations, gt).max() < 2 * noise
    no_l1 = sparse_averaging.sparse_cara(i, j, rel32, conf, n, robust="gm", l1_iterations=0)
    assert _errors_deg(no_l1.rotations, gt).max() > 30.0


def test_recovers_the_inlier_cameras_from_structured_outliers():
    """(b) A camera whose edges are all random, and repeated-structure outliers (the same
    rotation, 180 deg about y, on 15 % of the edges), uniform weights: every camera with
    less than 40 % wrong edges to the noise level. Ten GM steps after the robust start:
    the default three leave the most affected cameras a little above it."""
    n, noise = 150, 2.0
    i, j, gt, rel, _ = _graph(6, n, 10, noise, 0.0)
    rng = np.random.default_rng(7)
    on_bad = (i == 17) | (j == 17)
    rel[on_bad] = Rotation.random(int(on_bad.sum()), random_state=rng).as_matrix()
    flipped = ~on_bad & (rng.uniform(size=len(i)) < 0.15)
    rel[flipped] = Rotation.from_rotvec([0.0, np.pi, 0.0]).as_matrix() @ rel[flipped]
    wrong = on_bad | flipped
    inlier = np.array([wrong[(i == c) | (j == c)].mean() < 0.4 for c in range(n)])
    assert 140 <= inlier.sum() < n
    res = _robust(i, j, rel, n, num_iterations=10)
    assert bool(res.ok)
    assert _errors_deg(np.asarray(res.rotations)[inlier], gt[inlier]).max() < 2 * noise
    plain = sparse_averaging.sparse_cara(i, j, rel, np.ones(len(i)), n, num_iterations=10)
    assert np.median(_errors_deg(plain.rotations, gt)) > 5.0


def test_batched_dense_cara_with_the_robust_start():
    """(c) The dense cara, batched over image sets of N = 7 with 2 outlier edges each and
    uniform weights: with the robust start every camera to the noise level; the classical
    averager per set (NumPy) agrees."""
    n, sets, noise = 7, 6, 1.0
    rng = np.random.default_rng(8)
    i, j = pairs.pair_indices(n)
    gt = Rotation.random(sets * n, random_state=rng).as_matrix().reshape(sets, n, 3, 3)
    rel = np.stack([_measure(g, i, j, rng, noise) for g in gt])
    for s in range(sets):
        bad = rng.choice(len(i), 2, replace=False)
        rel[s, bad] = Rotation.random(2, random_state=rng).as_matrix()
    rel32, ones = jnp.asarray(rel, jnp.float32), jnp.ones((sets, len(i)))
    options = dict(weighting="uniform", robust="gm", num_iterations=10, l1_iterations=20)
    res = averaging.cara(rel32, ones, robust_start=True, **options)
    plain = averaging.cara(rel32, ones, **options)
    assert bool(jnp.all(res.ok))
    errors = np.stack([_errors_deg(res.rotations[s], gt[s]) for s in range(sets)])
    assert errors.max() < 2 * noise
    assert max(_errors_deg(plain.rotations[s], gt[s]).max() for s in range(sets)) > 10.0
    for s in range(sets):
        classical = sparse_averaging.classical_robust_averaging_edges(i, j, rel[s], np.ones(len(i)),
                                                                      n, irls_iterations=10)
        assert _errors_deg(res.rotations[s], classical.rotations).max() < 0.2


@pytest.mark.slow
def test_dense_robust_start_gradients(x64):
    """The dense robust start is differentiable (its L1 loop has a fixed trip count):
    reverse-mode gradients match central differences along random directions (small
    steps: the tree and the stopping test are piecewise constant)."""
    n = 5
    rng = np.random.default_rng(9)
    i, j = pairs.pair_indices(n)
    rel = jnp.asarray(_measure(Rotation.random(n, random_state=rng).as_matrix(), i, j, rng, 3.0))
    v = jnp.asarray(rng.normal(0, 0.05, (len(i), 3)))
    probe = jnp.asarray(rng.normal(size=(n, 3, 3)))

    def f(v):
        out = averaging.cara(geometry.exp_so3(v) @ rel, jnp.ones(len(i)), weighting="uniform",
                             robust="gm", robust_start=True, num_iterations=2, l1_iterations=3)
        return jnp.sum(out.rotations * probe)

    grad = jax.grad(f)(v)
    for _ in range(3):
        d = jnp.asarray(rng.normal(size=v.shape))
        numeric = (f(v + 1e-6 * d) - f(v - 1e-6 * d)) / 2e-6
        np.testing.assert_allclose(jnp.sum(grad * d), numeric, rtol=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_graduated_default_beats_the_fixed_steps_at_5_deg_noise(seed):
    """The default robust schedule on edge lists ("graduated": GM alpha 20 -> 10 deg,
    then steps until they settle) against the known truth of a graph with 5 deg noise per
    axis and 20 % random outliers: median camera error under 2.9 deg, where the fixed
    3 GM steps at 5 deg (the old defaults) end above 3.1 (measured 2.56-2.73 vs
    3.20-3.24 over three seeds). The dense solver keeps the fixed steps."""
    n = 400
    i, j, gt, rel, _ = _graph(seed, n, 16, 5.0, 0.2)
    options = sparse_averaging.resolve(robust="gm", weighting="uniform")
    assert options.resolved_schedule(True) == "graduated"
    assert options.resolved_schedule(False) == "fixed"
    assert sparse_averaging.resolve().resolved_schedule(True) == "fixed"  # no robust loss
    result, info = _robust(i, j, rel, n, return_info=True)
    assert bool(result.ok)
    assert np.median(_errors_deg(result.rotations, gt)) < 2.9
    old = _robust(i, j, rel, n, robust_schedule="fixed")
    assert np.median(_errors_deg(old.rotations, gt)) > 3.1
    # The steps settled before the cap: one more solve from there barely moves.
    again = sparse_averaging.sparse_cao(
        jnp.asarray(i), jnp.asarray(j), jnp.asarray(rel, jnp.float32), jnp.ones(len(i)),
        result.rotations, options, num_images=n, num_iterations=1,
        robust_alpha_deg=options.graduated_alpha_end_deg())
    assert np.median(_errors_deg(again, np.asarray(result.rotations, np.float64))) < 0.05
