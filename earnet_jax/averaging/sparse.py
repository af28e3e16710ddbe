"""Rotation averaging of large scenes on an edge list (sparse view graph).

Edge e = (edge_i[e], edge_j[e]) carries `R_e ~ R_j R_i^T` and a weight in
[0, 1]; each unordered pair appears at most once. Two solvers:

- `sparse_cara`: CAI + CAO of `averaging` with the Laplacian applied by
  `segment_sum` and each step's solve done by Jacobi-preconditioned conjugate
  gradients (`laplacian.solve`, three right-hand sides as one block-diagonal
  system), or directly: by a block-tridiagonal Cholesky factorisation where the
  cameras order into a narrow band (`laplacian.band_order`: video-like sequences), else
  by a dense one on graphs of at most `laplacian.DIRECT_MAX_N` cameras. Memory O(N + E)
  (the band: O(N b)). It solves the same system as the dense
  `averaging.cara` (`L_w + 11^T / N + ridge I`), so the two agree on complete
  graphs, with the same options (`averaging_options.CaraOptions`). With the
  redescending losses ("cauchy", "gm") it starts robustly by default: a tree
  over cycle-consistent edges, then IRLS-L1 steps (`l1_stage`; `robust`), so
  that it needs no weights that flag the outliers. The spanning tree, the band and
  the triangles are found on the host (scipy, NumPy); the steps run in one jitted call.
- `classical_robust_averaging_edges`: Chatterjee & Govindu's robust averaging
  in NumPy/SciPy (tree init, L1 stage, IRLS with the robust losses of
  `averaging_options`, Geman-McClure by default).
"""

import functools
import logging
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg
from scipy.spatial.transform import Rotation

from earnet_jax import geometry
from earnet_jax.averaging import laplacian, robust
from earnet_jax.averaging.dense import AveragingResult, chain_tree, edge_residuals
from earnet_jax.averaging.options import (
    check_robust,
    finite_or_identity,
    resolve,
    robust_weights,
)

log = logging.getLogger(__name__)

# Relative residual of each CG solve: the T steps after the CAI tree, after the robust
# start, and the robust start's L1 steps; the most iterations of one solve.
CG_TOL = 1e-5
ROBUST_CG_TOL = 1e-3
L1_CG_TOL = 1e-2
CG_MAXITER = 300


class EdgeOrder(NamedTuple):
    """The sorts of an edge list that `SpanningTree` needs and its weights do not change
    (`edge_order`; `sparse_cara` finds them while the cycle scores compute).

    by_rows `[E]`: the edges sorted by (edge_i, edge_j), the CSR order of the matrix over
    (edge_i, edge_j); row_start `[N + 1]`: where each edge_i starts in it; by_pair `[E]`:
    the edges sorted by unordered pair, and pair_keys `[E]`: those sorted keys
    `min * N + max`.
    """

    by_rows: np.ndarray
    row_start: np.ndarray
    by_pair: np.ndarray
    pair_keys: np.ndarray


def edge_order(edge_i, edge_j, num_images):
    """EdgeOrder of an edge list `[E]`, `[E]` (host, int64; each pair of cameras once)."""
    edge_i, edge_j = np.asarray(edge_i, np.int64), np.asarray(edge_j, np.int64)
    n = num_images
    by_rows = np.argsort(edge_i * n + edge_j)
    row_start = np.concatenate([[0], np.cumsum(np.bincount(edge_i, minlength=n))])
    keys = np.minimum(edge_i, edge_j) * n + np.maximum(edge_i, edge_j)
    by_pair = np.argsort(keys)
    return EdgeOrder(by_rows, row_start, by_pair, keys[by_pair])


