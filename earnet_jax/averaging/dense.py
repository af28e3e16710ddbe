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

The options (T, weighting, robust loss, ridge) are `averaging_options.CaraOptions`,
shared with the edge-list solver `sparse_averaging.sparse_cara`.
The absolute rotations are world-to-camera and defined up to that gauge.
"""

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from earnet_jax import geometry
from earnet_jax import view_pairs as pairs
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
    incidence = np.zeros((edge_i.size, n), np.float64)  # row e: -1 at i, +1 at j (B of Eq. 6)
    incidence[np.arange(edge_i.size), edge_i] = -1.0
    incidence[np.arange(edge_i.size), edge_j] = 1.0
    incidence = jnp.asarray(incidence, weights.dtype)
    robust, ridge = options.robust, options.ridge

    def step(factor, w, rotations):
        db = edge_residuals(rotations, rel_rotations, edge_i, edge_j)
        if robust is not None:
            w = w * robust_weights(jnp.sum(db * db, -1), robust, options.robust_alpha_deg)
            factor = jax.scipy.linalg.cho_factor(_laplacian_system(w, incidence, ridge))
        dv = jax.scipy.linalg.cho_solve(factor, incidence.T @ (w[:, None] * db))  # [N, 3]
        return rotations @ geometry.exp_so3(dv)

    factor = None
    if robust is None:
        factor = jax.scipy.linalg.cho_factor(_laplacian_system(weights, incidence, ridge))
    return jax.lax.fori_loop(0, options.num_iterations, lambda _, r: step(factor, weights, r),
                             init_rotations)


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
        (`num_iterations`, `weighting`, `robust`, `robust_alpha_deg`, `ridge`).
        The spanning tree and the connectivity check use the weighted edges.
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

    def one_set(rel, w, start):
        tree, connected = tree_init(rel, w)
        if start is None:
            start = tree
        rot, finite = finite_or_identity(cao(rel, w, start, options))
        return rot, connected & finite

    rot, ok = jax.vmap(one_set)(rel, weights, start)
    return AveragingResult(rot.reshape(*batch_shape, n, 3, 3), ok.reshape(batch_shape))

