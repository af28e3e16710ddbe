"""Classical SIFT+MNN+5-point baseline against 7-Scenes ground truth."""

import cv2
import numpy as np
import pytest

from earnet_jax.evaluation import classical


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))))


def _frame(root, k):
    """(RGB image [480, 640, 3], world-to-camera R [3, 3]) of frame k."""
    image = cv2.cvtColor(cv2.imread(str(root / "seq-01" / f"frame-{k:06d}.color.jpg")),
                         cv2.COLOR_BGR2RGB)
    pose = np.loadtxt(root / "seq-01" / f"frame-{k:06d}.pose.txt")
    u, _, vt = np.linalg.svd(pose[:3, :3])  # the rotation blocks are not orthonormal
    return image, (u @ vt).T


@pytest.fixture(scope="module")
def scene(seven_scenes_root):
    frames = [0, 10, 100, 120, 200, 220, 240]
    images, rotations = zip(*(_frame(seven_scenes_root, k) for k in frames), strict=True)
    k = np.loadtxt(seven_scenes_root / "camera-intrinsics.txt")
    return dict(frames=frames, images=list(images), rotations=np.stack(rotations), k=k)


def test_pair_rotations_follow_project_convention(scene):
    """R from recoverPose(x_i, x_j) is R_ij = R_j R_i^T, not its transpose."""
    feats = classical.detect(scene["images"], num_features=1500)
    edge_i, edge_j = np.array([0, 2, 4, 4]), np.array([1, 3, 5, 6])  # frames 10 / 20 / 40 apart
    k = np.broadcast_to(scene["k"], (7, 3, 3))
    est = classical.estimate_relative_rotations(feats, k, edge_i, edge_j)
    assert est.ok.all() and est.num_failed == 0
    assert (est.inliers >= 15).all() and (est.matches >= est.inliers).all()
    r = scene["rotations"]
    for e, (i, j) in enumerate(zip(edge_i, edge_j, strict=True)):
        gt = r[j] @ r[i].T
        err = _angle_deg(est.rotations[e], gt)
        assert err < 5.0, (scene["frames"][i], scene["frames"][j], err)
        if _angle_deg(np.eye(3), gt) > 5.0:  # the transpose is distinguishable
            assert _angle_deg(est.rotations[e], gt.T) > 2 * err + 1.0


def test_failed_pair_gets_zero_confidence(scene):
    blank = np.full_like(scene["images"][0], 127)
    feats = classical.detect([scene["images"][0], blank, scene["images"][1]], num_features=500)
    k = np.broadcast_to(scene["k"], (3, 3, 3))
    est = classical.estimate_relative_rotations(feats, k, np.array([0, 0, 1]), np.array([1, 2, 2]))
    np.testing.assert_array_equal(est.ok, [False, True, False])
    assert est.num_failed == 2
    conf = classical.inlier_confidence(est.inliers)
    assert conf[0] == 0 and conf[2] == 0 and 0 < conf[1] < 1
    np.testing.assert_array_equal(est.rotations[0], np.eye(3))


def test_different_intrinsics_per_image(scene):
    """Downscaling one image by 2 (and its K) gives the same rotation."""
    small = cv2.resize(scene["images"][3], (320, 240), interpolation=cv2.INTER_AREA)
    k_small = np.diag([0.5, 0.5, 1.0]) @ scene["k"]
    feats = classical.detect([scene["images"][2], small], num_features=1500)
    est = classical.estimate_relative_rotations(
        feats, np.stack([scene["k"], k_small]), np.array([0]), np.array([1]))
    r = scene["rotations"]
    assert est.ok[0]
    assert _angle_deg(est.rotations[0], r[3] @ r[2].T) < 5.0


def test_classical_image_set_absolute_rotations(scene):
    result = classical.classical_image_set(scene["images"], scene["k"], num_features=1000)
    assert result.ok
    assert result.rotations.shape == (7, 3, 3)
    assert result.model_seconds > 0 and result.averaging_seconds >= 0
    pred, gt = result.rotations, scene["rotations"]
    # Gauge: align by the chordal mean of pred_i^T gt_i.
    u, _, vt = np.linalg.svd(np.einsum("nji,njk->ik", pred, gt))
    s = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    errors = [_angle_deg(p @ s, g) for p, g in zip(pred, gt, strict=True)]
    assert np.median(errors) < 5.0, errors


def test_disconnected_set_is_not_ok(scene):
    """A blank image has no matches: its edges fail and the graph falls apart."""
    images = scene["images"][:3] + [np.full_like(scene["images"][0], 127)]
    result = classical.classical_image_set(images, scene["k"], num_features=500)
    assert not result.ok
    assert result.num_failed_pairs >= 3
    assert np.all(result.confidences[result.edge_j == 3] == 0)


def test_degenerate_matches_fail_the_pair_instead_of_raising():
    # All matches on one pixel: OpenCV's 5-point solver asserts (cv2.error).
    k = np.array([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])
    same = np.tile([[10.0, 10.0]], (20, 1))
    r, inliers = classical.relative_rotation(same, same + 1.0, k, k)
    np.testing.assert_array_equal(r, np.eye(3))
    assert inliers == 0