class SpanningTree:
    """Rooted maximum spanning tree (forest, if the edge list is disconnected) on the host.

    root: vertex of largest total weight. parent `[N]` (a root is its own
    parent), parent_edge `[N]` (edge index to the parent, -1 at roots), flip
    `[N]` (True when that edge is stored as (v, parent)), connected: True
    when the edges of positive weight connect all vertices. order: the edges'
    EdgeOrder where the caller has it (None: found here).
    """

    def __init__(self, edge_i, edge_j, weights, num_images, order=None):
        edge_i, edge_j = np.asarray(edge_i, np.int64), np.asarray(edge_j, np.int64)
        weights = np.asarray(weights, np.float64)
        n = num_images
        order = edge_order(edge_i, edge_j, n) if order is None else order
        total = np.bincount(edge_i, weights, n) + np.bincount(edge_j, weights, n)
        self.root = int(np.argmax(total))
        # csgraph drops zero entries, so a maximum tree over w is a minimum tree over 2 - w > 0.
        # The CSR arrays directly (csr_matrix's COO conversion was a third of the tree's time).
        cost = scipy.sparse.csr_matrix(
            (2.0 - np.clip(weights[order.by_rows], 0.0, 1.0), edge_j[order.by_rows],
             order.row_start), (n, n))
        tree = scipy.sparse.csgraph.minimum_spanning_tree(cost)
        _, pred = scipy.sparse.csgraph.breadth_first_order(tree, self.root, directed=False)
        if np.sum(pred < 0) > 1:  # a forest: each other component gets its own root
            _, labels = scipy.sparse.csgraph.connected_components(tree, directed=False)
            for c in np.unique(labels[pred < 0]):
                if c != labels[self.root]:
                    members = np.flatnonzero(labels == c)
                    _, sub = scipy.sparse.csgraph.breadth_first_order(tree, members[0],
                                                                      directed=False)
                    pred[members] = sub[members]
        vertices = np.arange(n)
        is_root = pred < 0
        self.parent = np.where(is_root, vertices, pred).astype(np.int32)
        # Each vertex's edge to its parent, by the sorted keys of the (unique) camera pairs.
        wanted = np.minimum(vertices, self.parent) * n + np.maximum(vertices, self.parent)
        found = order.by_pair[np.minimum(np.searchsorted(order.pair_keys, wanted),
                                         edge_i.size - 1)]
        self.parent_edge = np.where(is_root, -1, found).astype(np.int32)
        self.flip = ~is_root & (edge_i[np.maximum(self.parent_edge, 0)] == vertices)
        if np.all(weights > 0):  # the tree spans the edges of positive weight
            self.connected = int(np.sum(is_root)) == 1
        else:
            positive = scipy.sparse.csr_matrix(
                (np.ones(int(np.sum(weights > 0))), (edge_i[weights > 0], edge_j[weights > 0])),
                (n, n))
            self.connected = scipy.sparse.csgraph.connected_components(
                positive, directed=False)[0] == 1

    def to_parent(self, rel_rotations):
        """`R_v R_parent(v)^T` per vertex from edge rotations `[E, 3, 3]` -> `[N, 3, 3]`."""
        xp = jnp if isinstance(rel_rotations, jax.Array) else np
        return _to_parent(self.parent_edge, self.flip, rel_rotations, xp)

    def start(self, rel_rotations):
        """The tree's absolute rotations `[N, 3, 3]` (`chain_tree` of `to_parent`), root
        at identity, from JAX edge rotations `[E, 3, 3]`: one jitted call (run eagerly, the
        dispatch of its gathers dominated the solve of the 1000-camera graphs of
        `benchmarks/averaging.py`)."""
        return _tree_start(self.parent, self.parent_edge, self.flip, rel_rotations)


def _to_parent(parent_edge, flip, rel_rotations, xp):
    """`SpanningTree.to_parent` on its arrays (numpy or JAX, `xp`)."""
    rel = rel_rotations[xp.maximum(parent_edge, 0)]
    rel = xp.where(flip[:, None, None], xp.swapaxes(rel, -1, -2), rel)
    return xp.where((parent_edge < 0)[:, None, None], xp.eye(3, dtype=rel.dtype), rel)


@jax.jit
def _tree_start(parent, parent_edge, flip, rel_rotations):
    return chain_tree(parent, _to_parent(parent_edge, flip, rel_rotations, jnp))


