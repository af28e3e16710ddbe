"""Rotation augmentation (data.rotation_augment) against the synthetic renderer; the
border-safe zoom against brute force and a warped mask; intrinsics through make_sets
and prepare against closed forms; the pipeline with it on (images and labels match
renders at the labels' poses) and off (as without it)."""

import itertools
import json

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from earnet_jax.data import intrinsics, make_sets, pipeline, prepare, synthetic
from earnet_jax.data import rotation_augment as ra

# The HoloLens sample's K (off-centre principal point, fx != fy) at a quarter of 540x360.
HOLOLENS_K = np.array([[495.5678, 0, 269.5029], [0, 495.4820, 169.1941], [0, 0, 1]])
QUARTER = np.diag([0.25, 0.25, 1.0])
RANGES = ra.RotationRanges(yaw_deg=6, pitch_deg=4, roll_deg=8)


def _room_and_pose(seed=3):
    rng = np.random.default_rng(seed)
    room = synthetic.make_room(rng)
    return room, synthetic.make_trajectory(rng, room, 10)[0]


def _turned(pose, d_rotation):
    """Camera-to-world pose of the camera turned by dR about its centre (R' = dR R)."""
    out = pose.copy()
    out[:3, :3] = pose[:3, :3] @ d_rotation.T
    return out


def _render(room, pose, k, width, height, supersample=3):
    """The renderer's view at K, `[H, W, 3]` uint8, rendered `supersample` times larger and
    area-averaged (a point-sampled render aliases the 1 cm texels)."""
    s = supersample
    k_big = np.array([[s, 0, (s - 1) / 2], [0, s, (s - 1) / 2], [0, 0, 1]]) @ k
    big, _, _ = synthetic.render(room, pose, k_big, s * width, s * height)
    return cv2.resize(big, (width, height), interpolation=cv2.INTER_AREA)


def _mad(a, b, border=2):
    crop = (slice(border, -border), slice(border, -border))
    return np.abs(a.astype(np.float64) - b.astype(np.float64))[crop].mean()


def test_camera_rotation_is_scipys_yxz_and_draws_stay_in_range():
    angles = np.random.default_rng(0).uniform(-1, 1, (20, 3))
    np.testing.assert_allclose(ra.camera_rotation(*angles.T),
                               Rotation.from_euler("YXZ", angles).as_matrix(), atol=1e-12)
    d = ra.draw_rotations(np.random.default_rng(1), RANGES, 500)
    drawn = np.degrees(Rotation.from_matrix(d).as_euler("YXZ"))
    assert np.all(np.abs(drawn) <= [6, 4, 8]) and np.all(np.abs(drawn).max(0) > [5.5, 3.5, 7.5])


@pytest.mark.parametrize("angles", [(6, 4, 8), (-6, 4, -8), (3, -2, 5)])
def test_warp_matches_render_from_the_turned_camera(angles):
    room, pose = _room_and_pose()
    width, height = 96, 72
    k = synthetic.default_intrinsics(width, height)
    k_out = ra.zoomed_intrinsics(k, ra.border_safe_zoom(k, (height, width), RANGES))
    d_rotation = ra.camera_rotation(*np.radians(angles))
    source = _render(room, pose, k, width, height)
    turned = _render(room, _turned(pose, d_rotation), k_out, width, height)
    warped = ra.warp_image(source, ra.homography(k, d_rotation, k_out))
    zoomed_only = ra.warp_image(source, ra.homography(k, np.eye(3), k_out))
    assert _mad(warped, turned) < 2.0  # grey levels: bilinear resampling
    assert _mad(warped, turned) < 0.1 * min(_mad(zoomed_only, turned), _mad(source, turned))


