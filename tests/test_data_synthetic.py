"""Synthetic scenes: exact depth, determinism, sets in range, CLIs."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from earnet_jax.data import make_sets, overlap, scannet, synthetic


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    return synthetic.generate_dataset(root, num_scans=3, num_frames=100, size=(96, 72), seed=3)


def _distance_to_surfaces(points, size, boxes):
    """Distance of points `[P, 3]` to the nearest room plane or box surface."""
    room = np.min(np.abs(np.concatenate([points, points - size], -1)), -1)
    best = room
    for mn, mx in boxes:
        outside = np.linalg.norm(np.maximum(np.maximum(mn - points, points - mx), 0), axis=-1)
        inside = np.min(np.minimum(points - mn, mx - points), -1)
        best = np.minimum(best, np.where(outside > 0, outside, np.abs(inside)))
    return best


def test_render_depth_lies_on_scene_surfaces():
    rng = np.random.default_rng(0)
    room = synthetic.make_room(rng)
    poses = synthetic.make_trajectory(rng, room, 20)
    k = synthetic.default_intrinsics(64, 48)
    for pose in poses[::5]:
        _, depth, face = synthetic.render(room, pose, k, 64, 48)
        yy, xx = np.mgrid[0:48, 0:64]
        pix = np.stack([xx.ravel(), yy.ravel(), np.ones(xx.size)], -1)
        cam = (pix @ np.linalg.inv(k).T) * depth.reshape(-1, 1)
        world = cam @ pose[:3, :3].T + pose[:3, 3]
        assert np.all(depth > 0)
        assert np.max(_distance_to_surfaces(world, room.size, room.boxes)) < 1e-4
        assert np.any(face >= 6), "some furniture is visible over the 4 views"


def test_generation_is_deterministic(tmp_path):
    a = synthetic.generate_dataset(tmp_path / "a", num_scans=2, num_frames=4, size=(32, 24),
                                   seed=5, num_workers=1)
    b = synthetic.generate_dataset(tmp_path / "b", num_scans=2, num_frames=4, size=(32, 24),
                                   seed=5, num_workers=1)
    for rel in ("scans/scene0001_00/color/3.jpg", "scans/scene0001_00/depth/3.png",
                "scans/scene0001_00/pose/3.txt", "scannetv2_test.txt"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes()


def test_synthetic_sets_respect_overlap_range(synthetic_root, tmp_path):
    out = make_sets.build_index("scannet", synthetic_root, "train", tmp_path / "sets.npz",
                                sets_per_scan=10, seed=0)
    index = make_sets.load_index(out)
    assert index["image_paths"].shape == (20, 7)
    assert index["meta"]["sets_per_scan"] == {"scene0000_00": 10, "scene0001_00": 10}
    off = ~np.eye(7, dtype=bool)
    assert np.all((index["overlaps"][:, off] >= 0.4) & (index["overlaps"][:, off] <= 0.8))
    # Recompute one set's overlaps from the files.
    scan = scannet.read_scan(synthetic_root / "scans" / str(index["scan"][3]))
    pos = {f.frame_id: n for n, f in enumerate(scan.frames)}
    rows = [pos[f] for f in index["frame_ids"][3]]
    clouds = overlap.frame_clouds(scan)
    i, j = np.triu_indices(7, 1)
    o = overlap.pair_overlap(clouds, np.array(rows)[i], np.array(rows)[j])
    np.testing.assert_allclose(o, index["overlaps"][3][i, j], atol=1e-6)


def test_clis(tmp_path):
    subprocess.run([sys.executable, "-m", "earnet_jax.data.synthetic", "--out", str(tmp_path),
                    "--scans", "2", "--frames", "40", "--size", "64x48", "--seed", "1"],
                   check=True)
    assert (tmp_path / "scans/scene0001_00/color/39.jpg").is_file()
    out = tmp_path / "test.npz"
    subprocess.run([sys.executable, "-m", "earnet_jax.data.make_sets", "--dataset", "scannet",
                    "--root", str(tmp_path), "--split", "test", "--out", str(out),
                    "--sets_per_scan", "3", "--frame_range", "0:40", "--overlap_min", "0.3"],
                   check=True)
    index = make_sets.load_index(out)
    assert index["meta"]["split"] == "test" and index["meta"]["overlap_range"] == [0.3, 0.8]


def test_cli_photo_textures(tmp_path):
    real = tmp_path / "real" / "seq-01"
    real.mkdir(parents=True)
    for k in range(3):
        cv2.imwrite(str(real / f"frame-{k:06d}.color.png"), np.full((24, 32, 3), 40 * k, np.uint8))
    cli = [sys.executable, "-m", "earnet_jax.data.synthetic", "--out", str(tmp_path / "out"),
           "--scans", "1", "--frames", "2", "--size", "32x24", "--workers", "1",
           "--textures", "photos"]
    subprocess.run(cli + ["--texture_frames", f"{tmp_path / 'real'}:0:2"], check=True)
    scene = json.loads((tmp_path / "out/scans/scene0000_00/scene.json").read_text())
    assert scene["textures"] == "photos"
    bad = subprocess.run(cli + ["--texture_frames", f"{tmp_path / 'real'}:0"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "ROOT:FIRST:LAST" in bad.stderr
