"""SO(3) geometry: exp/log, Euler angles, angle bins, projection, means, alignment.

Conventions (see README): absolute rotations are world-to-camera, relative
rotation of edge (i, j) is `R_ij = R_j R_i^T`, Euler angles are stored as
`(yaw, pitch, roll)` with `R = Rz(yaw) Ry(pitch) Rx(roll)` (scipy
`Rotation.from_euler('ZYX', angles)`). Every function takes arbitrary leading
batch dimensions `...`, is jittable and vmappable, and has finite gradients.
"""

import math

import jax
import jax.numpy as jnp

# Below this squared angle, exp/log switch to Taylor series.
_SMALL_ANGLE_SQ = 1e-6
# Above pi minus this, log uses the symmetric part (sin(theta) ~ 0 there).
_NEAR_PI = 0.1


def hat(v):
    """Skew-symmetric matrix of a 3-vector. `[..., 3] -> [..., 3, 3]`."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = jnp.zeros_like(x)
    return jnp.stack(
        [
            jnp.stack([zero, -z, y], -1),
            jnp.stack([z, zero, -x], -1),
            jnp.stack([-y, x, zero], -1),
        ],
        -2,
    )


def vee(m):
    """Inverse of `hat` (of the skew part). `[..., 3, 3] -> [..., 3]`."""
    return 0.5 * jnp.stack(
        [m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]],
        -1,
    )


def _safe_where(cond, x):
    """`x` where `cond`, else 1: keeps a branch's gradient finite where it is unused."""
    return jnp.where(cond, x, jnp.ones_like(x))


# Cephes' atanf polynomial on [0, tan(pi / 8)]: atan(t) = t + t z P(z), z = t^2.
_ATAN_COEFFICIENTS = (8.05374449538e-2, -1.38776856032e-1, 1.99777106478e-1, -3.33329491539e-1)


def upper_atan2(y, x):
    """`atan2(y, x)` in [0, pi] for y >= 0 (`[...]` each; NaN propagates), as
    elementwise arithmetic: XLA:CPU's atan2 is a scalar libm call, ~35x the cost of
    this fused polynomial, and the averagers' residuals (`log_so3`) take two per
    edge (`benchmarks/averaging.py`). Relative error 2e-7, as float32's atan2."""
    ay, ax = jnp.abs(y), jnp.abs(x)
    high = jnp.maximum(ay, ax)
    t = jnp.minimum(ay, ax) / jnp.where(high > 0, high, 1.0)  # in [0, 1]
    reduced = t > math.sqrt(2.0) - 1.0  # atan(t) = pi / 4 + atan((t - 1) / (t + 1))
    t = jnp.where(reduced, (t - 1.0) / (t + 1.0), t)
    z = t * t
    poly = _ATAN_COEFFICIENTS[0]
    for c in _ATAN_COEFFICIENTS[1:]:
        poly = poly * z + c
    angle = jnp.where(reduced, math.pi / 4, 0.0) + t + t * z * poly
    angle = jnp.where(ay > ax, math.pi / 2 - angle, angle)
    return jnp.where(x < 0, math.pi - angle, angle)