@pytest.mark.parametrize("axis", ["yaw", "pitch", "roll"])
def test_labels_are_the_renderers_poses(axis):
    """The renderer's own yaw / pitch / roll turn a camera about its y / x / z axis (yaw
    at zero pitch and roll, pitch at zero roll): the label of the warped image is the
    renderer's pose there, and the image its render."""
    room, _ = _room_and_pose()
    yaw, pitch, roll = 0.7, (0.0 if axis == "yaw" else -0.2), (0.0 if axis != "roll" else 0.1)
    delta = np.radians(5.0)
    changed = {"yaw": (yaw + delta, pitch, roll), "pitch": (yaw, pitch + delta, roll),
               "roll": (yaw, pitch, roll + delta)}[axis]
    look = lambda y, p, r: synthetic._look_rotation(np.array([y]), np.array([p]),  # noqa: E731
                                                     np.array([r]))[0]
    pose, target = np.eye(4), np.eye(4)
    pose[:3, :3], target[:3, :3] = look(yaw, pitch, roll), look(*changed)
    pose[:3, 3] = target[:3, 3] = room.size / 2
    # The renderer's yaw turns about world z (up), at zero pitch and roll camera -y; its
    # pitch looks up (about camera -x); its roll turns the image axes by +delta.
    angles = {"yaw": (delta, 0, 0), "pitch": (0, -delta, 0), "roll": (0, 0, -delta)}[axis]
    d_rotation = ra.camera_rotation(*angles)
    width, height = 80, 60
    k = synthetic.default_intrinsics(width, height)
    ranges = ra.RotationRanges(5, 5, 5)
    source = _render(room, pose, k, width, height)
    images, labels, k_given = ra.rotate_images(
        source[None], pose[None, :3, :3].transpose(0, 2, 1), k[None], d_rotation[None], ranges)
    np.testing.assert_allclose(labels[0], target[:3, :3].T, atol=1e-6)
    k_out = ra.zoomed_intrinsics(k, ra.border_safe_zoom(k, (height, width), ranges))
    np.testing.assert_allclose(k_given[0], k_out, rtol=1e-12)  # the camera it rendered
    rendered = _render(room, target, k_out, width, height)
    turned_back = ra.warp_image(source, ra.homography(k, d_rotation.T, k_out))
    assert _mad(images[0], rendered) < min(3.0, 0.25 * _mad(turned_back, rendered))


def _brute_force_zoom(k, hw, rotations):
    """Least zoom per rotation that maps every border pixel of the output inside the
    source's pixel centres, by bisection on direct projection."""
    h, w = hw
    xs, ys = np.arange(w, dtype=float), np.arange(h, dtype=float)
    border = np.concatenate([np.stack([xs, 0 * xs], -1), np.stack([xs, 0 * xs + h - 1], -1),
                             np.stack([0 * ys, ys], -1), np.stack([0 * ys + w - 1, ys], -1)])
    pixels = np.concatenate([border, np.ones((len(border), 1))], -1)

    def inside(z):
        k_out = k * np.stack([z, z, np.ones_like(z)], -1)[:, None, :]
        back = k @ np.swapaxes(rotations, -1, -2) @ np.linalg.inv(k_out)  # output -> source
        src = pixels[None] @ np.swapaxes(back, -1, -2)  # [M, P, 3]
        x, y = src[..., 0] / src[..., 2], src[..., 1] / src[..., 2]
        ok = (src[..., 2] > 0) & (x >= -1e-9) & (x <= w - 1 + 1e-9) & (y >= -1e-9) \
            & (y <= h - 1 + 1e-9)
        return ok.all(-1)

    lo, hi = np.full(len(rotations), 0.5), np.full(len(rotations), 4.0)
    for _ in range(45):
        mid = (lo + hi) / 2
        good = inside(mid)
        hi, lo = np.where(good, mid, hi), np.where(good, lo, mid)
    return hi


@pytest.mark.parametrize("ranges", [RANGES, ra.RotationRanges(0, 0, 12),
                                    ra.RotationRanges(10, 2, 0)], ids=str)
