"""Overlap ratio of two frames from depth, poses and intrinsics.

Directional overlap (i -> j): back-project the valid depth pixels of frame i
on a subsampled grid to world points, transform them into camera j, and
count the fraction that (a) lie in front of j, (b) project inside j's image,
and (c) have consistent depth: `|z_j(X) - D_j(u, v)| <= rel_tol * D_j(u, v)`,
with D_j read at the nearest grid sample of j (so occluded points do not
count). The relative tolerance (default 0.1) absorbs sensor noise and the
coarse nearest-sample lookup on slanted surfaces. Symmetric overlap is the
minimum of both directions (a zoomed-in view covers little of a wide one).

Frames without depth (DTU) are represented by a fronto-parallel plane at
their nominal depth and, as targets, pass test (c) automatically.

Everything is vectorised over pairs: `FrameClouds` holds each frame's
subsampled depth and world points once, and pairs are scored in chunks.
"""

import dataclasses

import cv2
import numpy as np

# Pairs x points per chunk: bounds the temporary arrays to a few hundred MB.
_CHUNK_ELEMENTS = 2_000_000


@dataclasses.dataclass
class FrameClouds:
    """Subsampled depth of F frames on an h x w grid (P = h * w points).

    depth: `[F, P]` metres, 0 = invalid.   points: `[F, P, 3]` world points.
    rot_cw: `[F, 3, 3]`, t_cw: `[F, 3]` world-to-camera.   k: `[F, 3, 3]` full-res K.
    width, height: full-resolution size; stride, offset: grid sample
    (a, b) is full-res pixel (offset + stride * b, offset + stride * a).
    has_depth: `[F]` bool.
    """

    depth: np.ndarray
    points: np.ndarray
    rot_cw: np.ndarray
    t_cw: np.ndarray
    k: np.ndarray
    width: int
    height: int
    grid_w: int
    grid_h: int
    stride: int
    offset: int
    has_depth: np.ndarray

    @property
    def num_frames(self):
        return len(self.depth)


def _read_depth(path, scale, invalid):
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot decode depth image {path}")
    depth = raw.astype(np.float32) / scale
    depth[raw == 0] = 0.0
    for v in invalid:
        depth[raw == v] = 0.0
    return depth


def frame_clouds(scan, grid_width=40, image_size=None):
    """Builds `FrameClouds` for all frames of a `Scan`.

    grid_width: samples across the image (40 -> 40 x 30 points for 4:3).
    image_size: `(W, H)` for frames without depth (read from the first image
        when None).
    """
    frames = scan.frames
    if frames[0].depth_path is not None:
        first = _read_depth(frames[0].depth_path, scan.depth_scale, scan.depth_invalid)
        height, width = first.shape
    elif image_size is None:
        img = cv2.imread(frames[0].image_path, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ValueError(f"cannot decode image {frames[0].image_path}")
        height, width = img.shape[:2]
    else:
        width, height = image_size
    stride = max(1, width // grid_width)
    offset = stride // 2
    cols = np.arange(offset, width, stride)
    rows = np.arange(offset, height, stride)
    uu, vv = np.meshgrid(cols, rows)  # [h, w]
    pix = np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)], -1)  # [P, 3]

    f = len(frames)
    depth = np.zeros((f, pix.shape[0]), np.float32)
    has_depth = np.zeros(f, bool)
    for n, fr in enumerate(frames):
        if fr.depth_path is None:
            depth[n] = fr.nominal_depth
            continue
        d = _read_depth(fr.depth_path, scan.depth_scale, scan.depth_invalid)
        if d.shape != (height, width):
            raise ValueError(f"{fr.depth_path}: depth size {d.shape} != {(height, width)}")
        depth[n] = d[vv, uu].ravel()
        has_depth[n] = True
    k = np.stack([fr.intrinsics for fr in frames]).astype(np.float32)
    pose = np.stack([fr.pose for fr in frames]).astype(np.float32)
    rays = pix.astype(np.float32) @ np.swapaxes(np.linalg.inv(k), -1, -2)  # [F, P, 3], z = 1
    cam = rays * depth[..., None]
    points = cam @ np.swapaxes(pose[:, :3, :3], -1, -2) + pose[:, None, :3, 3]
    rot_cw = np.swapaxes(pose[:, :3, :3], -1, -2)
    t_cw = -np.einsum("fij,fj->fi", rot_cw, pose[:, :3, 3])
    return FrameClouds(depth, points.astype(np.float32), rot_cw, t_cw, k, width, height,
                       len(cols), len(rows), stride, offset, has_depth)


