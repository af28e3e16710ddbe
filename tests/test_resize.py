"""The one resize (predictor and prepared training data) against OpenCV's INTER_AREA.

Tolerances (see `data.resize`): the fixed-point value before the last rounding
is within 0.05 grey levels of `cv2.resize(float32 image, INTER_AREA)`; the
uint8 result within 0.5 + 0.05 of that, and within 1 of OpenCV's uint8 result
(which rounds with 11-bit weights of its own where an axis grows).
"""

import cv2
import numpy as np
import pytest

from earnet_jax.data import prepare, resize

# (in_hw, out_hw, keep_aspect_ratio): down, up, one axis up and one down, and the
# same with scale + centre crop.
CASES = [
    ((480, 640), (120, 160), False),  # down by an integer factor
    ((480, 640), (37, 53), False),  # down, fractional
    ((20, 30), (50, 70), False),  # up
    ((48, 64), (20, 150), False),  # height down (more than 2x), width up
    ((48, 64), (100, 20), False),  # height up, width down
    ((17, 23), (51, 10), False),
    ((480, 640), (96, 96), True),  # down to 96x128, crop the width
    ((48, 64), (30, 90), True),  # up to 68x90 (a float 17 * 48 / 68 < 12), crop the height
    ((20, 30), (64, 64), True),  # up to 64x96, crop the width
    ((37, 41), (37, 100), False),  # one axis kept, the other up
]


def _opencv(image, out_hw, keep_aspect_ratio):
    """The reference: cv2.resize with INTER_AREA to the scaled size, then the centre crop."""
    (h, w), (oh, ow) = image.shape[:2], out_hw
    if keep_aspect_ratio:
        scale = max(oh / h, ow / w)
        sh, sw = max(oh, round(h * scale)), max(ow, round(w * scale))
    else:
        sh, sw = oh, ow
    top, left = (sh - oh) // 2, (sw - ow) // 2
    scaled = cv2.resize(image, (sw, sh), interpolation=cv2.INTER_AREA)
    return scaled[top:top + oh, left:left + ow]


def _image(hw, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (*hw, 3), dtype=np.uint8)


@pytest.mark.parametrize(("in_hw", "out_hw", "keep_aspect_ratio"), CASES)
def test_weights_are_opencv_inter_area(in_hw, out_hw, keep_aspect_ratio):
    image = _image(in_hw)
    ref = _opencv(image.astype(np.float32), out_hw, keep_aspect_ratio)
    a_h, a_w = resize.resize_weights(in_hw, out_hw, keep_aspect_ratio)
    exact = np.einsum("Hh,hwc,Ww->HWc", a_h, image.astype(np.float64), a_w, optimize=True)
    assert exact.shape == ref.shape == (*out_hw, 3)
    assert np.abs(exact - ref).max() <= 1e-3
    # The fixed-point weights, before the last rounding.
    q_h, q_w = (q.astype(np.float64) for q in resize.resize_matrices(in_hw, out_hw,
                                                                     keep_aspect_ratio))
    np.testing.assert_array_equal(q_h.sum(1), 2 ** resize.H_BITS)
    fixed = np.einsum("Hh,hwc,Ww->HWc", q_h, image.astype(np.float64), q_w, optimize=True)
    assert np.abs(fixed / 2 ** (resize.H_BITS + resize.W_BITS) - ref).max() <= 0.05


@pytest.mark.parametrize(("in_hw", "out_hw", "keep_aspect_ratio"), CASES)
def test_predictor_and_prepare_give_the_same_pixels(in_hw, out_hw, keep_aspect_ratio):
    image = _image(in_hw, seed=1)
    prepared = prepare.resize_image(image, out_hw, keep_aspect_ratio)
    predictor = np.asarray(resize.resize_images(image, out_hw, keep_aspect_ratio))
    assert prepared.dtype == np.uint8 and prepared.shape == (*out_hw, 3)
    np.testing.assert_array_equal(predictor, prepared)  # bit for bit
    ref = _opencv(image.astype(np.float32), out_hw, keep_aspect_ratio)
    assert np.abs(prepared - ref).max() <= 0.5 + 0.05
    ref_uint8 = _opencv(image, out_hw, keep_aspect_ratio)
    assert np.abs(prepared.astype(int) - ref_uint8).max() <= 1


def test_upscale_is_not_linear():
    """INTER_AREA grows an axis by pixel-area overlap: by an integer factor it repeats pixels
    (INTER_LINEAR would blend neighbours)."""
    image = _image((20, 30), seed=2)
    got = prepare.resize_image(image, (40, 60))
    np.testing.assert_array_equal(got, image.repeat(2, 0).repeat(2, 1))
    np.testing.assert_array_equal(resize.resize_images(image, (40, 60)), got)


def test_batch_axes_and_identity_size():
    camera_image = _image((480, 640))
    batch = np.stack([camera_image, camera_image[::-1]])[None]  # [1, 2, 480, 640, 3]
    got = np.asarray(resize.resize_images(batch, (60, 80)))
    assert got.shape == (1, 2, 60, 80, 3)
    np.testing.assert_array_equal(got[0, 1], prepare.resize_image(camera_image[::-1], (60, 80)))
    np.testing.assert_array_equal(resize.resize_images(batch, (480, 640)), batch)
    np.testing.assert_array_equal(prepare.resize_image(camera_image, (480, 640)), camera_image)
