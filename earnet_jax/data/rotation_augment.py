"""Rotation augmentation that is exact: each training image is warped as if its camera
had turned about its own centre, and its label turns with it.

A camera that only rotates, world-to-camera `R -> R' = dR R`, sees a scene point of
camera coordinates X at `dR X`: its pixels move by the homography
`H = K_out dR K^-1` whatever the depth. The warped image is what a camera with
intrinsics `K_out` at the same centre would record, so its label is exactly `dR R`.

    dR = Ry(yaw) Rx(pitch) Rz(roll)   (camera axes: x right, y down, z forward;
                                        scipy `Rotation.from_euler("YXZ", ...)`)

each angle uniform in `[-max, max]`, drawn per image: the images of one set turn
independently, so the set's relative rotations change too (roll included).

Borders: `K_out = K diag(z, z, 1)` zooms about the principal point by the smallest
factor z >= 1 such that, for every rotation in the box of angles, every output pixel
is sampled from inside the source image (`border_safe_zoom`). The same z applies to
every image of that camera, so all warped images share one field of view (narrower
than the source's). The warp is cv2.warpPerspective (bilinear) on the host: the
images are small, and cv2 releases the GIL for the pipeline's read threads.
"""

import dataclasses
import functools
import math

import cv2
import numpy as np

# Angle samples per axis (ends included) of the grid searched for the worst rotation.
_GRID = 9
# Largest zoom accepted: beyond it the ranges are too wide for the camera's field of view
# (the warped images would show under half of it across).
MAX_ZOOM = 2.0


@dataclasses.dataclass(frozen=True)
class RotationRanges:
    """Half-widths of the uniform angle ranges in degrees, and the fraction of sets
    that are warped (the rest pass unchanged, at the source's field of view)."""

    yaw_deg: float = 0.0
    pitch_deg: float = 0.0
    roll_deg: float = 0.0
    probability: float = 1.0

    def __post_init__(self):
        for name in ("yaw_deg", "pitch_deg", "roll_deg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 <= value < 90):
                raise ValueError(f"rotation_augment.{name} must be in [0, 90), got {value!r}")
        if not (math.isfinite(self.probability) and 0 <= self.probability <= 1):
            raise ValueError(f"rotation_augment.probability must be in [0, 1], "
                             f"got {self.probability!r}")

    @classmethod
    def from_config(cls, config):
        """From a mapping of the fields (a config's `data.rotation_augment`) or None (off);
        unknown keys are an error."""
        if config is None or isinstance(config, cls):
            return config or cls()
        config = dict(config)
        known = {f.name for f in dataclasses.fields(cls)}
        if set(config) - known:
            raise ValueError(f"rotation_augment: unknown keys {sorted(set(config) - known)}; "
                             f"valid: {sorted(known)}")
        return cls(**{k: float(v) for k, v in config.items()})

    @property
    def active(self):
        return self.probability > 0 and max(self.yaw_deg, self.pitch_deg, self.roll_deg) > 0

    def radians(self):
        """`[3]` (yaw, pitch, roll) half-widths in radians."""
        return np.radians([self.yaw_deg, self.pitch_deg, self.roll_deg])


def camera_rotation(yaw, pitch, roll):
    """`dR = Ry(yaw) Rx(pitch) Rz(roll)` `[..., 3, 3]` float64 from angles `[...]` (radians)."""
    yaw, pitch, roll = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (yaw, pitch,
                                                                                   roll)))
    zero, one = np.zeros_like(yaw), np.ones_like(yaw)

    def matrix(rows):
        return np.stack([np.stack(r, -1) for r in rows], -2)

    cy, sy, cp, sp, cr, sr = (f(a) for a in (yaw, pitch, roll) for f in (np.cos, np.sin))
    ry = matrix([[cy, zero, sy], [zero, one, zero], [-sy, zero, cy]])
    rx = matrix([[one, zero, zero], [zero, cp, -sp], [zero, sp, cp]])
    rz = matrix([[cr, -sr, zero], [sr, cr, zero], [zero, zero, one]])
    return ry @ rx @ rz


def draw_rotations(rng, ranges, num):
    """`[num, 3, 3]` float64 camera rotations, angles uniform in the ranges (a NumPy
    Generator)."""
    yaw, pitch, roll = rng.uniform(-ranges.radians(), ranges.radians(), (num, 3)).T
    return camera_rotation(yaw, pitch, roll)


def zoomed_intrinsics(k, zoom):
    """`K diag(z, z, 1)` `[..., 3, 3]` for zooms `[...]`: the same principal point, focal
    lengths (and skew) times z."""
    zoom = np.asarray(zoom, np.float64)
    columns = np.stack([zoom, zoom, np.ones_like(zoom)], -1)  # [..., 3]
    return np.asarray(k, np.float64) * columns[..., None, :]


def homography(k, d_rotation, k_out):
    """`K_out dR K^-1` `[..., 3, 3]`: source pixel -> pixel of the camera turned by dR."""
    return np.asarray(k_out) @ np.asarray(d_rotation) @ np.linalg.inv(k)


