"""COLMAP bridge (`averaging.colmap`): a database of synthetic matches of known poses,
written with pycolmap when importable (else with sqlite3 in COLMAP's schema), averaged by
the command; the rotations are compared with the known poses."""

import json
import pathlib
import sqlite3
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from earnet_jax.averaging import colmap
from earnet_jax.evaluation import metrics

try:
    import pycolmap
except ImportError:
    pycolmap = None

IMAGE_IDS = [1, 2, 4, 5, 7, 9, 10]  # not consecutive: the ids must be kept
LONELY = 6  # index of the image whose only pair is degenerate
CAMERAS = {1: (1, 640, 480, [500.0, 520.0, 320.0, 240.0]),  # PINHOLE
           3: (0, 600, 400, [450.0, 300.0, 200.0])}  # SIMPLE_PINHOLE
OUTLIER_PAIR = (1, 4)  # stored pose 40 degrees off: robust "gm" ignores it
SWAPPED_PAIR = (0, 3)  # written as (image 3, image 0): the database inverts it


def _hat(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _scene(seed=0, num_points=150):
    """Known world-to-camera R, t of 7 cameras looking at random points, intrinsics K,
    camera ids, names and noise-free keypoints `[7, P, 2]`."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.8, 0.8, (num_points, 3))
    rs, ts, ks, camera_ids, keypoints = [], [], [], [], []
    for k in range(len(IMAGE_IDS)):
        centre = 4.0 * Rotation.from_rotvec(rng.normal(0, 0.35, 3)).apply([0, 0, -1])
        z = -centre / np.linalg.norm(centre)
        x = np.cross(rng.normal(size=3), z)
        x /= np.linalg.norm(x)
        r = np.stack([x, np.cross(z, x), z])  # rows: camera axes in the world
        t = -r @ centre
        camera_id = 1 if k % 2 == 0 else 3
        model, _, _, p = CAMERAS[camera_id]
        f = (p[0], p[0]) if model == 0 else (p[0], p[1])
        c = p[1:3] if model == 0 else p[2:4]
        kmat = np.array([[f[0], 0, c[0]], [0, f[1], c[1]], [0, 0, 1]])
        cam = points @ r.T + t
        assert np.all(cam[:, 2] > 0)
        uv = cam @ kmat.T
        rs.append(r), ts.append(t), ks.append(kmat), camera_ids.append(camera_id)
        keypoints.append(uv[:, :2] / uv[:, 2:])
    names = [f"seq/frame_{k:03d}.jpg" for k in range(len(IMAGE_IDS) - 1)] + ["lonely.jpg"]
    return dict(R=np.array(rs), t=np.array(ts), K=np.array(ks), camera_ids=camera_ids,
                names=names, keypoints=np.array(keypoints, np.float32))


def _pairs(scene):
    """Two-view geometries `[(a, b, config, F, E, H, R or None, t, inliers)]` over image
    indices a < b: stored poses, E only and F only in turn, one outlier pose, one
    degenerate pair (with a wrong pose) to the lonely image."""
    out = []
    num = len(IMAGE_IDS) - 1
    for a in range(num):
        for b in range(a + 1, num):
            r = scene["R"][b] @ scene["R"][a].T
            t = scene["t"][b] - r @ scene["t"][a]
            e = _hat(t / np.linalg.norm(t)) @ r
            f = np.linalg.inv(scene["K"][b]).T @ e @ np.linalg.inv(scene["K"][a])
            count = 150 - 7 * ((a + b) % 5)  # unequal inlier counts
            inliers = np.repeat(np.arange(count, dtype=np.uint32)[:, None], 2, 1)
            kind = (a + b) % 3
            if (a, b) == OUTLIER_PAIR:
                wrong = Rotation.from_rotvec(np.radians(40) * np.array([0.6, 0.8, 0])).as_matrix()
                out.append((a, b, 2, f, e, None, wrong @ r, t, inliers))
            elif kind == 0 or (a, b) == SWAPPED_PAIR:
                out.append((a, b, 2, f, e, None, r, t, inliers))
            elif kind == 1:
                out.append((a, b, 2, None, e, None, None, None, inliers))
            else:
                out.append((a, b, 3, f, None, None, None, None, inliers))
    inliers = np.repeat(np.arange(20, dtype=np.uint32)[:, None], 2, 1)
    out.append((0, LONELY, 1, None, None, None, np.eye(3)[[1, 0, 2]] * [1, 1, -1], np.ones(3),
                inliers))
    return out


def _write_pycolmap(path, scene, pairs):
    with pycolmap.Database.open(str(path)) as db:
        for camera_id, (model, w, h, p) in CAMERAS.items():
            cam = pycolmap.Camera(model=pycolmap.CameraModelId(model), width=w, height=h,
                                  params=p)
            cam.camera_id = camera_id
            db.write_camera(cam, use_camera_id=True)
        for k, image_id in enumerate(IMAGE_IDS):
            im = pycolmap.Image(name=scene["names"][k], camera_id=scene["camera_ids"][k])
            im.image_id = image_id
            db.write_image(im, use_image_id=True)
            db.write_keypoints(image_id, scene["keypoints"][k])
        for a, b, config, f, e, h, r, t, inliers in pairs:
            g = pycolmap.TwoViewGeometry()
            g.config = config
            g.inlier_matches = inliers
            for name, m in (("F", f), ("E", e), ("H", h)):
                if m is not None:
                    setattr(g, name, m)
            if r is not None:
                g.cam2_from_cam1 = pycolmap.Rigid3d(
                    pycolmap.Rotation3d(Rotation.from_matrix(r).as_quat()), t)
            id1, id2 = IMAGE_IDS[a], IMAGE_IDS[b]
            db.write_matches(id1, id2, inliers)
            if (a, b) == SWAPPED_PAIR:
                g.invert()
                id1, id2 = id2, id1
            db.write_two_view_geometry(id1, id2, g)


SCHEMA = """
CREATE TABLE cameras (camera_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, model INTEGER
    NOT NULL, width INTEGER NOT NULL, height INTEGER NOT NULL, params BLOB,
    prior_focal_length INTEGER NOT NULL);
CREATE TABLE images (image_id INTEGER PRIMARY KEY AUTOINCREMENT NOT NULL, name TEXT NOT NULL
    UNIQUE, camera_id INTEGER NOT NULL);
CREATE TABLE keypoints (image_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL,
    cols INTEGER NOT NULL, data BLOB);
CREATE TABLE matches (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL,
    cols INTEGER NOT NULL, data BLOB);
CREATE TABLE two_view_geometries (pair_id INTEGER PRIMARY KEY NOT NULL, rows INTEGER NOT NULL,
    cols INTEGER NOT NULL, data BLOB, config INTEGER NOT NULL, F BLOB, E BLOB, H BLOB,
    qvec BLOB, tvec BLOB, camera1 BLOB, camera2 BLOB);
"""


def _blob(x, dtype=np.float64):
    return None if x is None else np.ascontiguousarray(x, dtype).tobytes()


def _write_sqlite(path, scene, pairs):
    """The same database in COLMAP's schema by hand (pairs stored as id1 < id2; pairs
    without a pose carry the identity, as older COLMAP stores them)."""
    with sqlite3.connect(path) as con:
        con.executescript(SCHEMA)
        for camera_id, (model, w, h, p) in CAMERAS.items():
            con.execute("INSERT INTO cameras VALUES (?, ?, ?, ?, ?, 0)",
                        (camera_id, model, w, h, _blob(p)))
        for k, image_id in enumerate(IMAGE_IDS):
            con.execute("INSERT INTO images VALUES (?, ?, ?)",
                        (image_id, scene["names"][k], scene["camera_ids"][k]))
            kp = scene["keypoints"][k]
            con.execute("INSERT INTO keypoints VALUES (?, ?, ?, ?)",
                        (image_id, *kp.shape, _blob(kp, np.float32)))
        for a, b, config, f, e, h, r, t, inliers in pairs:
            pair_id = IMAGE_IDS[a] * 2147483647 + IMAGE_IDS[b]
            # No pose: identity and zero translation, as COLMAP 3.x writes them.
            qvec = [1.0, 0, 0, 0] if r is None else Rotation.from_matrix(r).as_quat()[[3, 0, 1, 2]]
            t = np.zeros(3) if t is None else t
            con.execute("INSERT INTO matches VALUES (?, ?, ?, ?)",
                        (pair_id, *inliers.shape, _blob(inliers, np.uint32)))
            con.execute("INSERT INTO two_view_geometries VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, "
                        "NULL, NULL)", (pair_id, *inliers.shape, _blob(inliers, np.uint32),
                                        config, _blob(f), _blob(e), _blob(h), _blob(qvec),
                                        _blob(t)))


def _write(path, scene, pairs, backend):
    (_write_pycolmap if backend == "pycolmap" else _write_sqlite)(path, scene, pairs)
    return path


BACKENDS = ["sqlite"] + ([] if pycolmap is None else ["pycolmap"])


@pytest.fixture(scope="module")
def scene():
    return _scene()


def _read_images_txt(path):
    """image_id -> (R world-to-camera, tvec, camera_id, name), by hand."""
    lines = [line for line in path.read_text().splitlines() if not line.startswith("#")]
    out = {}
    for line in lines[::2]:
        v = line.split()
        q = np.array(v[1:5], float)
        out[int(v[0])] = (Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix(),
                          np.array(v[5:8], float), int(v[8]), v[9])
    assert all(not line for line in lines[1::2])  # empty POINTS2D lines
    return out


def _errors_deg(rotations, scene, indices):
    pred = np.stack([rotations[IMAGE_IDS[k]] for k in indices])
    return np.asarray(metrics.rotation_errors_deg(pred, scene["R"][indices]))


def _relative_errors_deg(rotations, scene, indices):
    """Angles of the error of every pair's relative rotation (gauge-free)."""
    errs = []
    for a in indices:
        for b in indices:
            est = rotations[IMAGE_IDS[b]] @ rotations[IMAGE_IDS[a]].T
            ref = scene["R"][b] @ scene["R"][a].T
            errs.append(Rotation.from_matrix(est.T @ ref).magnitude())
    return np.degrees(errs)


