"""Relative rotations with the camera's translation: a search over its direction.

Two cameras that see matched rays `b_i`, `b_j` (unit `[K, 3]`) agree with a pose `(R,
t)` when the rays and `t` are coplanar, `t . (R b_i x b_j) = 0` (`R_ij = R_j R_i^T`,
`b_j ~ R b_i` for a camera that only rotates). cv2's five-point RANSAC finds that pose
from matches; this is a jittable substitute that stays well posed as the translation
vanishes (every `t` then fits the true `R`):

- For each of `T` translation directions on a hemisphere (`t` and `-t` are the same
  constraint), the rotation is fitted by Gauss-Newton from the rotation-only fit, with
  Cauchy weights on the Sampson distance in pixels, their scale shrinking to 1 px.
- The directions whose fits keep most matches within 1 px (cv2's threshold) are refined
  with their rotations together, and the one that keeps most after that wins.

The search over `t` is what the Gauss-Newton fits of (R, t) from one start lacked
(docs/experiments.md, "Matches refined at stride 2"): `benchmarks/match_fit.py` measures
the estimate (`epipolar`) next to cv2's on the same matches. Nothing here is learned, and
no gradient flows through it.
"""

import jax
import jax.numpy as jnp

from earnet_jax import geometry
from earnet_jax.models import match_rotation

# Cauchy scales (pixels) of the rotation fits at each direction: wide first, so that a
# start a few degrees off still sees its matches, then cv2's RANSAC threshold.
SCALES = (16.0, 8.0, 4.0, 2.0, 1.0, 1.0)
INLIER_PX = 1.0


def hemisphere(count):
    """`count` unit directions `[T, 3]` spread evenly over the hemisphere z >= 0."""
    k = jnp.arange(count) + 0.5
    z = 1.0 - k / count
    phi = k * jnp.pi * (3.0 - jnp.sqrt(5.0))
    rho = jnp.sqrt(1.0 - z**2)
    return jnp.stack([rho * jnp.cos(phi), rho * jnp.sin(phi), z], -1)


def sampson_pixels(rotation, t, b_i, b_j, focal):
    """Sampson distances `[..., K]` in pixels of matches `b_i, b_j [K, 3]` (unit rays, z
    > 0) to the pose `(rotation [..., 3, 3], t [..., 3])` of a camera of `focal` pixels,
    with the algebraic residual `t . (R b_i x b_j)` and its gradients in the rotation
    `[..., K, 3]` (left increment) and in `t` `[..., K, 3]`."""
    g = jnp.einsum("...ab,kb->...ka", rotation, b_i)
    n = jnp.cross(g, b_j)  # d residual / d t
    residual = jnp.einsum("...a,...ka->...k", t, n)
    grad_w = (jnp.einsum("...a,...ka->...k", t, g)[..., None] * b_j
              - jnp.einsum("...ka,ka->...k", g, b_j)[..., None] * t[..., None, :])
    # Sampson's first-order distance of the normalised image points x = b / b_z.
    essential = geometry.hat(t) @ rotation
    x_i, x_j = b_i / b_i[:, 2:], b_j / b_j[:, 2:]
    ex = jnp.einsum("...ab,kb->...ka", essential, x_i)
    etx = jnp.einsum("...ba,kb->...ka", essential, x_j)
    norm = jnp.sqrt(jnp.sum(ex[..., :2] ** 2 + etx[..., :2] ** 2, -1) + 1e-12)
    per_pixel = focal / (b_i[:, 2] * b_j[:, 2] * norm)  # algebraic residual -> pixels
    return residual * per_pixel, grad_w * per_pixel[..., None], n * per_pixel[..., None]


def _cauchy(distance, weights, scale):
    return weights / (1 + jnp.square(distance / scale))


def _geman_mcclure(distance, weights, scale):
    """IRLS weights that fall as `distance^-4`: far matches pull the joint fit with a force
    ~ `distance^-3` (Cauchy's ~ 1 / distance biased it by a degree with 30 % random
    matches in `tests/test_relative_pose.py`'s scenes)."""
    return weights / jnp.square(1 + jnp.square(distance / scale))


def _fit_rotations(rotation, t, b_i, b_j, weights, focal):
    """Gauss-Newton rotation fits `[T, 3, 3]` at fixed directions `t [T, 3]`."""
    for scale in SCALES:
        r, jw, _ = sampson_pixels(rotation, t, b_i, b_j, focal)
        c = _cauchy(r, weights, scale)
        hess = jnp.einsum("tk,tka,tkb->tab", c, jw, jw) + 1e-6 * jnp.eye(3)
        step = -jnp.linalg.solve(hess, jnp.einsum("tk,tk,tka->ta", c, r, jw)[..., None])
        rotation = geometry.exp_so3(step[..., 0]) @ rotation
    return rotation


def _tangent(t):
    """Two unit vectors `[..., 2, 3]` orthogonal to unit `t [..., 3]` and each other."""
    helper = jnp.where(jnp.abs(t[..., :1]) < 0.9, jnp.array([1.0, 0, 0]), jnp.array([0, 1.0, 0]))
    u = jnp.cross(t, helper)
    u = u / jnp.linalg.norm(u, axis=-1, keepdims=True)
    return jnp.stack([u, jnp.cross(t, u)], -2)