def exp_so3(v):
    """Rodrigues' formula. `[..., 3]` axis-angle -> `[..., 3, 3]` rotation."""
    theta_sq = jnp.sum(v * v, -1)
    small = theta_sq < _SMALL_ANGLE_SQ
    theta = jnp.sqrt(_safe_where(~small, theta_sq))
    a = jnp.where(small, 1.0 - theta_sq / 6.0 + theta_sq**2 / 120.0, jnp.sin(theta) / theta)
    b = jnp.where(
        small,
        0.5 - theta_sq / 24.0 + theta_sq**2 / 720.0,
        (1.0 - jnp.cos(theta)) / _safe_where(~small, theta_sq),
    )
    k = hat(v)
    eye = jnp.eye(3, dtype=v.dtype)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def log_so3(r):
    """Axis-angle of a rotation, angle in [0, pi]. `[..., 3, 3] -> [..., 3]`.

    Three branches: Taylor series near 0, `theta / sin(theta)` in between,
    and the symmetric part `(R + R^T) / 2 - cos(theta) I = (1 - cos) a a^T`
    near pi where `sin(theta)` carries no precision (its largest diagonal entry's
    column is the axis). Written on the nine entries as arrays `[...]`: XLA then
    fuses it into one loop over the batch (1.3x faster on CPU than on `[..., 3, 3]`
    blocks, `benchmarks/averaging.py`'s residuals).
    """
    m = jnp.moveaxis(r, (-2, -1), (0, 1))  # m[a, b]: `[...]`
    w = [0.5 * (m[2, 1] - m[1, 2]), 0.5 * (m[0, 2] - m[2, 0]), 0.5 * (m[1, 0] - m[0, 1])]
    s_sq = w[0] * w[0] + w[1] * w[1] + w[2] * w[2]  # sin(theta)^2; w = sin(theta) axis
    cos = jnp.clip(0.5 * (m[0, 0] + m[1, 1] + m[2, 2] - 1.0), -1.0, 1.0)
    small = (s_sq < _SMALL_ANGLE_SQ) & (cos > 0)
    near_pi = cos < math.cos(math.pi - _NEAR_PI)
    mid = ~small & ~near_pi

    # theta / sin(theta) as a series in s = sin(theta): 1 + s^2/6 + 3 s^4/40.
    scale_small = 1.0 + s_sq / 6.0 + 3.0 * s_sq**2 / 40.0
    s = jnp.sqrt(_safe_where(mid, s_sq))
    scale_mid = upper_atan2(s, cos) / s

    sym = [[0.5 * (m[a, b] + m[b, a]) - (cos if a == b else 0.0) for b in range(3)]
           for a in range(3)]
    # The column of the largest diagonal entry (the first of equal ones, as argmax).
    first = (sym[0][0] >= sym[1][1]) & (sym[0][0] >= sym[2][2])
    second = ~first & (sym[1][1] >= sym[2][2])
    col = [jnp.where(first, sym[a][0], jnp.where(second, sym[a][1], sym[a][2]))
           for a in range(3)]
    col_norm = jnp.sqrt(_safe_where(near_pi, col[0] ** 2 + col[1] ** 2 + col[2] ** 2))
    axis = [c / col_norm for c in col]
    sin_along_axis = axis[0] * w[0] + axis[1] * w[1] + axis[2] * w[2]
    sign = jnp.where(sin_along_axis < 0, -1.0, 1.0)
    angle_pi = sign * upper_atan2(jnp.abs(sin_along_axis), cos)

    return jnp.stack([jnp.where(small, w[a] * scale_small,
                                jnp.where(near_pi, axis[a] * angle_pi, w[a] * scale_mid))
                      for a in range(3)], -1)


def geodesic_angle(r1, r2):
    """Angle of `r1^T r2` in radians, in [0, pi]. `[..., 3, 3] x 2 -> [...]`.

    Computed as atan2(|sin|, cos), which is accurate at 0 and pi, unlike arccos.
    """
    d = jnp.swapaxes(r1, -1, -2) @ r2
    w = vee(d)
    s_sq = jnp.sum(w * w, -1)
    nonzero = s_sq > 0
    s = jnp.where(nonzero, jnp.sqrt(_safe_where(nonzero, s_sq)), 0.0)
    cos = 0.5 * (jnp.trace(d, axis1=-2, axis2=-1) - 1.0)
    return jnp.arctan2(s, cos)


def euler_to_matrix(angles):
    """`(yaw, pitch, roll)` `[..., 3]` -> `Rz(yaw) Ry(pitch) Rx(roll)` `[..., 3, 3]`."""
    cy, cp, cr = (jnp.cos(angles[..., i]) for i in range(3))
    sy, sp, sr = (jnp.sin(angles[..., i]) for i in range(3))
    return jnp.stack(
        [
            jnp.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            jnp.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            jnp.stack([-sp, cp * sr, cp * cr], -1),
        ],
        -2,
    )


def matrix_to_euler(r):
    """Inverse of `euler_to_matrix`: yaw, roll in [-pi, pi), pitch in [-pi/2, pi/2]."""
    yaw = jnp.arctan2(r[..., 1, 0], r[..., 0, 0])
    pitch = jnp.arctan2(-r[..., 2, 0], jnp.hypot(r[..., 0, 0], r[..., 1, 0]))
    roll = jnp.arctan2(r[..., 2, 1], r[..., 2, 2])
    return jnp.stack([yaw, pitch, roll], -1)


def bin_centers(num_bins=360):
    """Bin centres over [-pi, pi): `-pi + (k + 0.5) 2 pi / B`. `[B]`."""
    return -math.pi + (jnp.arange(num_bins) + 0.5) * (2 * math.pi / num_bins)


def wrap_angle(angle):
    """Angles `[...]` wrapped into [-pi, pi)."""
    return jnp.mod(angle + math.pi, 2 * math.pi) - math.pi


def angle_to_bin(angle, num_bins=360):
    """Index of the bin holding each angle (wrapped into [-pi, pi)). `[...] -> [...] int32`."""
    frac = (wrap_angle(angle) + math.pi) / (2 * math.pi)
    return jnp.clip(jnp.floor(frac * num_bins).astype(jnp.int32), 0, num_bins - 1)


