"""Readers (ScanNet layout with broken frames, real 7-Scenes, DTU), corrupted
sets and the view graph."""

import pathlib

import numpy as np
import pytest

from earnet_jax.data import dtu, make_sets, overlap, sampling, scannet, seven_scenes, synthetic


@pytest.fixture(scope="module")
def broken_scannet(tmp_path_factory):
    """Two synthetic scans; scene0000_00 gets a -inf pose (frame 2), a missing
    colour image (frame 5) and a truncated JPEG (frame 7)."""
    root = tmp_path_factory.mktemp("scannet")
    synthetic.generate_dataset(root, num_scans=2, num_frames=30, size=(64, 48), seed=2,
                               num_workers=1)
    (root / "scannetv2_train.txt").write_text("scene0000_00\nscene0001_00\nscene9999_00\n")
    scan = root / "scans" / "scene0000_00"
    np.savetxt(scan / "pose" / "2.txt", np.full((4, 4), -np.inf))
    (scan / "color" / "5.jpg").unlink()
    jpg = (scan / "color" / "7.jpg").read_bytes()
    (scan / "color" / "7.jpg").write_bytes(jpg[: len(jpg) // 2])
    return root


def test_scannet_skips_and_counts_broken_frames(broken_scannet):
    scans, missing = scannet.read_split(broken_scannet, "train")
    assert [s.scan_id for s in scans] == ["scene0000_00", "scene0001_00"]
    assert list(missing) == ["scene9999_00"]
    s = scans[0]
    assert s.skip_counts() == {"invalid_pose": 1, "missing_file": 1, "truncated_file": 1}
    assert s.skipped["truncated_file"][0].endswith("color/7.jpg")
    ids = [f.frame_id for f in s.frames]
    assert len(ids) == 27 and {2, 5, 7}.isdisjoint(ids) and ids == sorted(ids)
    assert ids[:10] == [0, 1, 3, 4, 6, 8, 9, 10, 11, 12]  # numeric, not lexicographic
    pose = np.loadtxt(broken_scannet / "scans/scene0000_00/pose/10.txt")
    np.testing.assert_allclose(s.frames[ids.index(10)].rotation, pose[:3, :3].T, atol=1e-8)


def test_corrupted_sets_and_view_graph(broken_scannet, tmp_path):
    out = make_sets.build_index("scannet", broken_scannet, "train", tmp_path / "c.npz",
                                sets_per_scan=2, set_size=3, overlap_range=(0.3, 0.95), seed=0,
                                num_outliers=4)
    index = make_sets.load_index(out)
    assert index["image_paths"].shape == (4, 7)
    assert index["outlier"][:, 3:].all() and not index["outlier"][:, :3].any()
    for scan_id, paths in zip(index["scan"], index["image_paths"], strict=True):
        assert all(scan_id in p for p in paths[:3]) and not any(scan_id in p for p in paths[3:])
    assert index["meta"]["skipped_frames"]["scene0000_00"]["truncated_file"] == 1

    scan = scannet.read_scan(broken_scannet / "scans" / "scene0001_00")
    clouds = overlap.frame_clouds(scan)
    edges = sampling.view_graph(clouds, temporal_window=2, neighbours=3, candidates=8)
    assert edges.ndim == 2 and edges.shape[1] == 2 and np.all(edges[:, 0] < edges[:, 1])
    assert {(0, 1), (0, 2), (28, 29)} <= set(map(tuple, edges.tolist()))
    assert len(edges) > 2 * 29 - 1  # overlap-ranked edges beyond the temporal ones
    o = overlap.pair_overlap(clouds, edges[:, 0], edges[:, 1])
    far = edges[:, 1] - edges[:, 0] > 2
    assert np.all(o[far] >= 0.1)


def test_outliers_from_another_dataset(broken_scannet, tmp_path):
    """A single-scan dataset draws its outlier images from the given outlier source."""
    single = tmp_path / "single"
    (single / "scans").mkdir(parents=True)
    (single / "scans" / "scene0001_00").symlink_to(broken_scannet / "scans" / "scene0001_00")
    (single / "scannetv2_test.txt").write_text("scene0001_00\n")
    with pytest.raises(ValueError, match="at least two scans"):
        make_sets.build_index("scannet", single, "test", tmp_path / "a.npz", sets_per_scan=1,
                              set_size=3, overlap_range=(0.3, 0.95), num_outliers=2)
    out = make_sets.build_index("scannet", single, "test", tmp_path / "b.npz", sets_per_scan=2,
                                set_size=3, overlap_range=(0.3, 0.95), num_outliers=2,
                                outlier_source=("scannet", broken_scannet, "train"))
    index = make_sets.load_index(out)
    assert index["image_paths"].shape == (2, 5)
    for paths in index["image_paths"]:
        assert all("scene0001_00" in p for p in paths[:3])
        assert all("scene0000_00" in p for p in paths[3:])  # the only other scan


def _project(m):
    u, _, vt = np.linalg.svd(m)
    return u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt


def test_seven_scenes_real_sample(seven_scenes_root, tmp_path):
    scans, _ = seven_scenes.read_split(seven_scenes_root, "test")
    (scan,) = scans
    assert len(scan.frames) == 500 and scan.scan_id == "seq-01"
    r = np.stack([f.pose[:3, :3] for f in scan.frames])
    assert np.abs(r @ np.swapaxes(r, 1, 2) - np.eye(3)).max() < 1e-6
    assert np.allclose(np.linalg.det(r), 1, atol=1e-6)

    frames = [scan.frames[k] for k in (0, 1, 400)]
    sub = seven_scenes.Scan(scan.scan_id, frames, depth_invalid=scan.depth_invalid)
    clouds = overlap.frame_clouds(sub)
    self_o, next_o, far_o = overlap.pair_overlap(clouds, [0, 0, 0], [0, 1, 2])
    assert self_o > 0.99 and next_o > 0.8 and far_o < next_o

    out = make_sets.build_index("7scenes", seven_scenes_root, "test", tmp_path / "7s.npz",
                                sets_per_scan=5, seed=0, frame_step=10)
    index = make_sets.load_index(out)
    assert len(index["scan"]) == 5
    off = ~np.eye(7, dtype=bool)
    assert np.all((index["overlaps"][:, off] >= 0.4) & (index["overlaps"][:, off] <= 0.8))
    # Ground-truth relative rotation of a sampled pair, rebuilt by hand.
    s = 2
    a, b = (pathlib.Path(p) for p in index["image_paths"][s, [1, 4]])
    ta = np.loadtxt(str(a).replace(".color.jpg", ".pose.txt"))
    tb = np.loadtxt(str(b).replace(".color.jpg", ".pose.txt"))
    ri, rj = _project(ta[:3, :3]).T, _project(tb[:3, :3]).T
    rel = index["rotations"][s, 4] @ index["rotations"][s, 1].T
    np.testing.assert_allclose(rel, rj @ ri.T, atol=1e-6)


def test_dtu_layout(tmp_path):
    rng = np.random.default_rng(0)
    cams = tmp_path / "Cameras"
    cams.mkdir()
    images = tmp_path / "Rectified" / "scan1_train"
    images.mkdir(parents=True)
    poses = synthetic._look_rotation(np.radians([0, 8, 16, 24]), np.zeros(4), np.zeros(4))
    for v, r_wc in enumerate(poses):
        ext = np.eye(4)
        ext[:3, :3] = r_wc.T
        ext[:3, 3] = -r_wc.T @ np.array([0, 0, 0.1 * v])
        k = np.array([[361.5, 0, 82.9], [0, 361.5, 66.4], [0, 0, 1]])
        text = ("extrinsic\n" + "\n".join(" ".join(map(str, row)) for row in ext)
                + "\n\nintrinsic\n" + "\n".join(" ".join(map(str, row)) for row in k)
                + "\n\n425.0 2.5\n")
        (cams / f"{v:08d}_cam.txt").write_text(text)
        if v != 3:  # view 3 has no image: reported, not silent
            synthetic.cv2.imwrite(str(images / f"rect_{v + 1:03d}_3_r5000.png"),
                                  rng.integers(0, 255, (128, 160, 3), np.uint8))
    scans, missing = dtu.read_split(tmp_path, "test")
    (scan,) = scans
    assert scan.scan_id == "scan1" and [f.frame_id for f in scan.frames] == [0, 1, 2]
    assert scan.skip_counts() == {"missing_file": 1}
    np.testing.assert_allclose(scan.frames[1].rotation, poses[1].T, atol=1e-9)
    clouds = overlap.frame_clouds(scan)
    o = overlap.pair_overlap(clouds, [0, 0], [1, 2])
    assert 1 > o[0] > o[1] > 0
