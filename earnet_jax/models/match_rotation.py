"""Relative rotations fitted to the mutual matches of two feature maps.

`benchmarks/match_fit.py` found that the frozen ImageNet features of Lite0's stride-8
unit, matched by mutual nearest neighbour, hold the HoloLens validation pairs'
rotations better than the trained pair head (docs/experiments.md, "Rotations fitted to
the encoder's own matches"). These functions are that fit in JAX, so that a pair head
can start from it (`model.match_base`): nothing here is learned, and no gradient flows
through it (argmax matches).

Cells are (y, x) in units of feature cells, cell centres at index + 0.5. A camera of
focal length `focal` (in image widths: focal length in pixels over image width in
pixels) and square pixels, principal point at the image centre, sees cell (y, x) of a
`h x w` map along `((x - w/2) / (focal w), (y - h/2) / (focal w), 1)` (x right, y down,
z forward: `data.intrinsics`' convention).
"""

import jax
import jax.numpy as jnp

# A pair with fewer mutual matches than this keeps the identity: three points fix a
# rotation, and a handful of matches on a blank wall fix nothing.
MIN_MATCHES = 8


def _parabola_offset(before, peak, after, inside):
    """Sub-cell offset of a peak from its two neighbours, in [-0.5, 0.5]; 0 at a border."""
    curvature = before - 2 * peak + after
    flat = jnp.abs(curvature) <= 1e-9
    offset = 0.5 * (before - after) / jnp.where(flat, 1.0, curvature)
    return jnp.where(flat | ~inside, 0.0, jnp.clip(offset, -0.5, 0.5))


def _subcell_peak(q, h, w, best):
    """Scores `[..., h w]` over a row-major `h x w` grid and their argmax `best [...]` ->
    the peak's (y, x) `[..., 2]` float32 in cells (centres at index + 0.5), placed by a
    parabola through its neighbours in each direction."""
    py, px = jnp.divmod(best, w)

    def at(y, x):
        index = jnp.clip(y, 0, h - 1) * w + jnp.clip(x, 0, w - 1)
        return jnp.take_along_axis(q, index[..., None], -1)[..., 0]

    peak = at(py, px)
    oy = _parabola_offset(at(py - 1, px), peak, at(py + 1, px), (py > 0) & (py < h - 1))
    ox = _parabola_offset(at(py, px - 1), peak, at(py, px + 1), (px > 0) & (px < w - 1))
    return jnp.stack([py + 0.5 + oy, px + 0.5 + ox], -1).astype(jnp.float32)


def cell_grid(h, w):
    """Cell centres `[h w, 2]` float32 (y, x) of an `h x w` map, row-major."""
    y, x = jnp.meshgrid(jnp.arange(h) + 0.5, jnp.arange(w) + 0.5, indexing="ij")
    return jnp.stack([y, x], -1).reshape(h * w, 2).astype(jnp.float32)


