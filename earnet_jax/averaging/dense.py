"""Confidence-aware rotation averaging (CARA, paper Sec. 3.3) on dense image sets.

An image set of N images has the P = N(N-1)/2 edges of `pairs.pair_indices(N)`;
edge (i, j) carries `R_ij ~ R_j R_i^T` and a confidence `c_ij` in [0, 1].

- CAI: maximum spanning tree over the edge weights (Prim, jittable on the dense
  N x N weight matrix), rooted at the vertex of largest total weight; the
  absolute rotations are the relative rotations chained from the root.
- CAO (Algorithm 1): T Lie-algebra Gauss-Newton steps. `B^T W B = L_w (x) I_3`
  with L_w the weighted graph Laplacian, so each step is one N x N solve with
  three right-hand sides. The gauge (a common right factor of all R_i, i.e. a
  constant update dv) is fixed by adding the ones-projector `11^T / N`, which
  makes the solve return the mean-free (minimum-norm) update; `ridge * I`
  keeps it finite when weights vanish.

The options (T, weighting, robust loss, ridge, robust start) are
`averaging_options.CaraOptions`, shared with the edge-list solver
`sparse_averaging.sparse_cara`. With `robust_start=True` (off by default here: the
paper's ablations) the tree is taken over the weights times the edges' cycle
consistency and IRLS-L1 steps precede the T steps (`robust`, `l1_steps`).
The absolute rotations are world-to-camera and defined up to that gauge.
"""

import functools
import itertools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from earnet_jax import geometry
from earnet_jax import view_pairs as pairs
from earnet_jax.averaging import robust
from earnet_jax.averaging.options import finite_or_identity, resolve, robust_weights


class AveragingResult(NamedTuple):
    """Output of the rotation averagers.

    rotations: `[..., N, 3, 3]` world-to-camera absolute rotations (finite).
    ok: `[...]` bool, True when the view graph is connected under positive
        weights and the solve produced finite rotations.
    """

    rotations: jax.Array
    ok: jax.Array


def num_images_from_pairs(num_pairs):
    """N with N(N-1)/2 == num_pairs (static Python int)."""
    n = int(round((1 + math.sqrt(1 + 8 * num_pairs)) / 2))
    if n * (n - 1) // 2 != num_pairs:
        raise ValueError(f"{num_pairs} is not N(N-1)/2 for any N")
    return n


def edge_residuals(rotations, rel_rotations, edge_i, edge_j):
    """`db_e = log(R_j^T R_ij R_i)` for every edge. `[N, 3, 3], [E, 3, 3] -> [E, 3]`."""
    r_i = rotations[edge_i]
    r_j_t = jnp.swapaxes(rotations[edge_j], -1, -2)
    return geometry.log_so3(r_j_t @ rel_rotations @ r_i)


def chain_tree(parent, to_parent):
    """Absolute rotations from a rooted tree by pointer doubling.

    parent: `[N]` int, parent of each vertex (the root is its own parent).
    to_parent: `[N, 3, 3]`, `R_v R_parent(v)^T` (identity at the root).
    Returns `[N, 3, 3]` with the root at identity. ceil(log2 N) vectorised
    steps instead of N sequential ones; differentiable w.r.t. `to_parent`.
    """
    n = parent.shape[0]
    transform, ancestor = to_parent, parent
    # After k steps, transform_v = R_v R_{ancestor_v}^T with ancestor 2^k levels up.
    for _ in range(max(1, (n - 1).bit_length())):
        transform = transform @ transform[ancestor]
        ancestor = ancestor[ancestor]
    return transform


def prim_tree(weights):
    """Maximum spanning tree of a dense graph by Prim's algorithm (jittable).

    weights: `[N, N]` symmetric, non-negative, zero diagonal.
    Returns `(root, parent, connected)`: root = vertex of largest total weight,
    parent `[N]` int32 (root is its own parent), connected = every tree edge
    has positive weight. The tree is discrete: no gradient flows through it.
    """
    weights = jax.lax.stop_gradient(weights)
    n = weights.shape[0]
    root = jnp.argmax(jnp.sum(weights, -1)).astype(jnp.int32)
    in_tree = jnp.zeros(n, bool).at[root].set(True)
    inf = jnp.asarray(jnp.inf, weights.dtype)
    state = (in_tree, weights[root], jnp.full(n, root, jnp.int32), inf)

    def add_vertex(_, state):
        in_tree, best, parent, weakest = state
        candidate = jnp.where(in_tree, -jnp.inf, best)
        v = jnp.argmax(candidate).astype(jnp.int32)
        weakest = jnp.minimum(weakest, candidate[v])
        in_tree = in_tree.at[v].set(True)
        better = (weights[v] > best) & ~in_tree
        return (in_tree, jnp.where(better, weights[v], best), jnp.where(better, v, parent), weakest)

    _, _, parent, weakest = jax.lax.fori_loop(0, n - 1, add_vertex, state)
    return root, parent, weakest > 0


