"""Per-encoder image normalisation, shared by the Flax and the PyTorch models.

The models take RGB images in [0, 255] (uint8 or float32) and normalise them
inside, each encoder with the convention its pretrained weights expect:
torchvision's ResNet18 the ImageNet mean / std of x / 255, EfficientNet-Lite0
(converted from Google's TF checkpoint) (x - 127) / 128.
"""

import numpy as np

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
LITE0_MEAN = np.full(3, 127.0, np.float32)
LITE0_STD = np.full(3, 128.0, np.float32)

# encoder -> (divisor, mean, std): normalised = (x / divisor - mean) / std for x in [0, 255].
# A divisor rather than a scale keeps ResNet18's x / 255 exact.
NORMALIZATION = {
    "resnet18": (255.0, IMAGENET_MEAN, IMAGENET_STD),
    "efficientnet_lite0": (1.0, LITE0_MEAN, LITE0_STD),
}


def normalize_images(images, encoder="resnet18"):
    """RGB `[..., H, W, 3]` in [0, 255] (uint8 or float) -> float32 `[..., H, W, 3]`
    normalised for `encoder` ("resnet18" or "efficientnet_lite0").

    Works on numpy and jax arrays alike (the constants broadcast); the models
    call it on their inputs, so callers pass raw pixels.
    """
    if encoder not in NORMALIZATION:
        raise ValueError(f"unknown encoder {encoder!r}; valid: {sorted(NORMALIZATION)}")
    divisor, mean, std = NORMALIZATION[encoder]
    return (images.astype(np.float32) / divisor - mean) / std