def _check_model(out, scene):
    """images.txt holds the connected images with the database's ids, names and camera
    ids, tvec 0, and rotations within 0.1 degrees of the known ones; returns it."""
    images = _read_images_txt(out / "images.txt")
    connected = [k for k in range(len(IMAGE_IDS)) if k != LONELY]
    assert sorted(images) == [IMAGE_IDS[k] for k in connected]
    for k in connected:
        _, tvec, camera_id, name = images[IMAGE_IDS[k]]
        assert (name, camera_id) == (scene["names"][k], scene["camera_ids"][k])
        np.testing.assert_array_equal(tvec, 0)
    rotations = {i: v[0] for i, v in images.items()}
    assert np.max(_errors_deg(rotations, scene, connected)) < 0.1
    assert np.max(_relative_errors_deg(rotations, scene, connected)) < 0.1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["left_out"] == ["lonely.jpg"]
    assert summary["skipped"] == {"config DEGENERATE": 1}
    assert summary["sources"] == {"pose": 6, "E": 5, "F": 4}
    assert summary["num_pairs_used"] == 15 and summary["ok"]
    return images


def test_command_recovers_known_rotations(tmp_path, scene, subprocess_env):
    """The command on a database written by pycolmap (sqlite3 without it)."""
    db = _write(tmp_path / "database.db", scene, _pairs(scene), BACKENDS[-1])
    out = tmp_path / "model"
    proc = subprocess.run([sys.executable, "-m", "earnet_jax.averaging.colmap", "--database",
                           str(db), "--out", str(out)], capture_output=True, text=True,
                          timeout=120, env=subprocess_env)
    assert proc.returncode == 0, proc.stderr
    images = _check_model(out, scene)
    assert "1 of 7 images are outside the largest connected component" in proc.stderr
    cameras = (out / "cameras.txt").read_text()
    assert "1 PINHOLE 640 480 500.0 520.0 320.0 240.0" in cameras
    assert "3 SIMPLE_PINHOLE 600 400 450.0 300.0 200.0" in cameras
    if pycolmap is not None:
        for model in (out, tmp_path / "text_only"):
            if model != out:  # the text files alone, without the .bin next to them
                model.mkdir()
                for name in ("cameras.txt", "images.txt", "points3D.txt"):
                    (model / name).write_text((out / name).read_text())
            rec = pycolmap.Reconstruction(str(model))
            assert {i: im.name for i, im in rec.images.items()} == {
                i: v[3] for i, v in images.items()}
            for i, im in rec.images.items():
                np.testing.assert_allclose(im.cam_from_world().rotation.matrix(),
                                           images[i][0], atol=1e-9)
            assert rec.cameras[3].model.name == "SIMPLE_PINHOLE"


