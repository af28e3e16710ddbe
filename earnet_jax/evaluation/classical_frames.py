"""Original-resolution frames for the classical baseline: images decoded from disk and
their intrinsics (the index stores paths and rotations, not K)."""

import collections.abc
import math
import pathlib

import cv2
import numpy as np

from earnet_jax.data import make_sets


class FrameLookup:
    """Original-resolution images and intrinsics of index entries.

    The index stores paths and rotations but not K, so the scans are read
    again (`make_sets.read_split`). `Frame.intrinsics` is the K of the depth
    map when there is one: it is scaled by image size / depth size. Without
    depth (DTU) K is taken to belong to the image up to a power-of-two
    downsampling, read off the principal point (`2 cx ~ width`).
    """

    def __init__(self, frames):
        self._by_path = {str(pathlib.Path(f.image_path).resolve()): f for f in frames}
        self._depth_size = {}

    @classmethod
    def from_split(cls, dataset, root, split, frame_range=None):
        scans, _ = make_sets.read_split(dataset, root, split, frame_range)
        return cls([f for s in scans for f in s.frames])

    def _depth_shape(self, depth_path):
        folder = str(pathlib.Path(depth_path).parent)
        if folder not in self._depth_size:
            self._depth_size[folder] = cv2.imread(depth_path, cv2.IMREAD_UNCHANGED).shape[:2]
        return self._depth_size[folder]

    def load(self, image_path):
        """`(RGB uint8 [H, W, 3], K [3, 3])` of an index image path."""
        return self.load_frame(self._by_path[str(pathlib.Path(image_path).resolve())])

    def load_frame(self, frame):
        """`(RGB uint8 [H, W, 3], K [3, 3])` of a `Frame`."""
        image = self.image(frame)
        return image, self.intrinsics(frame, image.shape)

    @staticmethod
    def image(frame):
        """Original-resolution RGB uint8 `[H, W, 3]` of a `Frame`."""
        bgr = cv2.imread(frame.image_path, cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"cannot decode image {frame.image_path}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def intrinsics(self, frame, image_shape):
        """K `[3, 3]` of a `Frame`'s image of shape `(H, W, ...)`."""
        h, w = image_shape[:2]
        k = np.array(frame.intrinsics, np.float64)
        if frame.depth_path is not None:
            dh, dw = self._depth_shape(frame.depth_path)
            sx, sy = w / dw, h / dh
        else:
            sx = sy = 2.0 ** round(math.log2(w / (2 * k[0, 2])))
        return np.diag([sx, sy, 1.0]) @ k


class DecodedFrames(collections.abc.Sequence):
    """Original-resolution images of `Frame`s, decoded on access (memory O(1) in frames)."""

    def __init__(self, frames):
        self.frames = frames

    def __len__(self):
        return len(self.frames)

    def __getitem__(self, k):
        return FrameLookup.image(self.frames[k])