def _laplacian_system(weights, incidence, ridge):
    """`L_w + 11^T / N + ridge I`, `[N, N]`, from edge weights `[P]` and incidence `[P, N]`."""
    n = incidence.shape[1]
    lap = incidence.T @ (weights[:, None] * incidence)
    return lap + jnp.full((n, n), 1.0 / n, weights.dtype) + ridge * jnp.eye(n, dtype=weights.dtype)


def cao(rel_rotations, weights, init_rotations, options):
    """Confidence-aware optimisation (Algorithm 1) of one image set.

    rel_rotations: `[P, 3, 3]` in pair order; weights: `[P]` (>= 0);
    init_rotations: `[N, 3, 3]`; options: CaraOptions (its weighting is the
    caller's: the weights are given). Returns `[N, 3, 3]`. With `robust=None`
    the Laplacian is Cholesky-factored once; with a robust loss the weights are
    `weights * rho'(r)/r` from the current residuals, refactored every step.
    """
    n = init_rotations.shape[-3]
    edge_i, edge_j = pairs.pair_indices(n)
    incidence = _incidence(n, weights.dtype)
    loss, ridge = options.robust, options.ridge

    def step(factor, w, rotations):
        db = edge_residuals(rotations, rel_rotations, edge_i, edge_j)
        if loss is not None:
            w = w * robust_weights(jnp.sum(db * db, -1), loss, options.robust_alpha_deg)
            factor = jax.scipy.linalg.cho_factor(_laplacian_system(w, incidence, ridge))
        dv = jax.scipy.linalg.cho_solve(factor, incidence.T @ (w[:, None] * db))  # [N, 3]
        return rotations @ geometry.exp_so3(dv)

    factor = None
    if loss is None:
        factor = jax.scipy.linalg.cho_factor(_laplacian_system(weights, incidence, ridge))
    return jax.lax.fori_loop(0, options.num_iterations, lambda _, r: step(factor, weights, r),
                             init_rotations)


def _incidence(n, dtype):
    """`[P, N]` incidence of the complete graph: row e is -1 at i, +1 at j (B of Eq. 6)."""
    edge_i, edge_j = pairs.pair_indices(n)
    incidence = np.zeros((edge_i.size, n), np.float64)
    incidence[np.arange(edge_i.size), edge_i] = -1.0
    incidence[np.arange(edge_i.size), edge_j] = 1.0
    return jnp.asarray(incidence, dtype)


def l1_steps(rel_rotations, weights, init_rotations, options):
    """The robust start's IRLS-L1 steps on one image set, as `sparse_averaging.l1_stage`.

    rel_rotations `[P, 3, 3]`, weights `[P]` (they multiply the L1 weights
    `robust.l1_weights`), init_rotations `[N, 3, 3]` -> `[N, 3, 3]`. Stops once a
    step's mean update norm is below `options.l1_tol_deg`, at most
    `options.l1_iterations` steps, each an exact (Cholesky) solve. The loop has a
    fixed trip count with the steps after convergence masked out, so that it is
    differentiable.
    """
    n = init_rotations.shape[-3]
    edge_i, edge_j = pairs.pair_indices(n)
    incidence = _incidence(n, weights.dtype)
    tol = math.radians(options.l1_tol_deg)

    def step(_, state):
        rotations, done = state
        db = edge_residuals(rotations, rel_rotations, edge_i, edge_j)
        w = weights * robust.l1_weights(jnp.sum(db * db, -1), options.robust_alpha_deg)
        factor = jax.scipy.linalg.cho_factor(_laplacian_system(w, incidence, options.ridge))
        dv = jax.scipy.linalg.cho_solve(factor, incidence.T @ (w[:, None] * db))
        rotations = jnp.where(done, rotations, rotations @ geometry.exp_so3(dv))
        return rotations, done | (jnp.mean(jnp.sqrt(jnp.sum(dv * dv, -1))) < tol)

    return jax.lax.fori_loop(0, options.l1_iterations, step,
                             (init_rotations, jnp.zeros((), bool)))[0]