def test_sqlite_database_uniform_weights(tmp_path, scene):
    """`run` on a database written by hand in COLMAP's schema, read by the sqlite3 reader,
    edges weighted uniformly."""
    db = _write(tmp_path / "database.db", scene, _pairs(scene), "sqlite")
    summary = colmap.run(db, tmp_path / "model", weights="uniform", reader="sqlite")
    assert summary["weights"] == "uniform" and summary["num_registered"] == 6
    _check_model(tmp_path / "model", scene)


@pytest.mark.skipif(pycolmap is None, reason="pycolmap is not importable")
def test_readers_agree(tmp_path, scene):
    db = _write(tmp_path / "database.db", scene, _pairs(scene), "pycolmap")
    by_pycolmap = colmap.read_database(db, "pycolmap")
    by_sqlite = colmap.read_database(db, "sqlite")
    assert by_pycolmap.images == by_sqlite.images
    assert len(by_pycolmap.geometries) == len(by_sqlite.geometries) == 16
    for g1, g2 in zip(by_pycolmap.geometries, by_sqlite.geometries, strict=True):
        assert (g1.image_id1, g1.image_id2, g1.config) == (g2.image_id1, g2.image_id2, g2.config)
        np.testing.assert_array_equal(g1.inliers, g2.inliers)
        for name in ("F", "E", "H", "rotation"):
            a, b = getattr(g1, name), getattr(g2, name)
            assert (a is None) == (b is None), name
            if a is not None:
                np.testing.assert_allclose(a, b, atol=1e-12)
    for image_id in IMAGE_IDS:
        np.testing.assert_array_equal(by_pycolmap.keypoints(image_id),
                                      by_sqlite.keypoints(image_id))