class SolveInfo(NamedTuple):
    """What `sparse_cara` did (`return_info=True`): int scalars.

    num_triangles: triangles scored for the robust start's tree (0 without it);
    l1_steps, l1_cg_iterations: IRLS-L1 steps of the robust start and their CG
    iterations in all; cao_cg_iterations: CG iterations of the T steps in all;
    robust_steps: the T steps taken (the "graduated" schedule stops early). CG
    iterations are 0 for the direct solves of small graphs (`laplacian.DIRECT_MAX_N`).
    """

    num_triangles: int
    l1_steps: int
    l1_cg_iterations: int
    cao_cg_iterations: int
    robust_steps: int = 0


def _lie_step(rotations, rel_rotations, weights, edge_i, edge_j, num_images, ridge, cg_tol,
              cg_maxiter, reweight, guess=None, residuals=None, band=None):
    """One Lie-algebra step `R_i <- R_i exp(dv_i)`, dv from the weighted solve of
    `dv_j - dv_i = db_e`, weights `weights * reweight(|db|^2)`; guess: None or a
    `[N, 3]` start for CG (`laplacian.solve`); residuals: None or db `[E, 3]` at
    `rotations` (`edge_residuals`), where the caller has them; band: None or the
    edges' `laplacian.Band` (the solve's block-tridiagonal factorisation). Returns `(rotations
    [N, 3, 3], mean update norm, CG iterations, dv [N, 3])`."""
    db = edge_residuals(rotations, rel_rotations, edge_i, edge_j) if residuals is None \
        else residuals
    w = weights * reweight(jnp.sum(db * db, -1))
    rhs = (jax.ops.segment_sum(w[:, None] * db, edge_j, num_images)
           - jax.ops.segment_sum(w[:, None] * db, edge_i, num_images))
    dv, cg_iterations = laplacian.solve(w, rhs, edge_i, edge_j, num_images, ridge, cg_tol,
                                        cg_maxiter, guess=guess, band=band)
    mean_update = jnp.mean(jnp.sqrt(jnp.sum(dv * dv, -1)))
    return rotations @ geometry.exp_so3(dv), mean_update, cg_iterations, dv


def sparse_cao(edge_i, edge_j, rel_rotations, weights, init_rotations, options=None, *,
               num_images, cg_tol=CG_TOL, cg_maxiter=CG_MAXITER, band=None, **overrides):
    """CAO on an edge list (jittable, differentiable).

    edge_i, edge_j: `[E]` int; rel_rotations `[E, 3, 3]`; weights `[E]`;
    init_rotations `[N, 3, 3]`; options: CaraOptions with `overrides` of its
    fields (its weighting is the caller's: the weights are given; its robust
    start is the caller's too: start from init_rotations). Returns `[N, 3, 3]`.
    Each of the `num_iterations` steps is one Jacobi-preconditioned CG solve
    (`laplacian.solve`: relative residual cg_tol, at most cg_maxiter iterations), or
    with band (`laplacian.band_order` of the edges) the block-tridiagonal direct solve.
    """
    return _sparse_cao(edge_i, edge_j, rel_rotations, weights, init_rotations, cg_tol,
                       resolve(options, **overrides), num_images=num_images,
                       cg_maxiter=cg_maxiter, band=band)[0]


@functools.partial(jax.jit, static_argnames=("options", "num_images", "cg_maxiter"))
def _sparse_cao(edge_i, edge_j, rel_rotations, weights, init_rotations, cg_tol, options, *,
                num_images, cg_maxiter, band=None):
    """`sparse_cao` with its options resolved (static: one compile per option set);
    returns `(rotations, CG iterations in all)`."""
    def reweight(residual_sq):
        return robust_weights(residual_sq, options.robust, options.robust_alpha_deg)

    def step(_, state):
        rotations, cg_total = state
        rotations, _, cg_iterations, _ = _lie_step(
            rotations, rel_rotations, weights, edge_i, edge_j, num_images, options.ridge,
            cg_tol, cg_maxiter, reweight, band=band)
        return rotations, cg_total + cg_iterations

    return jax.lax.fori_loop(0, options.num_iterations, step,
                             (init_rotations, jnp.zeros((), jnp.int32)))


