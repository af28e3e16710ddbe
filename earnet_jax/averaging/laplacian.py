"""The weighted graph Laplacian of an edge list and its conjugate-gradient solve.

Every Lie-algebra step of the edge-list averagers (`sparse_averaging.sparse_cao`, the
L1 steps of `averaging.robust`) solves `(L_w + 11^T / N + ridge I) x = b` for x, b
`[N, 3]`: L_w the Laplacian of edge weights w `[E]`, applied by `segment_sum`
(memory O(N + E)); `11^T / N` fixes the gauge (the solve returns the mean-free
update) and the ridge keeps it finite where weights vanish.
"""

import jax
import jax.numpy as jnp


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


def _pcg(matvec, rhs, diag, tol, maxiter):
    """Jacobi-preconditioned CG from x = 0: `(x, iterations)`. Stops once the residual
    norm is at most `tol` times that of `rhs` (all three columns together), or after
    `maxiter` iterations."""
    stop_sq = (tol * tol) * jnp.vdot(rhs, rhs)
    z = rhs / diag[:, None]
    state = (jnp.zeros_like(rhs), rhs, z, jnp.vdot(rhs, z), jnp.zeros((), jnp.int32))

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


def solve(weights, rhs, edge_i, edge_j, num_images, ridge, tol, maxiter):
    """`x = (L_w + 11^T / N + ridge I)^-1 rhs` by Jacobi-preconditioned CG: `(x [N, 3],
    iterations)`, iterations an int32 scalar.

    Each solve stops once `|rhs - A x| <= tol |rhs|` (Frobenius norms over the three
    columns) or after `maxiter` iterations. Differentiable by implicit differentiation
    (`jax.lax.custom_linear_solve`): the gradient is one more solve with the same
    symmetric matrix.
    """
    def matvec(x):
        return laplacian_matvec(x, weights, edge_i, edge_j, num_images, ridge)

    diag = jax.lax.stop_gradient(laplacian_diagonal(weights, edge_i, edge_j, num_images, ridge))
    return jax.lax.custom_linear_solve(
        matvec, rhs, lambda mv, b: _pcg(mv, b, diag, tol, maxiter), symmetric=True,
        has_aux=True)