def test_decompositions_pick_the_true_rotation():
    """E decomposed by cheirality gives the true R_12, a panoramic H too; a plane seen from
    one side leaves two rotations, and the homography gives none."""
    rng = np.random.default_rng(1)
    r = Rotation.from_rotvec([0.1, -0.25, 0.05]).as_matrix()
    t = np.array([0.8, 0.1, -0.2])
    plane = np.c_[rng.uniform(-1, 1, (60, 2)), np.full(60, 4.0)]  # the plane z = 4
    x1 = plane[:, :2] / plane[:, 2:]
    cam2 = plane @ r.T + t
    x2 = cam2[:, :2] / cam2[:, 2:]
    h = r + np.outer(t, [0, 0, 1.0 / 4.0])
    assert colmap.rotation_from_homography(h, x1, x2) == (None, 0)
    est, _ = colmap.rotation_from_homography(2.0 * r, x1, x1 @ r[:2, :2].T, panoramic=True)
    assert Rotation.from_matrix(est.T @ r).magnitude() < 1e-9
    points = np.c_[rng.uniform(-1, 1, (60, 2)), rng.uniform(3, 5, 60)]
    cam2 = points @ r.T + t
    x1, x2 = points[:, :2] / points[:, 2:], cam2[:, :2] / cam2[:, 2:]
    est, count = colmap.rotation_from_essential(_hat(t) @ r, x1, x2)
    assert count == 60 and Rotation.from_matrix(est.T @ r).magnitude() < 1e-6
    est, count = colmap.rotation_from_essential(-_hat(t) @ r, x1, x2)  # E's sign is free
    assert count == 60 and Rotation.from_matrix(est.T @ r).magnitude() < 1e-6


@pytest.mark.parametrize("backend", BACKENDS)
def test_refuses_databases_without_geometries(tmp_path, scene, backend):
    empty = _write(tmp_path / "empty.db", scene, [], backend)
    with pytest.raises(colmap.DatabaseError, match=r"empty\.db: no two-view geometries"):
        colmap.read_database(empty)
    only_degenerate = _write(tmp_path / "degenerate.db", scene, _pairs(scene)[-1:], backend)
    with pytest.raises(colmap.DatabaseError,
                       match=r"degenerate\.db: no two-view geometry gives a rotation"):
        colmap.run(only_degenerate, tmp_path / "out")
    text = tmp_path / "notes.db"
    text.write_text("not a database\n" * 100)
    with pytest.raises(colmap.DatabaseError, match=r"notes\.db: not a COLMAP database"):
        colmap.read_database(text)
    other = tmp_path / "other.db"
    with sqlite3.connect(other) as con:
        con.execute("CREATE TABLE images (image_id INTEGER)")
    with pytest.raises(colmap.DatabaseError,
                       match=r"other\.db: not a COLMAP database \(no table cameras, "
                             r"two_view_geometries\)"):
        colmap.read_database(other)
    missing = tmp_path / "missing.db"
    with pytest.raises(colmap.DatabaseError, match=r"missing\.db: no such database file"):
        colmap.read_database(missing)
    assert not missing.exists()


def test_command_error_is_one_line(tmp_path, subprocess_env):
    missing = pathlib.Path(tmp_path) / "nowhere.db"
    proc = subprocess.run([sys.executable, "-m", "earnet_jax.averaging.colmap", "--database",
                           str(missing), "--out", str(tmp_path / "out")], capture_output=True,
                          text=True, timeout=120, env=subprocess_env)
    assert proc.returncode == 1
    assert proc.stderr.strip() == f"colmap: error: {missing}: no such database file"
    assert not missing.exists() and not (tmp_path / "out").exists()