@functools.partial(jax.jit, static_argnames=("options", "num_images", "cg_maxiter"))
def l1_stage(edge_i, edge_j, rel_rotations, weights, init_rotations, options, *, num_images,
             cg_maxiter=CG_MAXITER, band=None):
    """The robust start's IRLS-L1 steps on an edge list (jitted; not differentiable).

    edge_i, edge_j `[E]`; rel_rotations `[E, 3, 3]`; weights `[E]` (they multiply
    the L1 weights `robust.l1_weights`); init_rotations `[N, 3, 3]`; options:
    CaraOptions. Steps until one's mean update norm is below `options.l1_tol_deg` or
    it lowers the L1 cost `sum_e w_e |r_e|` by less than `options.l1_cost_tol` of
    it, at most `options.l1_iterations`. IRLS-L1 descends that cost monotonically
    and slowly near its minimum: on the chain-like HoloLens graph of
    `benchmarks/averaging.py` the mean update stays above the tolerance for 8 more
    steps that change the final medians by under 0.01 deg (docs/averaging.md);
    a cluster that the tree left behind a wrong edge lowers the cost by more at
    each step as L1 pulls it back. Each solve to relative residual `L1_CG_TOL`
    (inexact Gauss-Newton: the residuals are exact at every step, so the tolerance
    moves the path, not the fixed point), at most cg_maxiter CG iterations. CG starts
    from the previous step's update, scaled (`laplacian.solve`'s guess): IRLS-L1
    converges linearly, so successive updates point nearly the same way (fewer CG
    iterations in `benchmarks/averaging.py`'s SolveInfo; not so for the robust steps,
    whose alpha changes the direction).
    Returns `(rotations [N, 3, 3], steps, CG iterations in all)`.
    """
    tol = math.radians(options.l1_tol_deg)

    def reweight(residual_sq):
        return robust.l1_weights(residual_sq, options.robust_alpha_deg)

    def residuals_and_cost(rotations):
        db = edge_residuals(rotations, rel_rotations, edge_i, edge_j)
        return db, jnp.sum(weights * jnp.sqrt(jnp.sum(db * db, -1)))

    def not_done(state):
        _, _, cost, previous_cost, steps, mean_update, _, _ = state
        going = (steps < options.l1_iterations) & (mean_update >= tol)
        if options.l1_cost_tol == 0:  # off: a rounding-level rise in cost must not stop it
            return going
        return going & (previous_cost - cost >= options.l1_cost_tol * previous_cost)

    def step(state):
        rotations, db, cost, _, steps, _, cg_total, dv = state
        rotations, mean_update, cg_iterations, dv = _lie_step(
            rotations, rel_rotations, weights, edge_i, edge_j, num_images, options.ridge,
            L1_CG_TOL, cg_maxiter, reweight, dv, residuals=db, band=band)
        return (rotations, *residuals_and_cost(rotations), cost, steps + 1, mean_update,
                cg_total + cg_iterations, dv)

    zero = jnp.zeros((), jnp.int32)
    inf = jnp.asarray(jnp.inf, weights.dtype)
    state = (init_rotations, *residuals_and_cost(init_rotations), inf, zero, inf, zero,
             jnp.zeros((num_images, 3), weights.dtype))
    rotations, _, _, _, steps, _, cg_total, _ = jax.lax.while_loop(not_done, step, state)
    return rotations, steps, cg_total


@functools.partial(jax.jit, static_argnames=("robust_loss", "max_steps", "num_images",
                                             "cg_maxiter", "ridge"))