def mutual_matches(q, w):
    """Correlations `[M, K, K]` of the K = h w cells of two maps (row-major, `w` columns)
    -> (each first-image cell's match in the second map `[M, K, 2]` (y, x), placed to
    sub-cell precision by a parabola through its peak's neighbours; mutual `[M, K]`
    bool: the second cell's best match is that first cell)."""
    k = q.shape[-1]
    forward, backward = jnp.argmax(q, -1), jnp.argmax(q, -2)  # [M, K] each
    mutual = jnp.take_along_axis(backward, forward, -1) == jnp.arange(k)
    return _subcell_peak(q, k // w, w, forward), mutual


def fine_cells(h, w, r):
    """Integer (y, x) `[h w r r, 2]` of the r x r fine cells of each cell of an `h x w`
    coarse map, coarse cells row-major, children row-major within each (the order of
    `refined_matches`' first-map cells, which are these + 0.5)."""
    child = jnp.stack(jnp.meshgrid(jnp.arange(r), jnp.arange(r), indexing="ij"), -1)
    return (jnp.floor(cell_grid(h, w))[:, None] * r + child.reshape(-1, 2)).astype(
        jnp.int32).reshape(-1, 2)


def refined_matches(second, f_i, f_j, radius=1):
    """Coarse matches refined on finer feature maps, cell by cell.

    `second [M, h w, 2]` are the matches (y, x, coarse cells) of the `h x w` cells of a
    coarse map (`mutual_matches`); `f_i, f_j [M, r h, r w, C]` L2-normalised features of
    the two images `r` times finer. Each coarse cell's r x r fine cells are matched in
    the second map within `radius` fine cells of where the coarse match puts them
    (argmax of the cosine, placed to sub-cell precision by a parabola) -> (first-map fine
    cells `[h w r r, 2]`, their matches `[M, h w r r, 2]`, both (y, x) in fine cells,
    child-major within each coarse cell; valid `[M, h w r r]` bool: the searched peak
    lies inside the second map).

    `benchmarks/match_fit.py --refine_unit` measures what the finer matches give the
    fits. Memory: `M h w r^2 (2 radius + 1)^2 C` floats for the gathered windows.
    """
    m, hf, wf, c = f_i.shape
    k = second.shape[1]
    r = round((hf * wf / k) ** 0.5)
    h, w = hf // r, wf // r
    if h * w != k or h * r != hf or w * r != wf:
        raise ValueError(f"fine maps {hf} x {wf} are not an integer multiple of the "
                         f"coarse map's {k} cells")
    first_cells = fine_cells(h, w, r)
    first = first_cells + 0.5
    shift = jnp.repeat((second - cell_grid(h, w)) * r, r * r, axis=1)  # [M, K r r, 2]
    centre = jnp.floor(first + shift).astype(jnp.int32)
    side = 2 * radius + 1
    window = jnp.stack(jnp.meshgrid(*(jnp.arange(side) - radius,) * 2, indexing="ij"), -1)
    cells = centre[:, :, None] + window.reshape(-1, 2)  # [M, K r r, S, 2]
    inside = ((cells >= 0) & (cells < jnp.array([hf, wf]))).all(-1)
    index = jnp.clip(cells[..., 0], 0, hf - 1) * wf + jnp.clip(cells[..., 1], 0, wf - 1)
    own = f_i.reshape(m, -1, c)[:, first_cells[:, 0] * wf + first_cells[:, 1]]
    others = jax.vmap(lambda f, i: f[i])(f_j.reshape(m, -1, c), index)  # [M, K r r, S, C]
    q = jnp.where(inside, jnp.einsum("mkc,mksc->mks", own, others), -2.0)
    best = jnp.argmax(q, -1)
    matched = centre - radius + _subcell_peak(q, side, side, best)
    valid = jnp.take_along_axis(inside, best[..., None], -1)[..., 0]
    return first, matched, valid


def bearings(cells, h, w, focal):
    """Unit rays `[..., 3]` of cells `[..., 2]` (y, x) of an `h x w` map."""
    x = (cells[..., 1] - w / 2) / (focal * w)
    y = (cells[..., 0] - h / 2) / (focal * w)
    rays = jnp.stack([x, y, jnp.ones_like(x)], -1)
    return rays / jnp.linalg.norm(rays, axis=-1, keepdims=True)


def pixel_bearings(cells, map_hw, image_hw, k):
    """Unit rays `[..., 3]` of cells `[..., 2]` (y, x) of an `h x w` map of images of
    `image_hw` pixels with intrinsics `k [..., 3, 3]` (broadcast against the cells' batch)
    on that pixel grid. The cell grid spans the image as `bearings`'s does: cell x sits at
    pixel `x W / w - 0.5` (pixel centres at integers), so that with K's principal point at
    the image centre and focal `focal W` this is `bearings`."""
    (h, w), (height, width) = map_hw, image_hw
    pixels = jnp.stack([cells[..., 1] * (width / w) - 0.5, cells[..., 0] * (height / h) - 0.5,
                        jnp.ones_like(cells[..., 0])], -1)
    rays = jnp.einsum("...ab,...b->...a", jnp.linalg.inv(k), pixels)
    return rays / jnp.linalg.norm(rays, axis=-1, keepdims=True)


def pair_rays(first, second, map_hw, focal, intrinsics=None, image_hw=None):
    """Unit rays of first-map cells `[K, 2]` and of their matches `[M, K, 2]` on `map_hw`
    maps -> (b_i, b_j) `[M, K, 3]` each: for the pairs' cameras `(k_i, k_j)` `[M, 3, 3]`
    on the pixel grid of `image_hw` images (`pixel_bearings`), or where `intrinsics` is
    None for a centred camera of `focal` image widths (`bearings`)."""
    h, w = map_hw
    if intrinsics is None:
        b_i, b_j = bearings(first, h, w, focal), bearings(second, h, w, focal)
    else:
        k_i, k_j = (jnp.asarray(k, jnp.float32)[:, None] for k in intrinsics)
        b_i = pixel_bearings(first, map_hw, image_hw, k_i)
        b_j = pixel_bearings(second, map_hw, image_hw, k_j)
    return jnp.broadcast_to(b_i, second.shape[:2] + (3,)), b_j


def kabsch(x, y, weights):
    """Rotations `[M, 3, 3]` minimising `sum_k w_k |y_k - R x_k|^2` (x, y `[M, K, 3]`,
    weights `[M, K]`)."""
    u, _, vt = jnp.linalg.svd(jnp.einsum("mk,mki,mkj->mij", weights, y, x))
    d = jnp.sign(jnp.linalg.det(u @ vt))
    u = u.at[..., :, -1].multiply(d[..., None])
    return u @ vt


def rotation_refit(b_i, b_j, weights, start, scale=0.02, iterations=8):
    """Rotation-only fit `[M, 3, 3]` (`b_j = R b_i`) to matched unit rays `b_i, b_j [M, K,
    3]` of `weights [M, K]`, reweighted from `start [M, 3, 3]` by a Cauchy loss of `scale`
    (radians on the unit sphere) for `iterations` rounds -> (rotations, the last round's
    weights `[M, K]`)."""
    rotations, support = start, weights
    for _ in range(iterations):
        residual = jnp.linalg.norm(b_j - jnp.einsum("mab,mkb->mka", rotations, b_i), axis=-1)
        support = weights / (1 + jnp.square(residual / scale))
        rotations = kabsch(b_i, b_j, support)
    return rotations, support


def fitted_rotations(q, w, focal, scale=0.02, iterations=8, intrinsics=None, image_hw=None):
    """Cosine correlations `[M, h, w, h w]` of two feature maps (`correlation_volume(f_i,
    f_j, "cosine")`, `w` columns) -> (rotations `[M, 3, 3]` float32 with `b_j = R b_i`
    (`R_ij = R_j R_i^T`) for the bearings of their mutual matches, the share of the
    cells that support it `[M]`: the last round's weights over h w).
    intrinsics: `(k_i, k_j)` `[M, 3, 3]` each, the pairs' cameras on the pixel grid of
    `image_hw` images, instead of a centred camera of `focal` widths (`pair_rays`).

    The rotation-only fit (it ignores the camera's translation) starts from the mutual
    matches' Kabsch fit (`rotation_refit`). Pairs with fewer than `MIN_MATCHES` mutual
    matches, or a non-finite fit, get the identity.
    """
    m, h, _, k = q.shape
    q = jax.lax.stop_gradient(q.astype(jnp.float32)).reshape(m, k, k)
    second, mutual = mutual_matches(q, w)
    b_i, b_j = pair_rays(cell_grid(h, w), second, (h, w), focal, intrinsics, image_hw)
    weights = mutual.astype(jnp.float32)
    rotations, support = rotation_refit(b_i, b_j, weights, kabsch(b_i, b_j, weights), scale,
                                        iterations)
    usable = (weights.sum(-1) >= MIN_MATCHES) & jnp.all(jnp.isfinite(rotations), (-2, -1))
    rotations = jnp.where(usable[:, None, None], rotations, jnp.eye(3, dtype=jnp.float32))
    return rotations, jnp.where(usable, support.mean(-1), 0.0)
