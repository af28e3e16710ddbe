"""Rotation averaging of large scenes on an edge list (sparse view graph).

Edge e = (edge_i[e], edge_j[e]) carries `R_e ~ R_j R_i^T` and a weight in
[0, 1]; each unordered pair appears at most once. Two solvers:

- `sparse_cara`: CAI + CAO of `averaging` with the Laplacian applied by
  `segment_sum` and each step's solve done by Jacobi-preconditioned conjugate
  gradients (`jax.scipy.sparse.linalg.cg`, three right-hand sides as one
  block-diagonal system). Memory O(N + E). It solves the same system as the
  dense `averaging.cara` (`L_w + 11^T / N + ridge I`), so the two agree on
  complete graphs, with the same options (`averaging_options.CaraOptions`).
  The maximum spanning tree is found on the host (scipy).
- `classical_robust_averaging_edges`: Chatterjee & Govindu's robust averaging
  in NumPy/SciPy (tree init, L1 stage, IRLS with the robust losses of
  `averaging_options`, Geman-McClure by default).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
import scipy.sparse.linalg
from scipy.spatial.transform import Rotation

from earnet_jax import geometry
from earnet_jax.averaging.dense import AveragingResult, chain_tree, edge_residuals
from earnet_jax.averaging.options import (
    check_robust,
    finite_or_identity,
    resolve,
    robust_weights,
)


class SpanningTree:
    """Rooted maximum spanning tree (forest, if the edge list is disconnected) on the host.

    root: vertex of largest total weight. parent `[N]` (a root is its own
    parent), parent_edge `[N]` (edge index to the parent, -1 at roots), flip
    `[N]` (True when that edge is stored as (v, parent)), connected: True
    when the edges of positive weight connect all vertices.
    """

    def __init__(self, edge_i, edge_j, weights, num_images):
        edge_i, edge_j = np.asarray(edge_i), np.asarray(edge_j)
        weights = np.asarray(weights, np.float64)
        n = num_images
        total = np.bincount(edge_i, weights, n) + np.bincount(edge_j, weights, n)
        self.root = int(np.argmax(total))
        # csgraph drops zero entries, so a maximum tree over w is a minimum tree over 2 - w > 0.
        cost = scipy.sparse.coo_matrix((2.0 - np.clip(weights, 0.0, 1.0), (edge_i, edge_j)), (n, n))
        tree = scipy.sparse.csgraph.minimum_spanning_tree(cost.tocsr())
        _, pred = scipy.sparse.csgraph.breadth_first_order(tree, self.root, directed=False)
        # A disconnected edge list gives a forest: each other component gets its own root.
        num_comp, labels = scipy.sparse.csgraph.connected_components(tree, directed=False)
        for c in range(num_comp):
            members = np.flatnonzero(labels == c)
            if labels[self.root] != c:
                _, sub = scipy.sparse.csgraph.breadth_first_order(tree, members[0], directed=False)
                pred[members] = sub[members]
        vertices = np.arange(n)
        is_root = pred < 0
        self.parent = np.where(is_root, vertices, pred).astype(np.int32)
        ids = scipy.sparse.coo_matrix((np.arange(1, edge_i.size + 1), (edge_i, edge_j)), (n, n))
        ids = (ids + ids.T).tocsr()
        self.parent_edge = np.where(is_root, 0, np.asarray(ids[vertices, self.parent]).ravel() - 1)
        self.parent_edge = np.where(is_root, -1, self.parent_edge).astype(np.int32)
        self.flip = ~is_root & (edge_i[np.maximum(self.parent_edge, 0)] == vertices)
        positive = scipy.sparse.coo_matrix(
            (np.ones(int(np.sum(weights > 0))), (edge_i[weights > 0], edge_j[weights > 0])), (n, n))
        self.connected = scipy.sparse.csgraph.connected_components(positive, directed=False)[0] == 1

    def to_parent(self, rel_rotations):
        """`R_v R_parent(v)^T` per vertex from edge rotations `[E, 3, 3]` -> `[N, 3, 3]`."""
        xp = jnp if isinstance(rel_rotations, jax.Array) else np
        rel = rel_rotations[np.maximum(self.parent_edge, 0)]
        rel = xp.where(self.flip[:, None, None], xp.swapaxes(rel, -1, -2), rel)
        return xp.where((self.parent_edge < 0)[:, None, None], xp.eye(3, dtype=rel.dtype), rel)


def _laplacian_matvec(x, weights, edge_i, edge_j, num_images, ridge):
    """`(L_w + 11^T / N + ridge I) x` for x `[N, 3]` via segment sums."""
    flow = weights[:, None] * (x[edge_j] - x[edge_i])
    lap = (jax.ops.segment_sum(flow, edge_j, num_images)
           - jax.ops.segment_sum(flow, edge_i, num_images))
    return lap + jnp.mean(x, 0, keepdims=True) + ridge * x


def sparse_cao(edge_i, edge_j, rel_rotations, weights, init_rotations, options=None, *,
               num_images, cg_tol=1e-5, cg_maxiter=300, **overrides):
    """CAO on an edge list (jittable, differentiable).

    edge_i, edge_j: `[E]` int; rel_rotations `[E, 3, 3]`; weights `[E]`;
    init_rotations `[N, 3, 3]`; options: CaraOptions with `overrides` of its
    fields (its weighting is the caller's: the weights are given). Returns
    `[N, 3, 3]`. Each of the `num_iterations` steps is one CG solve (relative
    tolerance cg_tol, at most cg_maxiter iterations).
    """
    return _sparse_cao(edge_i, edge_j, rel_rotations, weights, init_rotations, cg_tol,
                       resolve(options, **overrides), num_images=num_images,
                       cg_maxiter=cg_maxiter)


@functools.partial(jax.jit, static_argnames=("options", "num_images", "cg_maxiter"))
def _sparse_cao(edge_i, edge_j, rel_rotations, weights, init_rotations, cg_tol, options, *,
                num_images, cg_maxiter):
    """`sparse_cao` with its options resolved (static: one compile per option set)."""
    robust, ridge = options.robust, options.ridge

    def step(_, rotations):
        db = edge_residuals(rotations, rel_rotations, edge_i, edge_j)
        w = weights
        if robust is not None:
            w = w * robust_weights(jnp.sum(db * db, -1), robust, options.robust_alpha_deg)
        rhs = (jax.ops.segment_sum(w[:, None] * db, edge_j, num_images)
               - jax.ops.segment_sum(w[:, None] * db, edge_i, num_images))
        diag = (jax.ops.segment_sum(w, edge_i, num_images)
                + jax.ops.segment_sum(w, edge_j, num_images) + 1.0 / num_images + ridge)
        dv, _ = jax.scipy.sparse.linalg.cg(
            lambda x: _laplacian_matvec(x, w, edge_i, edge_j, num_images, ridge), rhs,
            tol=cg_tol, maxiter=cg_maxiter, M=lambda x: x / diag[:, None])
        return rotations @ geometry.exp_so3(dv)

    return jax.lax.fori_loop(0, options.num_iterations, step, init_rotations)


def sparse_cara(edge_i, edge_j, rel_rotations, confidences, num_images, options=None, *,
                cg_tol=1e-5, cg_maxiter=300, **overrides):
    """CARA of one large scene on an edge list.

    edge_i, edge_j: `[E]` int; rel_rotations `[E, 3, 3]`; confidences `[E]`.
    options: CaraOptions (None: its defaults, as for the dense `averaging.cara`)
        with `overrides` of its fields; cg_tol, cg_maxiter: as `sparse_cao`.
    The spanning tree is built on the host from the (concrete) weights; for
    gradients call `SpanningTree` and `sparse_cao` directly.
    Returns AveragingResult with rotations `[N, 3, 3]`, ok `[]`.
    """
    options = resolve(options, **overrides)
    rel = jnp.asarray(rel_rotations)
    weights = jnp.asarray(confidences, rel.dtype)
    if options.weighting == "uniform":
        weights = jnp.ones_like(weights)
    edge_i, edge_j = jnp.asarray(edge_i, jnp.int32), jnp.asarray(edge_j, jnp.int32)
    tree = SpanningTree(np.asarray(edge_i), np.asarray(edge_j), np.asarray(weights), num_images)
    start = chain_tree(jnp.asarray(tree.parent), tree.to_parent(rel))
    rot, finite = finite_or_identity(sparse_cao(
        edge_i, edge_j, rel, weights, start, options, num_images=num_images, cg_tol=cg_tol,
        cg_maxiter=cg_maxiter))
    return AveragingResult(rot, finite & tree.connected)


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