def robust_stage(edge_i, edge_j, rel_rotations, weights, init_rotations, alpha_start_deg,
                 alpha_end_deg, decay, tol_deg, cg_tol, *, robust_loss, max_steps, num_images,
                 ridge, cg_maxiter=CG_MAXITER, band=None):
    """Graduated robust steps on an edge list (jitted; the schedule of `sparse_cara`).

    IRLS steps with the weights of `robust_loss` at scale alpha, alpha starting at
    alpha_start_deg and multiplied by `decay` each step down to alpha_end_deg; once
    there, steps until one's mean update norm is below tol_deg; at most max_steps
    (the alphas are traced: one compile for all of them). Each solve to relative
    residual cg_tol. Returns `(rotations [N, 3, 3], steps, CG iterations in all)`.
    """
    tol = tol_deg * (math.pi / 180)
    alpha_end = jnp.asarray(alpha_end_deg, weights.dtype)

    def not_done(state):
        _, steps, mean_update, alpha, _ = state
        return (steps < max_steps) & ((alpha > alpha_end) | (mean_update >= tol))

    def step(state):
        rotations, steps, _, alpha, cg_total = state
        alpha = jnp.maximum(alpha, alpha_end)

        def reweight(residual_sq):
            return robust_weights(residual_sq, robust_loss, alpha)

        rotations, mean_update, cg_iterations, _ = _lie_step(
            rotations, rel_rotations, weights, edge_i, edge_j, num_images, ridge, cg_tol,
            cg_maxiter, reweight, band=band)
        return (rotations, steps + 1, mean_update, jnp.maximum(alpha * decay, alpha_end),
                cg_total + cg_iterations)

    zero = jnp.zeros((), jnp.int32)
    state = (init_rotations, zero, jnp.asarray(jnp.inf, weights.dtype),
             jnp.maximum(jnp.asarray(alpha_start_deg, weights.dtype), alpha_end), zero)
    rotations, steps, _, _, cg_total = jax.lax.while_loop(not_done, step, state)
    return rotations, steps, cg_total


@jax.jit
def residual_norms_deg(rotations, rel_rotations, edge_i, edge_j):
    """Angles `[E]` of the residuals `log(R_j^T R_e R_i)`, degrees."""
    db = edge_residuals(rotations, rel_rotations, edge_i, edge_j)
    return jnp.sqrt(jnp.sum(db * db, -1)) * (180 / math.pi)


def _checked_edges(edge_i, edge_j, rel_rotations, confidences, num_images):
    """`(edge_i, edge_j)` as int32 numpy, or ValueError naming what is wrong: shapes
    `[E]`, `[E, 3, 3]`, `[E]`, indices in [0, num_images), no self-loops, each pair of
    cameras once (the spanning tree keys its edges by pair)."""
    edge_i, edge_j = np.asarray(edge_i), np.asarray(edge_j)
    num_edges = edge_i.shape[0] if edge_i.ndim == 1 else -1
    if (edge_j.shape != (num_edges,) or np.shape(rel_rotations) != (num_edges, 3, 3)
            or np.shape(confidences) != (num_edges,)):
        raise ValueError(f"edge_i {edge_i.shape}, edge_j {edge_j.shape}, rel_rotations "
                         f"{np.shape(rel_rotations)} and confidences {np.shape(confidences)} "
                         "must be [E], [E], [E, 3, 3] and [E]")
    if not (np.issubdtype(edge_i.dtype, np.integer) and np.issubdtype(edge_j.dtype, np.integer)):
        raise ValueError(f"edge indices must be integers, got {edge_i.dtype}, {edge_j.dtype}")
    outside = np.sum((edge_i < 0) | (edge_i >= num_images) | (edge_j < 0) | (edge_j >= num_images))
    if outside:
        raise ValueError(f"{outside} edges have an index outside [0, {num_images})")
    loops = int(np.sum(edge_i == edge_j))
    if loops:
        raise ValueError(f"{loops} edges join a camera to itself")
    # One int64 key per unordered pair, sorted: repeats are neighbours (np.unique hashes,
    # 20x slower here).
    low = np.minimum(edge_i, edge_j).astype(np.int64)
    keys = np.sort(low * num_images + np.maximum(edge_i, edge_j))
    repeats = int(np.sum(keys[1:] == keys[:-1]))
    if repeats:
        raise ValueError(f"{repeats} edges repeat another's pair of cameras "
                         "(in either direction): give each pair once")
    return edge_i.astype(np.int32), edge_j.astype(np.int32)