def cycle_tree_weights(rel_rotations, weights, alpha_deg):
    """Robust-start tree weights of one image set: `weights * (1 + cycle scores)` `[P]`
    over all N(N-1)/2 triangles of the complete graph (`robust.cycle_scores`)."""
    num_pairs = weights.shape[-1]
    n = num_images_from_pairs(num_pairs)
    index = np.zeros((n, n), np.int32)  # pair of (i, j), i < j
    index[pairs.pair_indices(n)] = np.arange(num_pairs)
    a, b, c = np.array(list(itertools.combinations(range(n), 3)), np.int32).reshape(-1, 3).T
    slots = np.stack([index[a, b], index[a, c], index[b, c]], 1)  # u < v < w: all i -> j
    scores = robust.cycle_scores(rel_rotations, np.arange(num_pairs), slots,
                                 np.zeros(num_pairs, bool), len(a),
                                 math.radians(robust.CYCLE_SCALE * alpha_deg))
    return weights * (1.0 + jax.lax.stop_gradient(scores))


def tree_init(rel_rotations, weights):
    """CAI for one set: `[P, 3, 3], [P] -> ([N, 3, 3], connected bool)`."""
    n = num_images_from_pairs(weights.shape[-1])
    root, parent, connected = prim_tree(pairs.pairs_to_dense(weights, n))
    dense_rel = pairs.pairs_to_dense(rel_rotations, n, 2, lambda r: jnp.swapaxes(r, -1, -2))
    # dense_rel[p, v] = R_v R_p^T for either order of p and v.
    to_parent = dense_rel[parent, jnp.arange(n)]
    to_parent = jnp.where((jnp.arange(n) == root)[:, None, None],
                          jnp.eye(3, dtype=rel_rotations.dtype), to_parent)
    return chain_tree(parent, to_parent), connected


def cara(rel_rotations, confidences, options=None, *, init="tree", key=None, **overrides):
    """Confidence-aware rotation averaging of image sets (CAI + CAO).

    rel_rotations: `[..., P, 3, 3]`, `R_ij ~ R_j R_i^T` in `pair_indices(N)` order.
    confidences: `[..., P]` in [0, 1].
    options: CaraOptions (None: its defaults), with `overrides` of its fields
        (`num_iterations`, `weighting`, `robust`, `robust_alpha_deg`, `ridge`,
        `robust_start`, `l1_iterations`, `l1_tol_deg`). The spanning tree and the
        connectivity check use the weighted edges (times the cycle consistency
        with `robust_start=True`, whose L1 steps then run from the start).
    init: "tree" (CAI), "random" (uniform random start, needs `key`; the
        paper's w/o-CAI ablation), or an array `[..., N, 3, 3]` of start rotations.
    Returns AveragingResult with rotations `[..., N, 3, 3]` and ok `[...]`.
    Where the solve is not finite the rotations are identity and ok is False.
    Differentiable w.r.t. rel_rotations and confidences (the tree gets no gradient).
    """
    options = resolve(options, **overrides)
    n = num_images_from_pairs(confidences.shape[-1])
    if isinstance(init, str):
        if init not in ("tree", "random"):
            raise ValueError(f"init must be 'tree', 'random' or an array, got {init!r}")
        if init == "random" and key is None:
            raise ValueError("init='random' needs a key")
        start = (None if init == "tree" else geometry.random_rotations(
            key, (*confidences.shape[:-1], n), rel_rotations.dtype))
    else:
        start = init
    return _cara(rel_rotations, confidences, start, options)


@functools.partial(jax.jit, static_argnames="options")
def _cara(rel_rotations, confidences, start, options):
    """`cara` with the start rotations `[..., N, 3, 3]` given (None: CAI tree)."""
    batch_shape = confidences.shape[:-1]
    p = confidences.shape[-1]
    n = num_images_from_pairs(p)
    rel = rel_rotations.reshape(-1, p, 3, 3)
    conf = confidences.reshape(-1, p)
    weights = conf if options.weighting == "confidence" else jnp.ones_like(conf)
    if start is not None:
        start = jnp.asarray(start, rel.dtype).reshape(-1, n, 3, 3)

    robust_start = options.uses_robust_start(False)

    def one_set(rel, w, start):
        tree_w = cycle_tree_weights(rel, w, options.robust_alpha_deg) if robust_start else w
        tree, connected = tree_init(rel, tree_w)
        if start is None:
            start = tree
        if robust_start:
            start = l1_steps(rel, w, start, options)
        rot, finite = finite_or_identity(cao(rel, w, start, options))
        return rot, connected & finite

    rot, ok = jax.vmap(one_set)(rel, weights, start)
    return AveragingResult(rot.reshape(*batch_shape, n, 3, 3), ok.reshape(batch_shape))

