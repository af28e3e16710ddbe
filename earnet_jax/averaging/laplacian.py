"""The weighted graph Laplacian of an edge list and its conjugate-gradient solve.

Every Lie-algebra step of the edge-list averagers (`sparse_averaging.sparse_cao`, the
L1 steps of `averaging.robust`) solves `(L_w + 11^T / N + ridge I) x = b` for x, b
`[N, 3]`: L_w the Laplacian of edge weights w `[E]`, applied by `segment_sum`
(memory O(N + E)); `11^T / N` fixes the gauge (the solve returns the mean-free
update) and the ridge keeps it finite where weights vanish.

Small graphs (at most DIRECT_MAX_N cameras) are solved directly instead: the dense
N x N matrix, its Cholesky factor and two triangular solves. Graphs of any size whose
cameras can be ordered with a narrow band (`band_order`: video-like sequences, where
each frame is matched to its next ones) are solved directly by a block-tridiagonal
Cholesky factorisation in that order (`Band`): N b^2 flops for a band of b instead of
N^3 / 3, and no CG iterations however long the chain. Jacobi-preconditioned CG
needs more iterations the worse the graph is conditioned (the chain-like HoloLens
graph of `benchmarks/averaging.py`: 80-90 per step, a k-NN graph of as many cameras:
10-15), while the factorisation's N^3 / 3 flops do not depend on the graph or the
weights. Below the threshold the direct solve is never much slower than CG and much
faster on the real graphs; above it CG's O(E) iterations win on the k-NN graphs (the
threshold is measured in docs/averaging.md).
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from jax.scipy.linalg import cho_factor, cho_solve, solve_triangular

# The most cameras solved by a dense Cholesky factorisation (`solve`); CG above.
DIRECT_MAX_N = 400
# `band_order` keeps bands of at most BAND_MAX_ROWS rows (blocks of at least
# BAND_MIN_ROWS: each block costs a few LAPACK calls) that split more than
# BAND_MIN_CAMERAS cameras into at least BAND_MIN_BLOCKS blocks. Below that the dense
# factorisation is as fast; above, the band beats it (1.2-1.6x at 300-400 cameras) and
# CG on chain-like graphs by 1.7-47x (docs/averaging.md, "A banded direct solve").
BAND_MIN_CAMERAS = 256
BAND_MIN_ROWS = 32
BAND_MAX_ROWS = 128
BAND_MIN_BLOCKS = 5
# Blocks per iteration of the banded factorisation's and substitutions' scans: a loop
# iteration costs as much as a block's small LAPACK calls on CPU (unrolled 8, one solve
# on the HoloLens graph of `benchmarks/averaging.py`, 8 blocks, is 1.3x faster), and
# the compiled loop stays 8 blocks long for chains of any length.
BAND_UNROLL = 8


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Band:
    """An ordering of the cameras in which the Laplacian is block tridiagonal.

    position `[N]` int32: each camera's row in the ordering (reverse Cuthill-McKee of
    the edges); block: rows per block (static under jit), at least the ordering's
    bandwidth, so that every edge joins two rows of one block or of two consecutive ones.
    """

    position: jax.Array
    block: int = dataclasses.field(metadata=dict(static=True))


def band_order(edge_i, edge_j, num_images):
    """The Band of an edge list `[E]`, `[E]` (host, scipy), or None where the dense or CG
    solve is as fast: at most BAND_MIN_CAMERAS cameras, or a reverse Cuthill-McKee
    bandwidth that needs blocks of more than BAND_MAX_ROWS rows or leaves fewer than
    BAND_MIN_BLOCKS of them."""
    edge_i, edge_j = np.asarray(edge_i), np.asarray(edge_j)
    n = num_images
    if edge_i.size == 0 or n <= BAND_MIN_CAMERAS:
        return None
    both = np.concatenate([edge_i, edge_j])
    adjacency = scipy.sparse.csr_matrix(
        (np.ones(both.size, np.int8), (both, np.concatenate([edge_j, edge_i]))), (n, n))
    order = scipy.sparse.csgraph.reverse_cuthill_mckee(adjacency, symmetric_mode=True)
    position = np.empty(n, np.int32)
    position[order] = np.arange(n, dtype=np.int32)
    width = int(np.max(np.abs(position[edge_i] - position[edge_j])))
    block = max(-(-width // 8) * 8, BAND_MIN_ROWS)  # whole vector lanes
    if block > BAND_MAX_ROWS or -(-n // block) < BAND_MIN_BLOCKS:
        return None
    return Band(position, block)


def laplacian_matvec(x, weights, edge_i, edge_j, num_images, ridge):
    """`(L_w + 11^T / N + ridge I) x` for x `[N, 3]` via segment sums."""
    flow = weights[:, None] * (x[edge_j] - x[edge_i])
    lap = (jax.ops.segment_sum(flow, edge_j, num_images)
           - jax.ops.segment_sum(flow, edge_i, num_images))
    return lap + jnp.mean(x, 0, keepdims=True) + ridge * x


def laplacian_diagonal(weights, edge_i, edge_j, num_images, ridge):
    """Diagonal `[N]` of `L_w + 11^T / N + ridge I` (the Jacobi preconditioner)."""
    return (jax.ops.segment_sum(weights, edge_i, num_images)
            + jax.ops.segment_sum(weights, edge_j, num_images) + 1.0 / num_images + ridge)


def dense_matrix(weights, edge_i, edge_j, num_images, ridge):
    """`L_w + 11^T / N + ridge I` as a dense `[N, N]` array (for the direct solve)."""
    n = num_images
    a = jnp.full((n, n), 1.0 / n, weights.dtype)
    a = a.at[edge_i, edge_j].add(-weights).at[edge_j, edge_i].add(-weights)
    degree = jax.ops.segment_sum(weights, edge_i, n) + jax.ops.segment_sum(weights, edge_j, n)
    return a + jnp.diag(degree + ridge)


def _band_blocks(weights, edge_i, edge_j, num_images, ridge, band):
    """Diagonal and sub-diagonal blocks `[K, b, b]` (block k's rows against block k - 1's
    columns, zero at k = 0) of `P (L_w + ridge I + e_0 e_0^T) P^T`, P the Band's
    ordering, padded to K b rows by identity rows; e_0, the ordering's first camera, is
    pinned so that the matrix stays banded (the gauge term 11^T / N is not) and
    definite (`_band_solve` adds back the difference)."""
    b, n = band.block, num_images
    k = -(-n // b)
    p_i, p_j = band.position[edge_i], band.position[edge_j]
    high, low = jnp.maximum(p_i, p_j), jnp.minimum(p_i, p_j)
    same = high // b == low // b
    inner = jnp.where(same, -weights, 0.0)
    diagonal = (jnp.zeros((k, b, b), weights.dtype)
                .at[high // b, high % b, low % b].add(inner)
                .at[low // b, low % b, high % b].add(inner))
    sub = jnp.zeros((k, b, b), weights.dtype).at[high // b, high % b, low % b].add(
        jnp.where(same, 0.0, -weights))
    degree = (jax.ops.segment_sum(weights, edge_i, n)
              + jax.ops.segment_sum(weights, edge_j, n) + ridge)
    rows = jnp.ones(k * b, weights.dtype).at[band.position].set(degree).at[0].add(1.0)
    return diagonal + rows.reshape(k, b)[:, :, None] * jnp.eye(b, dtype=weights.dtype), sub


def _band_cholesky(diagonal, sub):
    """Block Cholesky factor of a block-tridiagonal matrix: its diagonal blocks `[K, b,
    b]` (lower triangular) and sub-diagonal blocks `[K, b, b]` (zero at k = 0)."""
    def step(previous, blocks):
        d, s = blocks
        c = solve_triangular(previous, s.T, lower=True).T  # s previous^-T
        factor = jnp.linalg.cholesky(d - c @ c.T)
        return factor, (factor, c)

    b = diagonal.shape[-1]
    _, (factors, coupling) = jax.lax.scan(step, jnp.eye(b, dtype=diagonal.dtype),
                                          (diagonal, sub), unroll=BAND_UNROLL)
    return factors, coupling


def _band_substitute(factors, coupling, rhs):
    """`x = (F F^T)^-1 rhs` for the block factor F of `_band_cholesky` and rhs `[K, b, m]`:
    forward, then backward block substitution."""
    def forward(previous, blocks):
        f, c, r = blocks
        y = solve_triangular(f, r - c @ previous, lower=True)
        return y, y

    def backward(following, blocks):
        f, c_next, y = blocks
        x = solve_triangular(f, y - c_next.T @ following, lower=True, trans=1)
        return x, x

    zero = jnp.zeros(rhs.shape[1:], rhs.dtype)
    _, y = jax.lax.scan(forward, zero, (factors, coupling, rhs), unroll=BAND_UNROLL)
    following = jnp.concatenate([coupling[1:], jnp.zeros_like(coupling[:1])])
    _, x = jax.lax.scan(backward, zero, (factors, following, y), reverse=True,
                        unroll=BAND_UNROLL)
    return x


def _band_solve(factors, coupling, rhs, band, num_images):
    """`(L_w + 11^T / N + ridge I)^-1 rhs` `[N, m]` from the block factor of the pinned,
    ordered matrix M (`_band_blocks`): that matrix is `M + U C U^T`, U = [1 / sqrt(N),
    e_0] and C = diag(1, -1), so Woodbury's identity gives the solve from M's with two
    more columns and a 2 x 2 system (float32: as accurate as the dense factorisation,
    `tests/test_robust_averaging.py`)."""
    k, b = factors.shape[0], band.block
    n, m = num_images, rhs.shape[-1]
    u = (jnp.zeros((k * b, 2), rhs.dtype).at[band.position, 0].set(1.0 / math.sqrt(n))
         .at[0, 1].set(1.0))
    padded = jnp.zeros((k * b, m), rhs.dtype).at[band.position].set(rhs)
    both = _band_substitute(factors, coupling,
                            jnp.concatenate([padded, u], -1).reshape(k, b, m + 2))
    both = both.reshape(k * b, m + 2)
    y, mu = both[:, :m], both[:, m:]
    capacitance = jnp.diag(jnp.asarray([1.0, -1.0], rhs.dtype)) + u.T @ mu
    x = y - mu @ jnp.linalg.solve(capacitance, u.T @ y)
    return x[band.position]


def _pcg(matvec, rhs, diag, tol, maxiter, guess=None):
    """Jacobi-preconditioned CG: `(x, iterations)`. Starts from x = 0, or from `guess`
    scaled by c minimising the A-norm error of `c guess` (`c = <g, b> / <g, A g>`,
    one matvec; never worse than 0 in that norm). Stops once the residual norm is at
    most `tol` times that of `rhs` (all three columns together), or after `maxiter`
    iterations."""
    stop_sq = (tol * tol) * jnp.vdot(rhs, rhs)
    x, r = jnp.zeros_like(rhs), rhs
    if guess is not None:
        a_guess = matvec(guess)
        c = jnp.vdot(guess, rhs) / jnp.maximum(jnp.vdot(guess, a_guess),
                                               jnp.finfo(rhs.dtype).tiny)
        x, r = c * guess, rhs - c * a_guess
    z = r / diag[:, None]
    state = (x, r, z, jnp.vdot(r, z), jnp.zeros((), jnp.int32))

    def not_done(state):
        _, r, _, _, k = state
        return (k < maxiter) & (jnp.vdot(r, r) > stop_sq)

    def iterate(state):
        x, r, p, rz, k = state
        ap = matvec(p)
        step = rz / jnp.vdot(p, ap)
        x, r = x + step * p, r - step * ap
        z = r / diag[:, None]
        rz_next = jnp.vdot(r, z)
        return x, r, z + (rz_next / rz) * p, rz_next, k + 1

    x, _, _, _, iterations = jax.lax.while_loop(not_done, iterate, state)
    return x, iterations


def solve(weights, rhs, edge_i, edge_j, num_images, ridge, tol, maxiter, direct=None,
          guess=None, band=None):
    """`x = (L_w + 11^T / N + ridge I)^-1 rhs`: `(x [N, 3], iterations)`, iterations an
    int32 scalar (the CG iterations; 0 for the direct solves).

    band: a Band of the edges (`band_order`): the block-tridiagonal factorisation in its
    order, whatever `direct` says. Otherwise direct: None, a dense Cholesky solve where
    `num_images <= DIRECT_MAX_N` (module docstring), Jacobi-preconditioned CG otherwise;
    True / False force one. CG starts from `guess` (None: 0; `_pcg`) and stops once
    `|rhs - A x| <= tol |rhs|` (Frobenius norms over the three columns) or after
    `maxiter` iterations; the direct solves ignore all three. Each is differentiable by
    implicit differentiation (`jax.lax.custom_linear_solve`): the gradient is one more
    solve with the same symmetric matrix (by the same factor, for the direct solves).
    """
    def matvec(x):
        return laplacian_matvec(x, weights, edge_i, edge_j, num_images, ridge)

    if band is not None:
        factors, coupling = _band_cholesky(*_band_blocks(
            jax.lax.stop_gradient(weights), edge_i, edge_j, num_images, ridge, band))

        def band_solve(_, b):
            return _band_solve(factors, coupling, b, band, num_images), jnp.zeros((), jnp.int32)

        return jax.lax.custom_linear_solve(matvec, rhs, band_solve, symmetric=True,
                                           has_aux=True)
    if num_images <= DIRECT_MAX_N if direct is None else direct:
        factor = cho_factor(jax.lax.stop_gradient(
            dense_matrix(weights, edge_i, edge_j, num_images, ridge)), lower=True)

        def direct_solve(_, b):
            return cho_solve(factor, b), jnp.zeros((), jnp.int32)

        return jax.lax.custom_linear_solve(matvec, rhs, direct_solve, symmetric=True,
                                           has_aux=True)
    diag = jax.lax.stop_gradient(laplacian_diagonal(weights, edge_i, edge_j, num_images, ridge))
    guess = None if guess is None else jax.lax.stop_gradient(guess)
    return jax.lax.custom_linear_solve(
        matvec, rhs, lambda mv, b: _pcg(mv, b, diag, tol, maxiter, guess), symmetric=True,
        has_aux=True)