def sparse_cara(edge_i, edge_j, rel_rotations, confidences, num_images, options=None, *,
                cg_tol=None, cg_maxiter=CG_MAXITER, return_info=False, **overrides):
    """CARA of one large scene on an edge list.

    edge_i, edge_j: `[E]` int; rel_rotations `[E, 3, 3]`; confidences `[E]`.
    options: CaraOptions (None: its defaults, as for the dense `averaging.cara`)
        with `overrides` of its fields. Where `options.uses_robust_start(True)`
        (by default: robust "cauchy" or "gm") the start is robust: the spanning
        tree over the weights times the edges' cycle consistency
        (`robust.cycle_consistency`), then `l1_stage`; otherwise the paper's CAI
        tree. The robust steps follow (`CaraOptions.resolved_schedule`): by default
        after the robust start the "graduated" GM / Cauchy steps (`robust_stage`:
        alpha 20 -> 10 deg, then until they settle, at most 20; with
        `outlier_threshold_deg`, COLMAP's residual filter and the steps again),
        otherwise the T steps (`sparse_cao`); weights (confidences, or ones with
        weighting="uniform") multiply the robust and L1 weights.
    cg_tol: relative residual of each of the T steps' CG solves; None: CG_TOL
        after the CAI tree, ROBUST_CG_TOL after the robust start (near a fixed
        point already; `benchmarks/averaging.py` measures both). cg_maxiter: the
        most CG iterations of each solve, L1 steps included.
    The trees are built on the host from the (concrete) inputs; for gradients
    call `SpanningTree` and `sparse_cao` directly.
    Returns AveragingResult with rotations `[N, 3, 3]`, ok `[]`; with return_info,
    `(result, SolveInfo)`. Raises ValueError for edges out of range, self-loops or
    mismatched shapes; non-finite inputs give identities and ok False.
    """
    options = resolve(options, **overrides)
    host_i, host_j = _checked_edges(edge_i, edge_j, rel_rotations, confidences, num_images)
    rel = jnp.asarray(rel_rotations)
    # The checks, the triangles and the trees run on the host and the steps take numpy
    # arrays as arguments: each eager JAX op here would cost a dispatch.
    weights = np.asarray(confidences, rel.dtype)
    bad = int(np.sum(~np.all(np.isfinite(np.asarray(rel_rotations)), (-2, -1))
                     | ~np.isfinite(weights)))
    if bad:
        # A solve would carry the NaNs into CG's stopping test, which then stops at once.
        log.warning("sparse_cara: %d of %d edges are not finite; returning identities",
                        bad, host_i.size)
        result = AveragingResult(jnp.broadcast_to(jnp.eye(3, dtype=rel.dtype),
                                                  (num_images, 3, 3)), jnp.asarray(False))
        return (result, SolveInfo(0, 0, 0, 0)) if return_info else result
    if options.weighting == "uniform":
        weights = np.ones_like(weights)
    robust_start = options.uses_robust_start(True)
    tree_weights, num_triangles = weights, 0
    if robust_start:
        scores, num_triangles = robust.cycle_consistency(rel, host_i, host_j, num_images,
                                                         options.robust_alpha_deg)
    # While the scores compute: the band and the tree's sorts.
    band = laplacian.band_order(host_i, host_j, num_images)
    order = edge_order(host_i, host_j, num_images)
    if robust_start:
        tree_weights = robust.tree_weights(tree_weights, scores)
    tree = SpanningTree(host_i, host_j, tree_weights, num_images, order)
    if cg_tol is None:
        cg_tol = ROBUST_CG_TOL if robust_start else CG_TOL
    graduated = options.resolved_schedule(True) == "graduated"
    rot, finite, counts = _solve_from_tree(
        tree.parent, tree.parent_edge, tree.flip, host_i, host_j, rel, weights, cg_tol, band,
        options=options, num_images=num_images, cg_maxiter=cg_maxiter,
        robust_start=robust_start, graduated=graduated)
    if graduated and options.outlier_threshold_deg is not None:
        rot, more, cg = _residual_filter(jnp.asarray(host_i), jnp.asarray(host_j), rel,
                                         jnp.asarray(weights), rot, cg_tol, options, num_images,
                                         cg_maxiter, band)
        counts = counts + jnp.asarray([0, 0, cg, more], jnp.int32)
        rot, still_finite = _jit_finite_or_identity(rot)
        finite = finite & still_finite
    # A forest's components are not tied together: not ok (a host bool, not an eager op).
    result = AveragingResult(rot, finite if tree.connected else jnp.asarray(False))
    if not return_info:
        return result
    return result, SolveInfo(num_triangles, *(int(c) for c in np.asarray(counts)))


