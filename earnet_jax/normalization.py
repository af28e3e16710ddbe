"""Image normalisation shared by the input pipeline and the inference API."""

import numpy as np

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def normalize_images(images_uint8):
    """uint8 RGB `[..., H, W, 3]` -> float32 ImageNet-normalised `[..., H, W, 3]`.

    Works on numpy and jax arrays alike (the constants broadcast), so the
    pipeline and the jitted predictor share it.
    """
    return (images_uint8.astype(np.float32) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