def directional_overlap(clouds, i, j, rel_tol=0.1):
    """Fraction of frame i's valid points seen consistently by frame j.

    i, j: int arrays `[E]`. Returns `[E]` float32 in [0, 1] (0 when i has no
    valid depth).
    """
    i = np.asarray(i, np.int64)
    j = np.asarray(j, np.int64)
    out = np.zeros(len(i), np.float32)
    num_points = clouds.points.shape[1]
    chunk = max(1, _CHUNK_ELEMENTS // num_points)
    for s in range(0, len(i), chunk):
        ii, jj = i[s:s + chunk], j[s:s + chunk]
        valid = clouds.depth[ii] > 0  # [E, P]
        x = clouds.points[ii] @ np.swapaxes(clouds.rot_cw[jj], -1, -2) + clouds.t_cw[jj, None]
        z = x[..., 2]
        k = clouds.k[jj]
        zs = np.where(z > 1e-6, z, 1.0)
        u = k[:, None, 0, 0] * x[..., 0] / zs + k[:, None, 0, 2]
        v = k[:, None, 1, 1] * x[..., 1] / zs + k[:, None, 1, 2]
        inside = ((z > 1e-6) & (u >= -0.5) & (u < clouds.width - 0.5)
                  & (v >= -0.5) & (v < clouds.height - 0.5))
        b = np.clip(np.rint((u - clouds.offset) / clouds.stride), 0, clouds.grid_w - 1)
        a = np.clip(np.rint((v - clouds.offset) / clouds.stride), 0, clouds.grid_h - 1)
        flat = (a * clouds.grid_w + b).astype(np.int64)
        d_j = np.take_along_axis(clouds.depth[jj], flat, 1)
        consistent = (d_j > 0) & (np.abs(z - d_j) <= rel_tol * d_j)
        consistent |= ~clouds.has_depth[jj, None]
        hits = np.sum(valid & inside & consistent, 1)
        out[s:s + chunk] = hits / np.maximum(np.sum(valid, 1), 1)
    return out


def pair_overlap(clouds, i, j, rel_tol=0.1):
    """Symmetric overlap `min(o(i->j), o(j->i))` of pairs. `[E] x 2 -> [E]`."""
    return np.minimum(directional_overlap(clouds, i, j, rel_tol),
                      directional_overlap(clouds, j, i, rel_tol))


def candidate_pairs(clouds, max_angle_deg=90.0):
    """Pairs i < j whose optical axes differ by at most `max_angle_deg`.

    Cameras looking further apart essentially never overlap; skipping them
    is the cheap prefilter that makes scoring whole scans affordable.
    Returns int64 `i, j` of shape `[E]`.
    """
    axes = clouds.rot_cw[:, 2, :]  # optical axis in world coordinates, [F, 3]
    cos = axes @ axes.T
    i, j = np.triu_indices(clouds.num_frames, 1)
    keep = cos[i, j] >= np.cos(np.radians(max_angle_deg))
    return i[keep], j[keep]


def overlap_matrix(clouds, rel_tol=0.1, max_angle_deg=90.0):
    """Symmetric overlap of all frame pairs. `[F, F]` float32, diagonal 1.

    Pairs failing the `candidate_pairs` prefilter get 0.
    """
    i, j = candidate_pairs(clouds, max_angle_deg)
    m = np.zeros((clouds.num_frames,) * 2, np.float32)
    o = pair_overlap(clouds, i, j, rel_tol)
    m[i, j] = o
    m[j, i] = o
    np.fill_diagonal(m, 1.0)
    return m
