"""Mirror augmentation (data.mirror_probability): the mirrored labels against the
homography between renders taken from one camera centre; the pipeline with it on
(images flipped, labels S R S, nothing else drawn differently) and off."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from earnet_jax.data import make_sets, mirror, pipeline, synthetic

# Off-centre principal point, fx != fy: the mirrored image has cx' = W - 1 - cx.
K = np.array([[124.0, 0.0, 70.3], [0.0, 122.5, 41.6], [0.0, 0.0, 1.0]])
WIDTH, HEIGHT = 128, 96


def _render(room, pose, k, supersample=3):
    s = supersample
    k_big = np.array([[s, 0, (s - 1) / 2], [0, s, (s - 1) / 2], [0, 0, 1]]) @ k
    big, _, _ = synthetic.render(room, pose, k_big, s * WIDTH, s * HEIGHT)
    return cv2.resize(big, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA)


def _warp_error(image_i, image_j, k, rel):
    """Mean absolute difference between image j and image i warped by `K R_ij K^-1`, over
    the pixels the warp fills (away from its border)."""
    h = k @ rel @ np.linalg.inv(k)
    warped = cv2.warpPerspective(image_i.astype(np.float32), h, (WIDTH, HEIGHT))
    mask = cv2.warpPerspective(np.ones((HEIGHT, WIDTH), np.float32), h, (WIDTH, HEIGHT))
    inside = cv2.erode((mask > 0.999).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    assert inside.mean() > 0.5
    return np.abs(warped - image_j.astype(np.float32))[inside].mean()


@pytest.mark.parametrize("turn_deg", [(8.0, 0.0, 0.0), (6.0, 4.0, 7.0)])
def test_flipped_renders_are_related_by_the_mirrored_labels(turn_deg):
    """Two renders from one centre, the second camera turned by yaw / pitch / roll: the
    flipped images are related by the homography of the mirrored labels at the mirrored
    intrinsics, and not by that of the original labels."""
    rng = np.random.default_rng(5)
    room = synthetic.make_room(rng)
    pose_i = synthetic.make_trajectory(rng, room, 10)[0]
    turn = Rotation.from_euler("YXZ", turn_deg, degrees=True).as_matrix()
    pose_j = pose_i.copy()
    pose_j[:3, :3] = pose_i[:3, :3] @ turn.T  # world-to-camera R_j = turn R_i
    images = np.stack([_render(room, pose_i, K), _render(room, pose_j, K)])
    rotations = np.stack([pose_i[:3, :3].T, pose_j[:3, :3].T]).astype(np.float32)
    flipped, mirrored, k_out = mirror.mirror_set(images, rotations, np.stack([K, K]))

    np.testing.assert_array_equal(flipped, images[:, :, ::-1])
    for r, m in zip(rotations, mirrored, strict=True):
        assert abs(np.linalg.det(m) - 1) < 1e-5
        want = Rotation.from_matrix(r.astype(np.float64)).as_euler("YXZ") * [-1, 1, -1]
        np.testing.assert_allclose(Rotation.from_matrix(m.astype(np.float64)).as_euler("YXZ"),
                                   want, atol=1e-5)  # yaw and roll change sign, pitch stays
    k_mirrored = K.copy()
    k_mirrored[0, 2] = WIDTH - 1 - K[0, 2]
    np.testing.assert_allclose(k_out, np.stack([k_mirrored] * 2), atol=1e-12)
    rel, rel_mirrored = rotations[1] @ rotations[0].T, mirrored[1] @ mirrored[0].T
    assert _warp_error(*images, K, rel) < 6.0  # the renders are what the test assumes
    exact = _warp_error(*flipped, k_mirrored, rel_mirrored)
    assert exact < 6.0
    assert exact < 0.5 * _warp_error(*flipped, k_mirrored, rel)
    assert exact < 0.5 * _warp_error(*flipped, K, rel_mirrored)  # the principal point moved


def test_pipeline_flips_images_and_mirrors_labels(tiny_dataset_root, tmp_path):
    index = make_sets.build_index("scannet", tiny_dataset_root, "train", tmp_path / "sets.npz",
                                  sets_per_scan=4, set_size=3, overlap_range=(0.3, 1.0), seed=0)
    kw = dict(image_size=32, seed=2, train=True, random_order=True)
    s_diag = np.array([-1.0, 1.0, 1.0])

    def take(batch_size=4, **extra):
        return next(iter(pipeline.make_dataset(index, batch_size=batch_size, **kw, **extra)))

    plain, off, on = (take(intrinsics=True), take(mirror_probability=0.0, intrinsics=True),
                      take(mirror_probability=1.0, intrinsics=True))
    for key in plain:
        np.testing.assert_array_equal(off[key], plain[key])
    # The flipped pixel x' = W - 1 - x of any ray is where the mirrored K sends S ray.
    ray = np.array([0.3, -0.2, 1.0])
    for k, k_flipped in zip(plain["intrinsics"].reshape(-1, 3, 3),
                            on["intrinsics"].reshape(-1, 3, 3), strict=True):
        x, x_flipped = k.astype(float) @ ray, k_flipped.astype(float) @ (s_diag * ray)
        np.testing.assert_allclose(x_flipped[:2], [32 - 1 - x[0], x[1]], atol=1e-4)
    np.testing.assert_array_equal(on["images"], plain["images"][:, :, :, ::-1])
    s = np.diag(s_diag)
    np.testing.assert_allclose(on["rotations"], s @ plain["rotations"] @ s, atol=1e-6)
    np.testing.assert_array_equal(on["jitter"], plain["jitter"])
    half = take(mirror_probability=0.5, batch_size=16)
    flipped = [np.array_equal(a, b[:, :, ::-1]) for a, b in
               zip(half["images"], take(batch_size=16)["images"], strict=True)]
    assert 0 < sum(flipped) < 16
    with pytest.raises(ValueError, match="mirror_probability"):
        pipeline.make_dataset(index, batch_size=4, **kw, mirror_probability=1.5)
