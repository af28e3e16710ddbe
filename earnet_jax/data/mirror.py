"""Mirror augmentation: a set's images flipped left to right, its labels mirrored to match.

Flipping every image of a set horizontally gives the images of the mirrored world
(x -> -x in camera coordinates) seen by cameras with the mirrored rotations
`R' = S R S`, `S = diag(-1, 1, 1)`, and the principal point moved to `W - 1 - cx`. All
images of the set move the same way, so the relative rotations `R'_ij = S R_ij S` are
exact for any intrinsics: yaw and roll change sign, pitch stays. A mirrored room is a
room the model has not seen, with the opposite handedness, and a walk that turned left
becomes one that turned right (tests/test_mirror.py checks the labels against the
homography of renders taken from one camera centre).
"""

import numpy as np

MIRROR = np.diag([-1.0, 1.0, 1.0]).astype(np.float32)


def mirror_rotations(rotations):
    """World-to-camera rotations `[..., 3, 3]` -> `S R S` (float32 stays float32)."""
    return (MIRROR @ rotations @ MIRROR).astype(rotations.dtype)


def mirror_intrinsics(k, width):
    """K `[..., 3, 3]` of images `width` pixels wide -> K of the flipped images `S' K S`,
    `S' = [[-1, 0, width - 1], [0, 1, 0], [0, 0, 1]]` (pixel centres at integers): the
    principal point at `width - 1 - cx`, the skew's sign flipped (same dtype)."""
    k = np.asarray(k)
    flip = np.array([[-1.0, 0.0, width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return (flip @ k @ MIRROR.astype(np.float64)).astype(k.dtype)


def mirror_set(images, rotations, intrinsics=None):
    """One set: images `[N, H, W, 3]` flipped along W, rotations `[N, 3, 3]` mirrored ->
    `(images, rotations)`, and with `intrinsics` `[N, 3, 3]` their mirrored K as well."""
    flipped = np.ascontiguousarray(images[:, :, ::-1]), mirror_rotations(rotations)
    if intrinsics is None:
        return flipped
    return (*flipped, mirror_intrinsics(intrinsics, images.shape[2]))
