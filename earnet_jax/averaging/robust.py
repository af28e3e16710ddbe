"""Parts of the robust start of the rotation averagers, for weights that do not flag
outliers: cycle consistency of the edges and the weights of the L1 stage.

With uniform weights the maximum spanning tree of CAI is arbitrary: at 10 % outlier
edges it crosses dozens of them, every camera below such an edge starts off by a
random rotation, and a redescending IRLS (Geman-McClure, Cauchy) from there keeps
those errors (the outliers' weights vanish on both sides). Two parts fix the start:

- Cycle consistency (`cycle_consistency`): edge e scores `sum_t exp(-theta_t^2 /
  (2 s^2))` over the triangles t it lies on, theta_t the angle of the rotation
  composed around t (0 for three exact edges), s = `CYCLE_SCALE` x alpha. A triangle
  with a wrong edge is far from identity, so inlier edges score high, outliers near
  0; the spanning tree over `weights * (1 + score)` (`tree_weights`) takes an outlier
  only where no consistent edge crosses the same cut. Triangles are listed on the
  host (`triangles`), scored in JAX.
- IRLS-L1 (`l1_weights`): Chatterjee & Govindu's L1 stage, relinearised at every
  step: weights `w_e / max(|r_e|, L1_MIN_RESIDUAL x alpha)` from the current
  residuals, one Lie-algebra solve per step. L1 pulls the cameras below the tree's
  wrong edges back, which L2 and the redescending losses do not.

The solvers run both before their T steps where `CaraOptions.uses_robust_start` says
so: `sparse_averaging.l1_stage` on edge lists, `averaging.cao`'s L1 steps on image sets.
"""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

# Scale of the cycle kernel, in units of alpha: three inlier edges with residuals
# ~alpha compose to ~sqrt(3) alpha.
CYCLE_SCALE = 2.0
# Out-edges per vertex that open triangles, so that dense graphs stay O(N) wedges.
MAX_OUT_DEGREE = 16
# Wedges per host chunk of `triangles` (bounds its temporary memory).
_WEDGE_CHUNK = 1 << 22
# The largest N^2 for which `triangles` finds closing edges in a dense table (16 MB).
_TABLE_MAX_ENTRIES = 1 << 22
# L1 weights 1 / max(|r|, L1_MIN_RESIDUAL alpha): quadratic below (Huber-like), so
# exact edges stay finite and the linear systems well scaled.
L1_MIN_RESIDUAL = 0.1


class Triangles(NamedTuple):
    """Triangles of an undirected edge list, in the order of `triangles` (numpy).

    order `[E]`: the edges sorted by (tail, head), each oriented from its lower-rank
    end (tail) to its higher-rank end (head); slots `[T, 3]`: positions in that
    order of (e_uv, e_uw, e_vw), u -> v -> w in rank; reversed `[E]`, per position:
    the edge is stored (edge_i, edge_j) as head -> tail.
    """

    order: np.ndarray
    slots: np.ndarray
    reversed: np.ndarray

    def edges(self):
        """Edge ids `[T, 3]` of (e_uv, e_uw, e_vw)."""
        return self.order[self.slots]


def triangles(edge_i, edge_j, num_images, max_out_degree=MAX_OUT_DEGREE):
    """Triangles of an undirected edge list `[E]`, `[E]`, listed on the host: Triangles.

    Vertices are ranked by (degree, index), each edge oriented from its lower rank to
    its higher, and each vertex opens triangles (wedges of two out-edges closed by a
    third edge) with its first `max_out_degree` out-edges only: all triangles when no
    vertex has more, O(N max_out_degree^2) work and memory however dense the graph.
    A wedge's closing edge is looked up in an N x N table of edge positions where that
    has at most _TABLE_MAX_ENTRIES entries (a gather: 3x faster than the binary search
    of larger graphs on the 7-Scenes graph of `benchmarks/averaging.py`).
    """
    edge_i, edge_j = np.asarray(edge_i, np.int64), np.asarray(edge_j, np.int64)
    n, num_edges = num_images, edge_i.size
    degree = np.bincount(edge_i, minlength=n) + np.bincount(edge_j, minlength=n)
    rank = np.empty(n, np.int64)
    rank[np.argsort(degree, kind="stable")] = np.arange(n)
    rank_i, rank_j = rank[edge_i], rank[edge_j]
    key = np.minimum(rank_i, rank_j) * n + np.maximum(rank_i, rank_j)
    order = np.argsort(key)  # the pairs are unique: sorted rows by tail, heads ascending
    key = key[order]
    tail, head = key // n, key % n
    reversed_ = rank_i[order] > rank_j[order]
    row_start = np.searchsorted(tail, np.arange(n + 1))
    slot = np.arange(num_edges) - row_start[tail]
    row_len = np.minimum(np.diff(row_start), max_out_degree)[tail]
    # Wedge (p, q): slots p < q of one row, both within the row's first max_out_degree.
    later = np.where(slot < max_out_degree, np.maximum(row_len - slot - 1, 0), 0)
    ends = np.cumsum(later)
    table = None  # position + 1 of each (tail, head); 0: no edge
    if n * n <= _TABLE_MAX_ENTRIES:
        table = np.zeros(n * n, np.int32)
        table[key] = np.arange(1, num_edges + 1, dtype=np.int32)
    found = []
    p0 = 0
    while p0 < num_edges:
        p1 = int(np.searchsorted(ends, ends[p0] - later[p0] + _WEDGE_CHUNK, "right"))
        p1 = min(max(p1, p0 + 1), num_edges)
        counts = later[p0:p1]
        p = np.repeat(np.arange(p0, p1), counts)
        q = p + 1 + np.arange(p.size) - np.repeat(np.cumsum(counts) - counts, counts)
        closing = head[p] * n + head[q]
        if table is not None:
            pos = table[closing] - 1
            hit = np.flatnonzero(pos >= 0)
        else:
            pos = np.minimum(np.searchsorted(key, closing), num_edges - 1)
            hit = np.flatnonzero(key[pos] == closing)
        found.append(np.stack([p[hit], q[hit], pos[hit]], 1).astype(np.int32))
        p0 = p1
    slots = np.concatenate(found) if found else np.zeros((0, 3), np.int32)
    return Triangles(order.astype(np.int32), slots, reversed_)