def _needed_zooms(k, hw, angles):
    """`[M, 16]`: for each rotation of `angles [M, 3]` (yaw, pitch, roll) and each pair
    (output corner, side of the source image), the least z that keeps that corner's
    source point on the inner side of that side.

    Output corner c has the ray `K^-1 c = (a, b, 1)`; zooming by z makes it
    `(a, b, z)` (up to scale) and the source point `K dR^T (a, b, z)`. Its position
    against a side `g . p <= 0` (g from K's rows and the side's coordinate; bilinear
    samples stay within the pixel centres `[0, w - 1] x [0, h - 1]`) is linear in z:
    `u . (a, b, 0) + z u_z <= 0` with `u = dR g`. Inf where no z works.
    """
    h, w = hw
    k = np.asarray(k, np.float64)
    sides = np.stack([k[0] - (w - 1) * k[2], -k[0], k[1] - (h - 1) * k[2], -k[1]])  # [4, 3]
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [0, h - 1, 1], [w - 1, h - 1, 1]], float)
    rays = corners @ np.linalg.inv(k).T  # [4, 3], z = 1
    rays[:, 2] = 0
    u = np.einsum("mij,sj->msi", camera_rotation(*angles.T), sides)  # [M, 4 sides, 3]
    alpha = np.einsum("msi,ci->mcs", u, rays)  # [M, 4 corners, 4 sides]
    beta = u[:, None, :, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        need = np.where(beta < 0, alpha / -beta, np.where(alpha <= 0, 0.0, np.inf))
    return need.reshape(len(angles), 16)


def border_safe_zoom(k, hw, ranges):
    """Least zoom z >= 1 such that the warp by any rotation with angles in the ranges
    samples only inside an `hw = (H, W)` source image of intrinsics K `[3, 3]`.

    The output is convex and a homography keeps lines straight, so it suffices that its
    four corners land inside: z is the largest `_needed_zooms` over a grid of the box
    of angles (`_GRID` samples per axis, its vertices included). For zooms up to
    `MAX_ZOOM` the worst rotation was a vertex for each of 3000 random cameras and
    ranges tried;
    `tests/test_rotation_augment.py` checks z against a brute-force search over
    random rotations and border pixels, and with a warped mask. (The conditions are
    linear only for source points in front of the camera, but they cannot hold where
    a point reaches the camera plane, and the box is connected and holds the
    identity: where they hold on all of it, every point stays in front.)
    Raises ValueError when z would exceed `MAX_ZOOM`.
    """
    return _border_safe_zoom(tuple(np.asarray(k, np.float64).ravel()),
                             tuple(int(v) for v in hw), ranges)


@functools.lru_cache(maxsize=256)
def _border_safe_zoom(k_flat, hw, ranges):
    k = np.array(k_flat).reshape(3, 3)
    top = ranges.radians()
    axes = [np.linspace(-t, t, _GRID) if t > 0 else np.zeros(1) for t in top]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    zoom = max(1.0, float(_needed_zooms(k, hw, grid).max()))
    if zoom > MAX_ZOOM:
        raise ValueError(f"rotation ranges {ranges} need a zoom of {zoom:.3g} > {MAX_ZOOM} to "
                         f"keep the borders of {hw} images of intrinsics {k.round(2).tolist()} "
                         f"out: narrow them")
    return zoom


def warp_image(image, h_matrix):
    """uint8 `[H, W, C]` warped by the homography `[3, 3]` (source -> output pixels) onto
    an image of the same size, bilinear, the border replicated (a border-safe zoom never
    reaches it: OpenCV rounds coordinates to 1/32 pixel, so none in [0, w - 1] lands
    beyond)."""
    height, width = image.shape[:2]
    return cv2.warpPerspective(image, np.asarray(h_matrix, np.float64), (width, height),
                               flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def rotate_images(images, rotations, intrinsics, d_rotation, ranges):
    """Warps each image as seen by its camera turned by its dR and turns its label.

    images: uint8 `[N, H, W, 3]`; rotations: `[N, 3, 3]` world-to-camera; intrinsics:
    `[N, 3, 3]` K of these images; d_rotation: `[N, 3, 3]`, within `ranges`. Returns
    `(images, rotations dR R, K_out [N, 3, 3])`, images and rotations of the same shapes
    and dtypes; each image is zoomed by its camera's `border_safe_zoom` for the ranges,
    and K_out is its camera's K so zoomed (`zoomed_intrinsics`), in the dtype of K.
    """
    hw = images.shape[1:3]
    out = np.empty_like(images)
    k_out = np.empty_like(np.asarray(intrinsics))
    for n, (image, k, dr) in enumerate(zip(images, intrinsics, d_rotation, strict=True)):
        k_out[n] = zoomed_intrinsics(k, border_safe_zoom(k, hw, ranges))
        out[n] = warp_image(image, homography(k, dr, k_out[n]))
    new_rotations = np.asarray(d_rotation, np.float64) @ np.asarray(rotations, np.float64)
    return out, new_rotations.astype(np.asarray(rotations).dtype), k_out


def augment_images(images, rotations, intrinsics, ranges, rng):
    """`rotate_images` by camera rotations drawn per image in the ranges (`draw_rotations`)."""
    return rotate_images(images, rotations, intrinsics,
                         draw_rotations(rng, ranges, len(images)), ranges)