_jit_finite_or_identity = jax.jit(finite_or_identity)


@functools.partial(jax.jit, static_argnames=("options", "num_images", "cg_maxiter",
                                             "robust_start", "graduated"))
def _solve_from_tree(parent, parent_edge, flip, edge_i, edge_j, rel, weights, cg_tol, band, *,
                     options, num_images, cg_maxiter, robust_start, graduated):
    """`sparse_cara`'s steps from the host's spanning tree, in one jitted call (the
    dispatches of separate calls cost as much as a step on the real graphs of
    `benchmarks/averaging.py`): the tree's rotations, the L1 steps where robust_start,
    then the "graduated" robust steps (`robust_stage`, without the residual filter) or
    the T steps. Returns `(rotations (identities where not finite), finite, counts)`,
    counts `[4]` int32: L1 steps, their CG iterations, the robust steps' CG iterations,
    robust steps (SolveInfo's order: one transfer)."""
    rotations = _tree_start(parent, parent_edge, flip, rel)
    l1_steps = l1_cg = jnp.zeros((), jnp.int32)
    if robust_start:
        rotations, l1_steps, l1_cg = l1_stage(edge_i, edge_j, rel, weights, rotations, options,
                                              num_images=num_images, cg_maxiter=cg_maxiter,
                                              band=band)
    if graduated:
        rotations, steps, cg = graduated_steps(edge_i, edge_j, rel, weights, rotations,
                                               options.robust_alpha_start_deg, cg_tol, options,
                                               num_images, cg_maxiter, band)
    else:
        rotations, cg = _sparse_cao(edge_i, edge_j, rel, weights, rotations, cg_tol, options,
                                    num_images=num_images, cg_maxiter=cg_maxiter, band=band)
        steps = jnp.asarray(options.num_iterations, jnp.int32)
    return (*finite_or_identity(rotations), jnp.stack([l1_steps, l1_cg, cg, steps]))


def graduated_steps(edge_i, edge_j, rel, weights, rotations, alpha_start_deg, cg_tol, options,
                    num_images, cg_maxiter=CG_MAXITER, band=None):
    """`robust_stage` with the "graduated" schedule of `options` (CaraOptions) from
    alpha_start_deg down to `graduated_alpha_end_deg()`: `(rotations, steps, CG
    iterations)`."""
    return robust_stage(
        edge_i, edge_j, rel, weights, rotations, alpha_start_deg,
        options.graduated_alpha_end_deg(), options.robust_decay, options.robust_tol_deg,
        cg_tol, robust_loss=options.robust, max_steps=options.robust_max_iterations,
        num_images=num_images, ridge=options.ridge, cg_maxiter=cg_maxiter, band=band)


def _residual_filter(edge_i, edge_j, rel, weights, rotations, cg_tol, options, num_images,
                     cg_maxiter, band=None):
    """COLMAP's residual filter after the "graduated" steps (`outlier_threshold_deg`):
    the edges whose residual exceeds it are dropped and the steps run again at the final
    alpha. Returns `(rotations, steps, CG iterations)`."""
    keep = residual_norms_deg(rotations, rel, edge_i, edge_j) <= options.outlier_threshold_deg
    if bool(jnp.all(keep)):
        return rotations, 0, 0
    return graduated_steps(edge_i, edge_j, rel, weights * keep, rotations,
                           options.graduated_alpha_end_deg(), cg_tol, options, num_images,
                           cg_maxiter, band)


def _np_residuals(rotations, rel, edge_i, edge_j):
    """`log(R_j^T R_e R_i)` `[E, 3]` in NumPy."""
    return Rotation.from_matrix(
        np.swapaxes(rotations[edge_j], -1, -2) @ rel @ rotations[edge_i]).as_rotvec()