def _refine(rotation, t, b_i, b_j, weights, focal, iterations):
    """Joint Gauss-Newton of rotations and directions (5 degrees of freedom), Geman-McClure
    weights of scale 1 px."""
    for _ in range(iterations):
        r, jw, jt = sampson_pixels(rotation, t, b_i, b_j, focal)
        basis = _tangent(t)
        jac = jnp.concatenate([jw, jnp.einsum("tka,tca->tkc", jt, basis)], -1)  # [T, K, 5]
        c = _geman_mcclure(r, weights, INLIER_PX)
        hess = jnp.einsum("tk,tka,tkb->tab", c, jac, jac) + 1e-6 * jnp.eye(5)
        step = -jnp.linalg.solve(hess, jnp.einsum("tk,tk,tka->ta", c, r, jac)[..., None])[..., 0]
        rotation = geometry.exp_so3(step[..., :3]) @ rotation
        t = t + jnp.einsum("tc,tca->ta", step[..., 3:], basis)
        t = t / jnp.linalg.norm(t, axis=-1, keepdims=True)
    return rotation, t


def _inliers(rotation, t, b_i, b_j, weights, focal):
    r, _, _ = sampson_pixels(rotation, t, b_i, b_j, focal)
    return jnp.sum(weights * (jnp.abs(r) < INLIER_PX), -1)


def epipolar_rotation(b_i, b_j, weights, start, focal, directions=256, keep=8,
                      iterations=8):
    """One pair's rotation `[3, 3]` with `b_j ~ R b_i` up to the translation, from matched
    unit rays `b_i, b_j [K, 3]` (z > 0), match weights `[K]` (0 or 1), a start `[3, 3]`
    (the rotation-only fit) and the camera's focal length in pixels -> (rotation, unit
    direction `[3]` of the translation (up to sign), inlier count: matches within 1 px).

    Every one of `directions` hemisphere directions gets its rotation fit; the `keep`
    with most inliers are refined jointly for `iterations` steps and the one with most
    inliers after that is returned. Batch pairs with `jax.vmap`.
    """
    t = hemisphere(directions)
    rotation = _fit_rotations(jnp.broadcast_to(start, (directions, 3, 3)), t, b_i, b_j,
                              weights, focal)
    count = _inliers(rotation, t, b_i, b_j, weights, focal)
    best = jnp.argsort(-count)[:keep]
    rotation, t = _refine(rotation[best], t[best], b_i, b_j, weights, focal, iterations)
    count = _inliers(rotation, t, b_i, b_j, weights, focal)
    pick = jnp.argmax(count)
    return rotation[pick], t[pick], count[pick]



def _some_matches(weights, count):
    """Indices `[M, count]` of up to `count` matches of non-zero weight `[M, K]` per pair, a
    fixed pseudo-random subset (then the weight-0 ones): spread over the image, where
    the first `count` in row-major order would be its top rows."""
    noise = jax.random.uniform(jax.random.key(0), weights.shape[-1:], maxval=0.5)
    return jax.lax.top_k((weights > 0) + noise, min(count, weights.shape[-1]))[1]


def fitted_rotations(first, second, valid, start, map_hw, focal, width, max_matches=1024,
                     directions=64, intrinsics=None, image_hw=None):
    """Rotations `[M, 3, 3]` (`R_ij = R_j R_i^T`) fitted with the translation to matches of
    `map_hw = (h, w)` maps: first-map cells `[K, 2]` (y, x; `match_rotation.cell_grid`'s
    units), their matches `[M, K, 2]`, valid `[M, K]` bool, from `start [M, 3, 3]` (the pair
    head's rotations), for a camera of `focal` image widths, `width` pixels wide (the
    Sampson distances are in its pixels) -> (rotations, inlier shares `[M]`: the share of
    the matches read that the fit holds within 1 px, 0 where it keeps the start).
    intrinsics: `(k_i, k_j)`, `[M, 3, 3]` each, the pairs' cameras on the pixel grid of
    `image_hw` images, instead of that camera (`match_rotation.pixel_bearings`; the
    Sampson distances are then in pixels of the mean of the pair's focal lengths).

    The start is refitted to the matches rotation-only (`match_rotation.rotation_refit`),
    then `epipolar_rotation` runs on up to `max_matches` of them per pair with
    `directions` directions, pairs 8 at a time (memory: 8 directions max_matches 3
    floats per array). A pair with fewer than `match_rotation.MIN_MATCHES` valid matches,
    or a non-finite fit, keeps its start.
    """
    weights = jax.lax.stop_gradient(valid.astype(jnp.float32))
    second = jax.lax.stop_gradient(second)
    b_i, b_j = match_rotation.pair_rays(first, second, map_hw, focal, intrinsics, image_hw)
    if intrinsics is None:
        pixels = jnp.full(second.shape[:1], focal * width, jnp.float32)
    else:
        pixels = 0.5 * (intrinsics[0][:, 0, 0] + intrinsics[1][:, 0, 0]).astype(jnp.float32)
    start = jax.lax.stop_gradient(start.astype(jnp.float32))
    refit, _ = match_rotation.rotation_refit(b_i, b_j, weights, start)
    index = _some_matches(weights, max_matches)

    def take(x):
        return jnp.take_along_axis(x, index[..., None] if x.ndim == 3 else index, 1)

    def fit(pair):
        *pair, pixel_focal = pair
        return epipolar_rotation(*pair, pixel_focal, directions=directions)[::2]

    read = take(weights)
    rotations, inliers = jax.lax.map(fit, (take(b_i), take(b_j), read, refit, pixels),
                                     batch_size=8)
    usable = ((weights.sum(-1) >= match_rotation.MIN_MATCHES)
              & jnp.all(jnp.isfinite(rotations), (-2, -1)))
    share = inliers / jnp.maximum(read.sum(-1), 1.0)
    return jnp.where(usable[:, None, None], rotations, start), jnp.where(usable, share, 0.0)