def test_border_safe_zoom_is_the_least_safe_zoom(ranges):
    k, hw = QUARTER @ HOLOLENS_K, (90, 135)
    zoom = ra.border_safe_zoom(k, hw, ranges)
    top = ranges.radians()
    vertices = np.array(list(itertools.product(*[(-t, t) for t in top])))
    angles = np.concatenate([vertices, np.random.default_rng(0).uniform(-top, top, (300, 3))])
    needed = _brute_force_zoom(k, hw, ra.camera_rotation(*angles.T))
    assert needed.max() <= zoom + 1e-9  # safe for every sampled rotation
    assert needed.max() >= zoom - 1e-6  # and no larger than the worst of them needs
    # A mask warped at the largest angles never takes a border (constant 0) pixel...
    mask = np.full(hw, 255, np.uint8)
    k_out = ra.zoomed_intrinsics(k, zoom)
    for yaw, pitch, roll in vertices:
        h_matrix = ra.homography(k, ra.camera_rotation(yaw, pitch, roll), k_out)
        warped = cv2.warpPerspective(mask, h_matrix, hw[::-1], flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        assert warped.min() == 255
    # ...and one percent less zoom lets the worst rotation see beyond the border.
    worst = angles[needed.argmax()]
    k_less = ra.zoomed_intrinsics(k, 0.99 * zoom)
    warped = cv2.warpPerspective(mask, ra.homography(k, ra.camera_rotation(*worst), k_less),
                                 hw[::-1], flags=cv2.INTER_LINEAR,
                                 borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    assert warped.min() < 255


def test_zero_ranges_zoom_nothing_and_bad_ranges_are_rejected(one_set):
    k = synthetic.default_intrinsics(64, 48)
    assert ra.border_safe_zoom(k, (48, 64), ra.RotationRanges()) == 1.0
    assert not ra.RotationRanges().active and not ra.RotationRanges(5, probability=0).active
    assert ra.RotationRanges.from_config(None) == ra.RotationRanges()
    with pytest.raises(ValueError, match="unknown keys"):
        ra.RotationRanges.from_config(dict(yaw=5))
    for bad in (dict(yaw_deg=-1), dict(roll_deg=float("nan")), dict(pitch_deg=90),
                dict(probability=1.5)):
        with pytest.raises(ValueError, match="rotation_augment"):
            ra.RotationRanges.from_config(bad)
    with pytest.raises(ValueError, match=r"need a zoom of 2.32 > 2.0"):
        ra.border_safe_zoom(k, (48, 64), ra.RotationRanges(10, 8, 10))
    # The pipeline checks an index's cameras when it is made, before the first batch.
    with pytest.raises(ValueError, match=r"need a zoom of .* > 2.0"):
        pipeline.make_dataset(one_set[2], image_size=SIZE, keep_aspect_ratio=True, batch_size=1,
                              seed=0, train=True, rotation_augment=dict(yaw_deg=10, roll_deg=10))


def test_resized_intrinsics_closed_form_and_render():
    seven_scenes = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])
    # 480x640 -> 120x160: a quarter, no crop.
    np.testing.assert_allclose(
        intrinsics.resized_intrinsics(seven_scenes, (480, 640), (120, 160), True),
        [[585 / 4, 0, 320.5 / 4 - 0.5], [0, 585 / 4, 240.5 / 4 - 0.5], [0, 0, 1]])
    # 360x540 -> 120x160 keeping the aspect ratio: a third (120x180), 10 columns cut left.
    np.testing.assert_allclose(
        intrinsics.resized_intrinsics(HOLOLENS_K, (360, 540), (120, 160), True),
        [[495.5678 / 3, 0, 270.0029 / 3 - 0.5 - 10], [0, 495.4820 / 3, 169.6941 / 3 - 0.5],
         [0, 0, 1]])
    # Squashed 48x64 -> 32x32: x by a half, y by two thirds.
    np.testing.assert_allclose(
        intrinsics.resized_intrinsics(seven_scenes, (48, 64), (32, 32)),
        [[585 / 2, 0, 320.5 / 2 - 0.5], [0, 585 * 2 / 3, 240.5 * 2 / 3 - 0.5], [0, 0, 1]])
    # A render resized by the pipeline's resize looks like a render at the resized K.
    room, pose = _room_and_pose()
    k = synthetic.default_intrinsics(96, 72)
    big, _, _ = synthetic.render(room, pose, k, 96, 72)
    small = prepare.resize_image(big, (30, 30), True)  # 72x96 -> 30x40, 5 columns cut left
    k_small = intrinsics.resized_intrinsics(k, (72, 96), (30, 30), True)
    direct = _render(room, pose, k_small, 30, 30)
    # K scaled without the half-pixel terms puts the principal point 0.29 pixels off.
    naive = np.diag([30 / 72, 30 / 72, 1]) @ k - [[0, 0, 5], [0, 0, 0], [0, 0, 0]]
    shifted = _render(room, pose, naive, 30, 30)
    assert _mad(small, direct, 1) < 0.3 * _mad(small, shifted, 1)


