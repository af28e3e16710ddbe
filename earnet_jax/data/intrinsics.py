"""Camera intrinsics of the images an index names, through the data chain.

Pixel convention (the renderer's and the overlap test's): pixel index (x, y) is the
ray through `K^-1 [x, y, 1]`, so pixel centres sit at integer coordinates and an
image of width w spans x in [-0.5, w - 0.5].

    reader's K (Frame.intrinsics: of the depth map where the frame has one)
      -> K on the image file's pixel grid    (`image_intrinsics`, written by make_sets)
      -> K on the prepared, resized grid      (`resized_intrinsics`, written by prepare)

A depth map and its colour image are taken to span the same field of view when
their sizes differ (ScanNet: 640x480 depth, 1296x968 colour), so K is scaled
between their grids like a resize.
"""

import cv2
import numpy as np

from earnet_jax.data import resize


def _decoded_hw(path):
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ValueError(f"cannot decode image {path}")
    return image.shape[:2]


def resized_intrinsics(k, in_hw, out_hw, keep_aspect_ratio=False):
    """K `[..., 3, 3]` of `in_hw` images -> K of the same images resized to `out_hw`
    the way `data.resize` resizes (scaled to `resize.scaled_size`, then centre-cropped).

    A resize from n to m pixels maps pixel edges onto pixel edges, so a coordinate
    moves as `x' + 0.5 = (x + 0.5) m / n`; the crop then subtracts its offset.
    """
    (h, w), (oh, ow) = in_hw, out_hw
    sh, sw = resize.scaled_size((h, w), (oh, ow), keep_aspect_ratio)
    top, left = (sh - oh) // 2, (sw - ow) // 2
    sx, sy = sw / w, sh / h
    a = np.array([[sx, 0, 0.5 * sx - 0.5 - left], [0, sy, 0.5 * sy - 0.5 - top], [0, 0, 1]])
    return a @ np.asarray(k, np.float64)


def image_intrinsics(scan):
    """`[F, 3, 3]` K of each frame of a `Scan` on its image file's pixel grid.

    Frames with depth carry the depth map's K (`Frame.intrinsics`); where the depth
    maps and images of the scan differ in size (read from its first frame: a scan's
    files share their sizes), K is scaled from the depth grid to the image grid.
    """
    ks = np.stack([f.intrinsics for f in scan.frames]).astype(np.float64)
    first = scan.frames[0]
    if first.depth_path is None:
        return ks
    depth_hw, image_hw = _decoded_hw(first.depth_path), _decoded_hw(first.image_path)
    return ks if depth_hw == image_hw else resized_intrinsics(ks, depth_hw, image_hw)