def _pinned_solver(edge_i, edge_j, weights, num_images, root):
    """Factorises `L_w` with camera `root` pinned; returns `rhs [N, 3] -> d [N, 3]` (d_root = 0)."""
    n = num_images
    rows = np.concatenate([edge_i, edge_j, edge_i, edge_j])
    cols = np.concatenate([edge_j, edge_i, edge_i, edge_j])
    vals = np.concatenate([-weights, -weights, weights, weights])
    lap = scipy.sparse.csc_matrix((vals, (rows, cols)), (n, n))
    keep = np.flatnonzero(np.arange(n) != root)
    # A tiny ridge keeps the factorisation defined when weights vanish.
    sub = lap[keep][:, keep] + 1e-9 * scipy.sparse.identity(n - 1, format="csc")
    solve = scipy.sparse.linalg.factorized(sub.tocsc())

    def apply(rhs):
        d = np.zeros((n, 3))
        d[keep] = np.stack([solve(rhs[keep, k]) for k in range(3)], -1)
        return d

    return apply


def _weighted_step(edge_i, edge_j, weights, b, num_images, root):
    """`argmin_d sum_e w_e |d_j - d_i - b_e|^2`, d_root = 0. `[E], [E, 3] -> [N, 3]`."""
    wb = weights[:, None] * b
    rhs = np.zeros((num_images, 3))
    np.add.at(rhs, edge_j, wb)
    np.subtract.at(rhs, edge_i, wb)
    return _pinned_solver(edge_i, edge_j, weights, num_images, root)(rhs)


def classical_robust_averaging_edges(edge_i, edge_j, rel_rotations, weights, num_images, *,
                                     l1_iterations=5, l1_inner=10, irls_iterations=100,
                                     robust="gm", robust_alpha_deg=5.0, tol=1e-3):
    """Chatterjee & Govindu (2013/2018) robust rotation averaging, NumPy/SciPy on the host.

    edge_i, edge_j `[E]`, rel_rotations `[E, 3, 3]`, weights `[E]` (ones for
    the classical setting; they scale every stage). Stages:
    1. maximum-spanning-tree init (`SpanningTree`, root pinned as the gauge);
    2. up to `l1_iterations` L1 steps `min_d sum_e w_e |d_j - d_i - b_e|_2`
       (isotropic L1, solved by `l1_inner` IRLS sweeps), stopping when the
       mean update is below `tol` rad;
    3. up to `irls_iterations` IRLS steps with the weights of `robust`
       (`averaging_options.robust_weights`: Geman-McClure with scale
       robust_alpha_deg by default, or l1/2, ...), same stopping rule.
    `l1_iterations=0, robust=None` gives plain weighted Govindu Lie-algebra
    averaging (`irls_iterations` steps). Returns AveragingResult of numpy
    arrays `[N, 3, 3]`, ok.
    """
    check_robust(robust)
    edge_i, edge_j = np.asarray(edge_i), np.asarray(edge_j)
    rel = np.asarray(rel_rotations, np.float64)
    weights = np.asarray(weights, np.float64)
    tree = SpanningTree(edge_i, edge_j, weights, num_images)
    rot = chain_tree(tree.parent, tree.to_parent(rel))
    for _ in range(l1_iterations):
        b = _np_residuals(rot, rel, edge_i, edge_j)
        d = np.zeros((num_images, 3))
        for _ in range(l1_inner):
            r = np.linalg.norm(d[edge_j] - d[edge_i] - b, axis=-1)
            d = _weighted_step(edge_i, edge_j, weights / np.maximum(r, 1e-6), b, num_images,
                               tree.root)
        rot = rot @ Rotation.from_rotvec(d).as_matrix()
        if np.mean(np.linalg.norm(d, axis=-1)) < tol:
            break
    for _ in range(irls_iterations):
        b = _np_residuals(rot, rel, edge_i, edge_j)
        w = weights * robust_weights(np.sum(b * b, -1), robust, robust_alpha_deg)
        d = _weighted_step(edge_i, edge_j, w, b, num_images, tree.root)
        rot = rot @ Rotation.from_rotvec(d).as_matrix()
        if np.mean(np.linalg.norm(d, axis=-1)) < tol:
            break
    rot, finite = finite_or_identity(rot)
    return AveragingResult(rot, bool(finite) and tree.connected)
