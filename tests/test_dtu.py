"""The DTU reader on both layouts (MVSNet cam.txt, IDR / NeuS cameras*.npz), written here
from known K, R and camera centres; angle-sampled index building and the cross
evaluation on an IDR folder."""

import logging
import pathlib
import runpy

import cv2
import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from earnet_jax.data import dtu, make_sets
from earnet_jax.evaluation import engine as evaluation
from earnet_jax.evaluation import setups
from earnet_jax.models import earnet as model_lib

TINY = pathlib.Path(__file__).resolve().parents[1] / "configs" / "tiny_test.py"
IMAGE_WH = (32, 24)


def _cameras(seed, num_views, spread_deg=40.0):
    """Known cameras around the origin: `(K [V, 3, 3], R [V, 3, 3] world-to-camera,
    centres [V, 3])`. Each looks roughly at the origin from about 5 units, tilted by up
    to `spread_deg` / 2 about a random axis (roll included), with its own K."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(num_views, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    tilt = np.radians(rng.uniform(0, spread_deg / 2, (num_views, 1)))
    r = Rotation.from_rotvec(axes * tilt).as_matrix()  # world-to-camera
    ahead = np.zeros((num_views, 3))
    ahead[:, 2] = rng.uniform(4.0, 6.0, num_views)  # the origin in camera coordinates
    centres = -np.einsum("vji,vj->vi", r, ahead)
    k = np.zeros((num_views, 3, 3))
    k[:, 0, 0], k[:, 1, 1] = rng.uniform(30, 40, num_views), rng.uniform(30, 40, num_views)
    k[:, 0, 1] = rng.uniform(-0.5, 0.5, num_views)
    k[:, 0, 2] = IMAGE_WH[0] / 2 + rng.uniform(-1, 1, num_views)
    k[:, 1, 2] = IMAGE_WH[1] / 2 + rng.uniform(-1, 1, num_views)
    k[:, 2, 2] = 1
    return k, r, centres


def _png(path, rng):
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), rng.integers(0, 255, (IMAGE_WH[1], IMAGE_WH[0], 3), np.uint8))


def write_idr_scan(scan_dir, k, r, centres, *, camera_file="cameras.npz", name="{:06d}.png",
                   scale=2.0, shift=(0.3, -0.2, 0.1), seed=0):
    """An IDR / NeuS scan folder: `world_mat_v = lambda_v K [R | -R C]` (lambda_v random,
    some negative: projections are defined up to scale) in world coordinates, and
    `scale_mat_v` mapping the unit sphere to the world (scale, shift). The pose the
    reader returns lives in the normalised frame: centre `(C - shift) / scale`."""
    rng = np.random.default_rng(seed)
    scale_mat = np.eye(4)
    scale_mat[:3, :3] *= scale
    scale_mat[:3, 3] = shift
    arrays = {}
    for v in range(len(k)):
        k4 = np.eye(4)
        k4[:3, :3] = k[v]
        rt = np.eye(4)
        rt[:3, :3], rt[:3, 3] = r[v], -r[v] @ centres[v]
        world = k4 @ rt
        world[:3] *= rng.choice([-1, 1]) * rng.uniform(0.5, 3.0)
        arrays[f"world_mat_{v}"] = world
        arrays[f"world_mat_inv_{v}"] = np.linalg.inv(world)  # NeuS files carry these too
        arrays[f"scale_mat_{v}"] = scale_mat
        _png(scan_dir / "image" / name.format(v), rng)
        _png(scan_dir / "mask" / name.format(v), rng)
    scan_dir.mkdir(parents=True, exist_ok=True)
    np.savez(scan_dir / camera_file, **arrays)
    return (np.asarray(centres) - np.asarray(shift)) / scale


def _rows(matrix):
    """A matrix as cam.txt rows, every digit of each float kept."""
    return "\n".join(" ".join(repr(float(x)) for x in row) for row in matrix)


def write_mvsnet(root, k, r, centres, scans=("scan1_train",), seed=0):
    """MVSNet layout: `Cameras/XXXXXXXX_cam.txt` (extrinsic `[R | -R C]`, K, depth line)
    and `Rectified/<scan>/rect_{v+1:03d}_3_r5000.png`."""
    rng = np.random.default_rng(seed)
    (root / "Cameras").mkdir(parents=True)
    for v in range(len(k)):
        ext = np.eye(4)
        ext[:3, :3], ext[:3, 3] = r[v], -r[v] @ centres[v]
        text = f"extrinsic\n{_rows(ext)}\n\nintrinsic\n{_rows(k[v])}\n\n425.0 2.5\n"
        (root / "Cameras" / f"{v:08d}_cam.txt").write_text(text)
        for scan in scans:
            _png(root / "Rectified" / scan / f"rect_{v + 1:03d}_3_r5000.png", rng)


@pytest.mark.parametrize("layout", ["idr", "idr_sphere_unpadded", "mvsnet"])
def test_reader_returns_the_written_cameras(tmp_path, layout):
    k, r, centres = _cameras(0, 12)
    if layout == "mvsnet":
        write_mvsnet(tmp_path, k, r, centres)
        expected_centres = centres
    else:
        # Unpadded names: "10.png" sorts before "2.png", view numbers must not.
        expected_centres = write_idr_scan(
            tmp_path / "scan1", k, r, centres,
            **(dict(camera_file="cameras_sphere.npz", name="{}.png") if "sphere" in layout
               else {}))
    scans, missing = dtu.read_split(tmp_path, "test")
    (scan,) = scans
    assert scan.scan_id == "scan1" and missing == {} and scan.skip_counts() == {}
    assert [f.frame_id for f in scan.frames] == list(range(12))
    for v, frame in enumerate(scan.frames):
        assert frame.depth_path is None
        np.testing.assert_allclose(frame.intrinsics, k[v], atol=1e-6)
        np.testing.assert_allclose(frame.rotation, r[v], atol=1e-6)
        np.testing.assert_allclose(frame.pose[:3, 3], expected_centres[v], atol=1e-6)
        assert pathlib.Path(frame.image_path).is_file()
    if layout != "mvsnet":  # the sphere centre lies ahead: its depth is the nominal one
        depth = [(r[v] @ (-expected_centres[v]))[2] for v in range(12)]
        np.testing.assert_allclose([f.nominal_depth for f in scan.frames], depth, atol=1e-6)
        scans, _ = dtu.read_split(tmp_path, "test", frame_range=(3, 7))
        assert [f.frame_id for f in scans[0].frames] == [3, 4, 5, 6]


def test_idr_skips_are_counted_and_logged(tmp_path, caplog):
    k, r, centres = _cameras(1, 8)
    write_idr_scan(tmp_path / "scan4", k, r, centres)
    write_idr_scan(tmp_path / "scan9", k[:2], r[:2], centres[:2])
    scan4 = tmp_path / "scan4"
    png = (scan4 / "image" / "000002.png").read_bytes()
    (scan4 / "image" / "000002.png").write_bytes(png[: len(png) // 2])  # truncated
    (scan4 / "image" / "000005.png").unlink()  # a camera without its image
    (scan4 / "image" / "000030.png").write_bytes(png)  # an image without a camera
    (scan4 / "image" / "cover.png").write_bytes(png)  # not a view number
    arrays = dict(np.load(scan4 / "cameras.npz"))
    arrays["world_mat_6"] = np.full((4, 4), np.nan)
    np.savez(scan4 / "cameras.npz", **arrays)
    for name in ("000000.png", "000001.png"):
        (tmp_path / "scan9" / "image" / name).write_bytes(b"")
    (tmp_path / "test.txt").write_text("scan4 scan9\n")
    write_idr_scan(tmp_path / "scan5", k, r, centres)  # not listed in test.txt
    with caplog.at_level(logging.WARNING, logger=dtu.__name__):
        scans, missing = dtu.read_split(tmp_path, "test")
    (scan,) = scans
    assert scan.scan_id == "scan4" and missing == {"scan9": "no readable images"}
    assert [f.frame_id for f in scan.frames] == [0, 1, 3, 4, 7]
    assert scan.skip_counts() == {"truncated_file": 1, "missing_file": 1, "missing_camera": 1,
                                  "unnumbered_image": 1, "invalid_pose": 1}
    assert "7 images skipped in 2 scans" in caplog.text


def test_no_dtu_layout_is_a_clear_error(tmp_path):
    (tmp_path / "scan1" / "image").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match="MVSNet layout .* IDR / NeuS layout"):
        dtu.read_split(tmp_path, "test")


@pytest.fixture
def idr_root(tmp_path):
    """Two IDR scans of 10 views each, cameras within 40 degrees of one another."""
    known = {}
    for s, name in enumerate(("scan24", "scan37")):
        k, r, centres = _cameras(10 + s, 10)
        write_idr_scan(tmp_path / "dtu" / name, k, r, centres, seed=s)
        known[name] = r
    return tmp_path / "dtu", known


def test_dtu_index_is_sampled_by_angle(idr_root, tmp_path):
    root, known = idr_root
    angle_range = (8.0, 30.0)
    out = make_sets.build_index("dtu", root, "test", tmp_path / "d.npz", sets_per_scan=4,
                                set_size=3, angle_range=angle_range, seed=0)
    index = make_sets.load_index(out)
    assert index["meta"]["sampling"] == "angle" and index["meta"]["angle_range"] == [8, 30]
    assert sorted(index["meta"]["sets_per_scan"].items()) == [("scan24", 4), ("scan37", 4)]
    for scan_id, ids, rotations, angles in zip(index["scan"], index["frame_ids"],
                                               index["rotations"], index["angles"], strict=True):
        r = known[scan_id][ids]
        np.testing.assert_allclose(rotations, r, atol=1e-6)
        for a in range(3):
            for b in range(a + 1, 3):
                angle = np.degrees(Rotation.from_matrix(r[b] @ r[a].T).magnitude())
                assert angle_range[0] <= angle <= angle_range[1]
                assert angles[a, b] == pytest.approx(angle, abs=1e-3)


@pytest.mark.slow
def test_cross_setup_runs_on_an_idr_folder(idr_root, tmp_path):
    """The cross evaluation's DTU path end to end: index, pipeline, an (untrained) tiny
    EAR-Net, identity and the SIFT baseline (FrameLookup on the IDR layout)."""
    root, _ = idr_root
    config = runpy.run_path(str(TINY))["get_config"]()
    config.model.image_size = config.data.image_size
    config.evals.update(dtu_root=str(root), cross_sets_per_scan=2, cross_angle_range=(8.0, 30.0),
                        variants=("EAR-Net",), classical_max_sets=1, batch_size=2)
    model = model_lib.build_model(config.model)
    variables = model_lib.init_variables(model, jax.random.key(0), config.data.set_size,
                                         tuple(config.data.image_size))
    results = setups.make("cross", config, tmp_path / "eval").run(config.model, variables)
    rows = results["datasets"]["dtu"]["rows"]
    assert rows["EAR-Net"]["nt"] == rows[evaluation.IDENTITY_NAME]["nt"] == 4
    assert rows[evaluation.CLASSICAL_NAME]["total_pairs"] == 6  # one set of 4 images
    index = make_sets.load_index(tmp_path / "eval" / "indices" / "cross_dtu.npz")
    assert index["meta"]["sampling"] == "angle" and index["meta"]["angle_range"] == [8, 30]
    assert (tmp_path / "eval" / "cross" / "results.md").is_file()