@pytest.fixture(scope="module")
def two_sizes(tmp_path_factory):
    """Two synthetic scans; scan 1's colour images upscaled to twice its depth maps'
    size (as ScanNet's are larger than its depth), so its K must follow."""
    root = tmp_path_factory.mktemp("two_sizes")
    synthetic.generate_dataset(root, num_scans=2, num_frames=24, size=(48, 36), seed=5,
                               num_workers=1)
    (root / "scannetv2_train.txt").write_text("scene0000_00\nscene0001_00\n")
    for path in (root / "scans" / "scene0001_00" / "color").glob("*.jpg"):
        cv2.imwrite(str(path), cv2.resize(cv2.imread(str(path)), (96, 72)))
    return root


def test_index_intrinsics_on_each_image_files_grid(two_sizes, tmp_path):
    index_file = make_sets.build_index("scannet", two_sizes, "train", tmp_path / "sets.npz",
                                       sets_per_scan=2, set_size=3, overlap_range=(0.1, 1.0),
                                       num_outliers=2, seed=0)
    index = make_sets.load_index(index_file)
    k = synthetic.default_intrinsics(48, 36)
    k_double = np.array([[2 * k[0, 0], 0, (k[0, 2] + 0.5) * 2 - 0.5],
                         [0, 2 * k[1, 1], (k[1, 2] + 0.5) * 2 - 0.5], [0, 0, 1]])
    upscaled = np.char.find(index["image_paths"], "scene0001_00") >= 0
    assert upscaled.any() and (~upscaled).any() and index["outlier"].any()
    np.testing.assert_allclose(index["intrinsics"][upscaled], np.broadcast_to(
        k_double, (upscaled.sum(), 3, 3)))
    np.testing.assert_allclose(index["intrinsics"][~upscaled], np.broadcast_to(
        k, ((~upscaled).sum(), 3, 3)))
    # Prepared at 24x24 (aspect kept): both sizes end on the same grid, so the same K.
    prepared = make_sets.load_index(prepare.prepare(index_file, tmp_path / "p", 24, True))
    expected = intrinsics.resized_intrinsics(k, (36, 48), (24, 24), True)
    np.testing.assert_allclose(prepared["intrinsics"].reshape(-1, 3, 3),
                               np.broadcast_to(expected, (upscaled.size, 3, 3)), atol=1e-9)
    assert abs(expected[0, 0] - k[0, 0] * 24 / 36) < 1e-12  # scaled by the height


SIZE = (40, 40)


@pytest.fixture(scope="module")
def one_set(tmp_path_factory):
    """A one-scan synthetic dataset with one set of 3, prepared at 40x40 (aspect kept)."""
    root = tmp_path_factory.mktemp("one_set")
    synthetic.generate_dataset(root, num_scans=1, num_frames=20, size=(64, 48), seed=9,
                               num_workers=1)
    index = make_sets.build_index("scannet", root, "train", root / "sets.npz", sets_per_scan=1,
                                  set_size=3, overlap_range=(0.3, 1.0), seed=0)
    return root, index, prepare.prepare(index, root / "prepared", SIZE, True)


def test_pipeline_images_and_labels_match_renders_at_the_labels(one_set):
    root, index_file, prepared_file = one_set
    index, prepared = make_sets.load_index(index_file), make_sets.load_index(prepared_file)
    batch = next(iter(pipeline.make_dataset(
        prepared_file, image_size=SIZE, keep_aspect_ratio=True, batch_size=2, seed=0,
        train=True, rotation_augment=dict(yaw_deg=6, pitch_deg=4, roll_deg=8),
        intrinsics=True)))
    assert set(batch) == {"images", "rotations", "jitter", "intrinsics"}
    seed = json.loads((root / "scans" / "scene0000_00" / "scene.json").read_text())["seed"]
    room = synthetic.make_room(np.random.default_rng(seed))
    originals = np.load(root / "prepared" / prepared["meta"]["images_file"])[
        prepared["image_idx"][0]]
    for images, labels, cameras in zip(batch["images"], batch["rotations"],
                                       batch["intrinsics"], strict=True):
        for m, (image, label) in enumerate(zip(images, labels, strict=True)):
            k = prepared["intrinsics"][0, m]
            turn = np.degrees(Rotation.from_matrix(label @ index["rotations"][0, m].T)
                              .as_euler("YXZ"))
            assert np.all(np.abs(turn) <= [6 + 1e-4, 4 + 1e-4, 8 + 1e-4])
            pose = np.loadtxt(root / "scans" / "scene0000_00" / "pose" /
                              f"{index['frame_ids'][0, m]}.txt")
            pose[:3, :3] = label.T.astype(np.float64)
            k_out = ra.zoomed_intrinsics(k, ra.border_safe_zoom(k, SIZE, RANGES))
            np.testing.assert_allclose(cameras[m], k_out, rtol=1e-6)  # the batch's K
            rendered = _render(room, pose, k_out, *SIZE[::-1])
            # JPEG, sensor noise and two resamplings separate them by a few grey levels.
            assert _mad(image, rendered) < 0.25 * _mad(originals[m], rendered)
            assert _mad(image, rendered) < 6.0