def cycle_scores(rel_rotations, order, slots, reversed_, count, scale):
    """Per-edge sums `[E]` of the cycle kernel `exp(-theta^2 / (2 scale^2))` over the
    triangles (order, slots, reversed as Triangles; only the first `count` rows of
    slots, the rest padding); rel_rotations `[E, 3, 3]`, scale in radians. Jittable,
    vmappable."""
    rel = rel_rotations[order]
    rel = jnp.where(reversed_[:, None, None], jnp.swapaxes(rel, -1, -2), rel)  # tail -> head
    # Slots p < q of one row first: in the sorted order these gathers are nearly local.
    r_uv, r_uw, r_vw = (rel[slots[:, k]] for k in range(3))
    # tr(R_uw^T R_vw R_uv): the cycle u -> v -> w -> u, identity for exact edges. As 27
    # fused products over the triangles: XLA's batched 3 x 3 matmul is 2.5x slower on CPU.
    trace = sum(r_uw[:, a, b] * r_vw[:, a, c] * r_uv[:, c, b]
                for a in range(3) for b in range(3) for c in range(3))
    cos = jnp.clip(0.5 * (trace - 1.0), -1.0, 1.0)
    kernel = jnp.where(jnp.arange(slots.shape[0]) < count,
                       jnp.exp(-0.5 * (jnp.arccos(cos) / scale) ** 2), 0.0)
    by_position = jax.ops.segment_sum(jnp.repeat(kernel, 3), slots.reshape(-1), order.shape[0])
    return jnp.zeros_like(by_position).at[order].set(by_position)


def cycle_consistency(rel_rotations, edge_i, edge_j, num_images, alpha_deg):
    """Cycle-consistency scores of the edges (module docstring): `(scores [E], number of
    triangles)` from rel_rotations `[E, 3, 3]`; the triangles are listed on the host,
    and the scores are a JAX array still being computed when this returns (a caller
    can do host work meanwhile; `tree_weights` reads them).

    The triangles are padded to a multiple of an eighth of a power of two (so that
    graphs of similar size share one compiled scorer, at most 1/8 of it padding).
    """
    tri = triangles(edge_i, edge_j, num_images)
    count = tri.slots.shape[0]
    if count == 0:
        return np.zeros(np.size(edge_i), np.float32), 0
    step = 1 << max(7, count.bit_length() - 3)
    size = -(-count // step) * step
    slots = np.zeros((size, 3), np.int32)
    slots[:count] = tri.slots
    scores = _jit_cycle_scores(jnp.asarray(rel_rotations), tri.order, slots, tri.reversed,
                               count, math.radians(CYCLE_SCALE * alpha_deg))
    return scores, count


_jit_cycle_scores = jax.jit(cycle_scores)


def tree_weights(weights, scores):
    """Spanning-tree weights `[E]` in [0, 1]: `weights * (1 + scores)`, scaled to max 1.
    Edges of zero weight stay at zero (the connectivity check counts positive ones);
    non-finite scores (from non-finite rotations) count as 0."""
    scores = np.nan_to_num(np.asarray(scores, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    w = np.asarray(weights, np.float64) * (1.0 + scores)
    return w / max(float(np.max(w, initial=0.0)), np.finfo(np.float64).tiny)


def l1_weights(residual_sq, alpha_deg):
    """IRLS weights of the L1 loss `1 / max(|r|, L1_MIN_RESIDUAL alpha)` from squared
    residual norms `[...]` (radians^2)."""
    floor = math.radians(L1_MIN_RESIDUAL * alpha_deg)
    return jax.lax.rsqrt(jnp.maximum(residual_sq, floor * floor))