def expected_angle(logits, window=0):
    """Decodes bin logits `[..., B]` to angles `[...]` (paper Eq. 2).

    `window=0` is the paper's expectation over all bin centres. It pulls an angle toward
    0 by the probability mass spread over far bins (a flat tail of mass `t` shrinks the
    angle by a factor `1 - t`).
    `window=w > 0` takes the expectation over the `2w + 1` bins around the most
    likely one only (softmax renormalised there, offsets measured from it, so the
    window may wrap around +-pi), which that tail cannot bias; the result is wrapped
    into [-pi, pi).
    """
    if window:
        num_bins = logits.shape[-1]
        peak = jnp.argmax(logits, -1)[..., None]  # [..., 1]
        offsets = jnp.arange(-window, window + 1)  # [2w + 1]
        local = jnp.take_along_axis(logits, (peak + offsets) % num_bins, -1)
        probs = jax.nn.softmax(local, -1)
        width = 2 * math.pi / num_bins
        peak_angle = bin_centers(num_bins)[peak[..., 0]].astype(probs.dtype)
        return wrap_angle(peak_angle + width * (probs @ offsets.astype(probs.dtype)))
    probs = jax.nn.softmax(logits, -1)
    centers = bin_centers(logits.shape[-1]).astype(probs.dtype)
    return probs @ centers


@jax.custom_jvp
def project_to_so3(m):
    """Nearest rotation in Frobenius norm (SVD with det correction). `[..., 3, 3]`.

    The derivative is the polar factor's closed form, whose denominators are
    sums (not differences) of singular values: finite when singular values
    coincide, as for a sum of identical rotations.
    """
    return _project_and_factors(m)[0]


def _project_and_factors(m):
    u, s, vt = jnp.linalg.svd(m)
    det = jnp.linalg.det(u @ vt)
    d = jnp.concatenate([jnp.ones_like(s[..., :2]), jnp.sign(det)[..., None]], -1)
    d = jnp.where(d == 0, 1.0, d)
    r = (u * d[..., None, :]) @ vt
    return r, s * d, vt


@project_to_so3.defjvp
def _project_to_so3_jvp(primals, tangents):
    (m,), (dm,) = primals, tangents
    r, signed_s, vt = _project_and_factors(m)
    v = jnp.swapaxes(vt, -1, -2)
    rt_dm = jnp.swapaxes(r, -1, -2) @ dm
    a = vt @ (rt_dm - jnp.swapaxes(rt_dm, -1, -2)) @ v
    denom = signed_s[..., :, None] + signed_s[..., None, :]
    denom = jnp.where(jnp.abs(denom) < 1e-9, 1e-9, denom)
    omega = v @ (a / denom) @ vt
    return r, r @ omega


def chordal_mean(rotations, weights=None):
    """Weighted chordal L2 mean: `project(sum_i w_i R_i)`. `[..., N, 3, 3] -> [..., 3, 3]`."""
    if weights is None:
        total = jnp.sum(rotations, -3)
    else:
        total = jnp.sum(weights[..., None, None] * rotations, -3)
    return project_to_so3(total)


def quaternion_to_matrix(q):
    """Unit quaternion `(w, x, y, z)` `[..., 4]` -> rotation `[..., 3, 3]`."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = (q[..., i] for i in range(4))
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def align_rotations(pred, gt):
    """Gauge alignment `S* = argmin_S sum_i ||S - R_i^T R^_i||_F^2` (paper Eq. 9).

    pred, gt: `[..., N, 3, 3]` world-to-camera rotations. Returns `S*`
    `[..., 3, 3]` with `pred @ S* ~ gt`.
    """
    return chordal_mean(jnp.swapaxes(pred, -1, -2) @ gt)


def aligned_errors(pred, gt):
    """Per-camera angular error after gauge alignment, radians. `[..., N, 3, 3] -> [..., N]`."""
    s = align_rotations(pred, gt)
    return geodesic_angle(pred @ s[..., None, :, :], gt)


def relative_rotations(rotations, i, j):
    """`R_ij = R_j R_i^T` for index arrays i, j. `[..., N, 3, 3] -> [..., E, 3, 3]`."""
    return rotations[..., j, :, :] @ jnp.swapaxes(rotations[..., i, :, :], -1, -2)


def random_rotations(key, shape, dtype=jnp.float32):
    """Uniformly distributed rotations `[*shape, 3, 3]` (normalised Gaussian quaternions)."""
    q = jax.random.normal(key, (*shape, 4), dtype)
    return quaternion_to_matrix(q)