def test_pipeline_off_is_as_before_and_old_indexes_need_re_preparing(one_set, tmp_path):
    _, _, prepared_file = one_set
    index = make_sets.load_index(prepared_file)
    old_file = tmp_path / prepared_file.name  # as prepared before intrinsics existed
    (tmp_path / index["meta"]["images_file"]).symlink_to(
        prepared_file.parent / index["meta"]["images_file"])
    np.savez(old_file, **{k: v for k, v in index.items() if k not in ("intrinsics", "meta")},
             meta=np.array(json.dumps(index["meta"])))
    kw = dict(image_size=SIZE, keep_aspect_ratio=True, batch_size=2, seed=3, train=True)
    take = lambda f, **extra: next(iter(pipeline.make_dataset(f, **kw, **extra)))  # noqa: E731
    plain = take(prepared_file)
    for f, extra in [(prepared_file, dict(rotation_augment=dict(yaw_deg=0.0, pitch_deg=0.0,
                                                                 roll_deg=0.0))),
                     (prepared_file, dict(rotation_augment=dict(roll_deg=5, probability=0))),
                     (old_file, {}), (old_file, dict(rotation_augment=None))]:
        other = take(f, **extra)
        assert set(other) == set(plain)
        for key in plain:
            np.testing.assert_array_equal(other[key], plain[key])
    # Evaluation never augments, whatever the config says.
    evaluated = next(iter(pipeline.make_dataset(
        old_file, image_size=SIZE, keep_aspect_ratio=True, batch_size=1, seed=0, train=False,
        rotation_augment=dict(roll_deg=5))))
    np.testing.assert_array_equal(evaluated["rotations"][0],
                                  index["rotations"][0].astype(np.float32))
    with pytest.raises(ValueError, match="holds no intrinsics.*data_config.json"):
        take(old_file, rotation_augment=dict(roll_deg=5))
    with pytest.raises(ValueError, match="match_intrinsics.*hold none"):
        take(old_file, intrinsics=True)
    # On: the same sets, jitter factors and sizes; turned images and labels.
    on = take(prepared_file, rotation_augment=dict(roll_deg=5))
    np.testing.assert_array_equal(on["jitter"], plain["jitter"])
    assert on["images"].shape == plain["images"].shape and on["images"].dtype == np.uint8
    assert not np.array_equal(on["images"], plain["images"])
    turn = Rotation.from_matrix(on["rotations"].reshape(-1, 3, 3).astype(np.float64)
                                @ np.swapaxes(plain["rotations"].reshape(-1, 3, 3), 1, 2))
    angles = np.degrees(turn.as_euler("YXZ"))
    assert np.abs(angles[:, :2]).max() < 1e-3 and 0 < np.abs(angles[:, 2]).max() <= 5 + 1e-3


def test_raw_index_warps_like_the_prepared_one(one_set):
    _, index_file, prepared_file = one_set
    kw = dict(image_size=SIZE, keep_aspect_ratio=True, batch_size=2, seed=1, train=True,
              rotation_augment=dict(yaw_deg=3, roll_deg=4), images_per_example=2)
    raw = next(iter(pipeline.make_dataset(index_file, **kw)))
    ready = next(iter(pipeline.make_dataset(prepared_file, **kw)))
    np.testing.assert_array_equal(raw["rotations"], ready["rotations"])
    np.testing.assert_array_equal(raw["images"], ready["images"])
