"""In-graph resizing against OpenCV (the resize the training data was prepared with)."""

import cv2
import numpy as np
import pytest

from earnet_jax.data import prepare, resize


@pytest.fixture(scope="module")
def camera_image():
    return np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)


@pytest.mark.parametrize("out_hw", [(120, 160), (96, 96), (100, 150), (37, 53)])
def test_downscale_squashed_matches_opencv_area(camera_image, out_hw):
    ref = cv2.resize(camera_image, out_hw[::-1], interpolation=cv2.INTER_AREA)
    got = np.asarray(resize.resize_images(camera_image, out_hw))
    assert got.shape == (*out_hw, 3)
    assert np.abs(got - ref).max() <= 0.5 + 1e-3  # OpenCV rounds to uint8


def test_keep_aspect_ratio_scales_then_centre_crops(camera_image):
    # 480x640 -> cover 96x96: one factor 0.2 gives 96x128, crop 16 columns each side.
    scaled = cv2.resize(camera_image, (128, 96), interpolation=cv2.INTER_AREA)
    ref = scaled[:, 16:112]
    got = np.asarray(resize.resize_images(camera_image, (96, 96), keep_aspect_ratio=True))
    assert np.abs(got - ref).max() <= 0.5 + 1e-3
    np.testing.assert_array_equal(prepare.resize_image(camera_image, (96, 96), True), ref)
    # Same aspect ratio: nothing is cropped.
    same = cv2.resize(camera_image, (160, 120), interpolation=cv2.INTER_AREA)
    got = np.asarray(resize.resize_images(camera_image, (120, 160), keep_aspect_ratio=True))
    assert np.abs(got - same).max() <= 0.5 + 1e-3


def test_upscale_matches_opencv_linear():
    image = np.random.default_rng(1).integers(0, 256, (20, 30, 3), dtype=np.uint8)
    ref = cv2.resize(image.astype(np.float32), (70, 50), interpolation=cv2.INTER_LINEAR)
    got = np.asarray(resize.resize_images(image, (50, 70)))
    np.testing.assert_allclose(got, ref, atol=1e-3)


def test_batch_axes_and_identity_size(camera_image):
    batch = np.stack([camera_image, camera_image[::-1]])[None]  # [1, 2, 480, 640, 3]
    got = np.asarray(resize.resize_images(batch, (60, 80)))
    assert got.shape == (1, 2, 60, 80, 3)
    ref = cv2.resize(camera_image[::-1], (80, 60), interpolation=cv2.INTER_AREA)
    assert np.abs(got[0, 1] - ref).max() <= 0.5 + 1e-3
    np.testing.assert_array_equal(resize.resize_images(batch, (480, 640)), batch)
