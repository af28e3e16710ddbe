"""The weighted graph Laplacian of an edge list and its conjugate-gradient solve.

Every Lie-algebra step of the edge-list averagers (`sparse_averaging.sparse_cao`, the
L1 steps of `averaging.robust`) solves `(L_w + 11^T / N + ridge I) x = b` for x, b
`[N, 3]`: L_w the Laplacian of edge weights w `[E]`, applied by `segment_sum`
(memory O(N + E)); `11^T / N` fixes the gauge (the solve returns the mean-free
update) and the ridge keeps it finite where weights vanish.

Small graphs (at most DIRECT_MAX_N cameras) are solved directly instead: the dense
N x N matrix, its Cholesky factor and two triangular solves. Jacobi-preconditioned CG
needs more iterations the worse the graph is conditioned (the chain-like HoloLens
graph of `benchmarks/averaging.py`: 80-90 per step, a k-NN graph of as many cameras:
10-15), while the factorisation's N^3 / 3 flops do not depend on the graph or the
weights. Below the threshold the direct solve is never much slower than CG and much
faster on the real graphs; above it CG's O(E) iterations win on the k-NN graphs (the
threshold is measured in docs/averaging.md).
"""

import jax
import jax.numpy as jnp
from jax.scipy.linalg import cho_factor, cho_solve

# The most cameras solved by a dense Cholesky factorisation (`solve`); CG above.
DIRECT_MAX_N = 400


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
          guess=None):
    """`x = (L_w + 11^T / N + ridge I)^-1 rhs`: `(x [N, 3], iterations)`, iterations an
    int32 scalar (the CG iterations; 0 for the direct solve).

    direct: None, a dense Cholesky solve where `num_images <= DIRECT_MAX_N` (module
    docstring), Jacobi-preconditioned CG otherwise; True / False force one. CG starts
    from `guess` (None: 0; `_pcg`) and stops once `|rhs - A x| <= tol |rhs|`
    (Frobenius norms over the three columns) or after `maxiter` iterations; the direct
    solve ignores all three. Either is differentiable by implicit differentiation
    (`jax.lax.custom_linear_solve`): the gradient is one more solve with the same
    symmetric matrix (by the same factor, for the direct solve).
    """
    def matvec(x):
        return laplacian_matvec(x, weights, edge_i, edge_j, num_images, ridge)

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
