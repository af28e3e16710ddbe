"""COLMAP bridge: averages the relative rotations of a COLMAP database into absolute ones.

    python -m earnet_jax.averaging.colmap --database DB --out DIR \
        [--weights inliers|uniform] [--robust gm] [--reader auto|pycolmap|sqlite]

Reads the database's `images`, `cameras` and `two_view_geometries` (inlier matches,
config, F, E, H, qvec/tvec) and, where a pair has no stored pose, the `keypoints` of its
two images; with pycolmap (`pycolmap.Database`) when importable, else with sqlite3
(read-only). Opening a database with pycolmap, as with any COLMAP tool, upgrades an older
schema in place; `--reader sqlite` never writes to it.

Each pair (image_id1 < image_id2) gives `R_12 = R_2 R_1^T` (COLMAP's `cam2_from_cam1`,
the project's convention with i = image 1): the stored pose where there is one, else E
(or `E = K2^T F K1`, or H: first for PLANAR / PANORAMIC pairs, as COLMAP's
EstimateTwoViewGeometryPose does) decomposed by cheirality on the inlier matches
(cv2.recoverPose; homographies: most points in front, none where two rotations tie).
Pairs of config UNDEFINED, DEGENERATE, WATERMARK or MULTIPLE, and pairs whose geometry
gives no rotation, are skipped and counted. The edges, weighted by inlier count (divided
by the largest) or uniformly, are averaged by
`sparse.sparse_cara` (robust "gm" by default) on the largest connected component of the
view graph; images outside it are logged and listed in the summary, not written.

Writes to DIR, in COLMAP's text model format (rotations only: qvec of the world-to-camera
rotation, tvec 0, no points; gauge: the component's first image id gets the identity):
    cameras.txt    the database's cameras (ids, models, params kept)
    images.txt     the component's images (database image ids, camera ids and names)
    points3D.txt   empty
    summary.json   counts of pairs used / skipped by reason, rotation sources, components,
                   the images left out
and, with pycolmap, the same model as cameras.bin, images.bin, points3D.bin, rigs.bin,
frames.bin (`pycolmap.Reconstruction.write_binary`; COLMAP reads .bin before .txt).
A missing file, a file that is not a COLMAP database, or one without two-view
geometries is refused: one line on stderr naming the file, exit code 1.
"""

import collections
import contextlib
import dataclasses
import json
import logging
import pathlib
import sqlite3
import sys

import cv2
import numpy as np
import scipy.sparse
import scipy.sparse.csgraph
from absl import app, flags
from scipy.spatial.transform import Rotation

try:
    import pycolmap
except ImportError:  # the sqlite3 reader and the text writer need no pycolmap
    pycolmap = None

log = logging.getLogger(__name__)

MAX_IMAGE_ID = 2147483647  # COLMAP: pair_id = image_id1 * MAX_IMAGE_ID + image_id2
# COLMAP's TwoViewGeometry::ConfigurationType values.
CONFIGS = {0: "UNDEFINED", 1: "DEGENERATE", 2: "CALIBRATED", 3: "UNCALIBRATED", 4: "PLANAR",
           5: "PANORAMIC", 6: "PLANAR_OR_PANORAMIC", 7: "WATERMARK", 8: "MULTIPLE",
           9: "CALIBRATED_RIG"}
SKIPPED_CONFIGS = (0, 1, 7, 8)
HOMOGRAPHY_CONFIGS = (4, 5, 6)  # COLMAP takes these pairs' pose from H
# Camera models by id: (name, number of focal lengths at the start of params).
CAMERA_MODELS = {0: ("SIMPLE_PINHOLE", 1), 1: ("PINHOLE", 2), 2: ("SIMPLE_RADIAL", 1),
                 3: ("RADIAL", 1), 4: ("OPENCV", 2), 5: ("OPENCV_FISHEYE", 2),
                 6: ("FULL_OPENCV", 2), 7: ("FOV", 2), 8: ("SIMPLE_RADIAL_FISHEYE", 1),
                 9: ("RADIAL_FISHEYE", 1), 10: ("THIN_PRISM_FISHEYE", 2),
                 11: ("RAD_TAN_THIN_PRISM_FISHEYE", 2)}
REQUIRED_TABLES = ("cameras", "images", "two_view_geometries")
MIN_POINTS = 5  # fewest inliers in front of both cameras for a decomposed rotation
ROBUST_CHOICES = ("none", "l2", "cauchy", "gm", "l1/2")
BINARY_FILES = ("cameras", "images", "points3D", "rigs", "frames")


class DatabaseError(ValueError):
    """A database this bridge refuses; the message is one line naming the file."""


@dataclasses.dataclass(frozen=True)
class Camera:
    model_id: int
    width: int
    height: int
    params: np.ndarray

    @property
    def model_name(self):
        if self.model_id in CAMERA_MODELS:
            return CAMERA_MODELS[self.model_id][0]
        if pycolmap is not None:
            return pycolmap.CameraModelId(self.model_id).name
        raise ValueError(f"camera model id {self.model_id} is unknown without pycolmap")

    def calibration(self):
        """K `[3, 3]` from the leading focal length(s) and principal point."""
        if self.model_id not in CAMERA_MODELS:
            return self._pycolmap().calibration_matrix()
        p = self.params
        f = (p[0], p[0]) if CAMERA_MODELS[self.model_id][1] == 1 else (p[0], p[1])
        c = p[1:3] if CAMERA_MODELS[self.model_id][1] == 1 else p[2:4]
        return np.array([[f[0], 0, c[0]], [0, f[1], c[1]], [0, 0, 1]], np.float64)

    def normalize(self, xy):
        """Pixel coordinates `[M, 2]` -> normalized camera coordinates `[M, 2]`;
        undistorted by pycolmap when importable, else by K^-1 alone."""
        if pycolmap is not None:
            return np.asarray(self._pycolmap().cam_from_img(np.asarray(xy, np.float64)))
        k = self.calibration()
        return (np.asarray(xy, np.float64) - k[:2, 2]) / np.diag(k)[:2]

    def _pycolmap(self):
        return pycolmap.Camera(model=self.model_name, width=self.width, height=self.height,
                               params=self.params)


@dataclasses.dataclass
class Geometry:
    """One pair's two-view geometry, oriented image_id1 -> image_id2 (id1 < id2)."""

    image_id1: int
    image_id2: int
    config: int
    inliers: np.ndarray  # [M, 2] keypoint indices in image 1, image 2
    F: np.ndarray | None = None
    E: np.ndarray | None = None
    H: np.ndarray | None = None
    rotation: np.ndarray | None = None  # stored cam2_from_cam1 rotation [3, 3]


@dataclasses.dataclass
class Database:
    images: dict  # image_id -> (name, camera_id)
    cameras: dict  # camera_id -> Camera
    geometries: list  # [Geometry]
    keypoints: object  # image_id -> [K, 2] pixel coordinates
    close: object  # releases the database


def pair_id_to_images(pair_id):
    return int(pair_id) // MAX_IMAGE_ID, int(pair_id) % MAX_IMAGE_ID


def _matrix(value):
    """A stored 3x3 matrix, or None where it is missing, all zero or not finite."""
    if value is None:
        return None
    m = np.frombuffer(value, np.float64) if isinstance(value, bytes) else np.asarray(value)
    if m.size != 9 or not np.all(np.isfinite(m)) or not np.any(m):
        return None
    return m.astype(np.float64).reshape(3, 3)


def _stored_rotation(qvec_wxyz, tvec):
    """The stored pose's rotation, or None where there is none: missing, not a unit-able
    quaternion, or identity with zero translation (older COLMAP's default when it did
    not estimate the pose)."""
    if qvec_wxyz is None:
        return None
    q = np.asarray(qvec_wxyz, np.float64).ravel()
    t = np.zeros(3) if tvec is None else np.asarray(tvec, np.float64).ravel()
    if q.size != 4 or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-12:
        return None
    q = q / np.linalg.norm(q)
    if abs(abs(q[0]) - 1.0) < 1e-12 and not np.any(t):
        return None
    return Rotation.from_quat(q[[1, 2, 3, 0]]).as_matrix()


def _connect(path):
    """Read-only sqlite3 connection (never creates the file)."""
    return sqlite3.connect(f"{pathlib.Path(path).resolve().as_uri()}?mode=ro", uri=True)


def check_database(path):
    """Raises DatabaseError unless `path` is a COLMAP database with two-view geometries;
    returns the path. Read-only (a missing file is not created)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DatabaseError(f"{path}: no such database file")
    try:
        with contextlib.closing(_connect(path)) as con:
            tables = {r[0] for r in con.execute(
                "SELECT name FROM sqlite_master WHERE type='table'")}
            missing = [t for t in REQUIRED_TABLES if t not in tables]
            if missing:
                raise DatabaseError(f"{path}: not a COLMAP database (no table "
                                    f"{', '.join(missing)})")
            count = con.execute("SELECT COUNT(*) FROM two_view_geometries").fetchone()[0]
    except sqlite3.DatabaseError as e:
        raise DatabaseError(f"{path}: not a COLMAP database ({e})") from None
    if not count:
        raise DatabaseError(f"{path}: no two-view geometries (run COLMAP's matcher, which "
                            "verifies the matches, first)")
    return path


def read_database(path, reader="auto"):
    """Database of `path` (checked by `check_database`). reader: "pycolmap", "sqlite" or
    "auto" (pycolmap when importable)."""
    path = check_database(path)
    if reader == "auto":
        reader = "sqlite" if pycolmap is None else "pycolmap"
    if reader == "pycolmap":
        if pycolmap is None:
            raise DatabaseError(f"{path}: --reader pycolmap, but pycolmap is not importable")
        return _read_pycolmap(path)
    if reader != "sqlite":
        raise ValueError(f"reader must be auto, pycolmap or sqlite, got {reader!r}")
    return _read_sqlite(path)


def _read_pycolmap(path):
    try:
        db = pycolmap.Database.open(str(path))
    except (RuntimeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise DatabaseError(f"{path}: pycolmap cannot open it ({first})") from None
    images = {im.image_id: (im.name, im.camera_id) for im in db.read_all_images()}
    cameras = {c.camera_id: Camera(int(c.model), c.width, c.height, np.asarray(c.params))
               for c in db.read_all_cameras()}
    geometries = []
    for pair_id, g in zip(*db.read_two_view_geometries(), strict=True):
        rotation = None
        if g.cam2_from_cam1 is not None:
            xyzw = np.asarray(g.cam2_from_cam1.rotation.quat)
            rotation = _stored_rotation(xyzw[[3, 0, 1, 2]], g.cam2_from_cam1.translation)
        geometries.append(Geometry(*pair_id_to_images(pair_id), int(g.config),
                                   np.asarray(g.inlier_matches, np.int64).reshape(-1, 2),
                                   _matrix(g.F), _matrix(g.E), _matrix(g.H), rotation))
    cache = {}

    def keypoints(image_id):
        if image_id not in cache:
            cache[image_id] = np.asarray(db.read_keypoints(image_id), np.float64)[:, :2]
        return cache[image_id]

    return Database(images, cameras, geometries, keypoints, db.close)


def _read_sqlite(path):
    con = _connect(path)
    images = {int(i): (name, int(c))
              for i, name, c in con.execute("SELECT image_id, name, camera_id FROM images")}
    cameras = {int(c): Camera(int(m), int(w), int(h), np.frombuffer(p, np.float64).copy())
               for c, m, w, h, p in con.execute(
                   "SELECT camera_id, model, width, height, params FROM cameras")}
    columns = {r[1] for r in con.execute("PRAGMA table_info(two_view_geometries)")}
    pose = "qvec, tvec" if {"qvec", "tvec"} <= columns else "NULL, NULL"  # COLMAP < 3.7
    geometries = []
    for pair_id, rows, cols, data, config, f, e, h, qvec, tvec in con.execute(
            f"SELECT pair_id, rows, cols, data, config, F, E, H, {pose} "
            "FROM two_view_geometries"):
        inliers = (np.frombuffer(data, np.uint32).reshape(rows, cols)[:, :2].astype(np.int64)
                   if rows and data else np.zeros((0, 2), np.int64))
        rotation = _stored_rotation(
            None if not qvec else np.frombuffer(qvec, np.float64),
            None if not tvec else np.frombuffer(tvec, np.float64))
        geometries.append(Geometry(*pair_id_to_images(pair_id), int(config), inliers,
                                   _matrix(f), _matrix(e), _matrix(h), rotation))
    cache = {}

    def keypoints(image_id):
        if image_id not in cache:
            row = con.execute("SELECT rows, cols, data FROM keypoints WHERE image_id = ?",
                              (image_id,)).fetchone()
            cache[image_id] = (np.zeros((0, 2)) if row is None or not row[0] else
                               np.frombuffer(row[2], np.float32).reshape(row[0], row[1])[:, :2]
                               .astype(np.float64))
        return cache[image_id]

    return Database(images, cameras, geometries, keypoints, con.close)


def _in_front(r, t, x1, x2):
    """How many correspondences (normalized `[M, 2]`) triangulate in front of both
    cameras `[I | 0]` and `[R | t]`."""
    p2 = np.hstack([r, np.reshape(t, (3, 1))])
    x = cv2.triangulatePoints(np.eye(3, 4), p2, x1.T, x2.T)
    x = x[:3] / x[3]
    return int(np.sum((x[2] > 0) & ((r @ x + np.reshape(t, (3, 1)))[2] > 0)))


def rotation_from_essential(e, x1, x2):
    """`(R_12, points in front)` of essential matrix e and normalized matches `[M, 2]`
    (cv2.recoverPose: the decomposition with most points in front of both cameras)."""
    count, r, _, _ = cv2.recoverPose(e, x1, x2, np.eye(3))
    return r, int(count)


def rotation_from_homography(h, x1, x2, panoramic=False):
    """`(R_12, points in front)` of a homography on normalized coordinates: for a pure
    rotation (panoramic) its projection onto SO(3), else the decomposition
    (cv2.decomposeHomographyMat) with most points in front of both cameras;
    `(None, 0)` where two rotations (more than 0.1 degrees apart) tie, as the two
    plane normals of a single plane seen from one side do."""
    if panoramic:
        u, _, vt = np.linalg.svd(h / np.cbrt(np.linalg.det(h)))
        return u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt, len(x1)
    _, rs, ts, _ = cv2.decomposeHomographyMat(h, np.eye(3))
    counts = np.array([_in_front(r, t, x1, x2) for r, t in zip(rs, ts, strict=True)])
    best = [rs[k] for k in np.flatnonzero(counts == counts.max())]
    if any(Rotation.from_matrix(r.T @ best[0]).magnitude() > np.radians(0.1) for r in best):
        return None, 0
    return best[0], int(counts.max())


def relative_rotation(geometry, database):
    """`(R_12, source)` of one pair, or `(None, reason)`: source "pose", "E", "F" or "H"."""
    g = geometry
    if g.config in SKIPPED_CONFIGS:
        return None, f"config {CONFIGS[g.config]}"
    if g.rotation is not None:
        return g.rotation, "pose"
    if len(g.inliers) < MIN_POINTS:
        return None, "too few inliers"
    cam1 = database.cameras[database.images[g.image_id1][1]]
    cam2 = database.cameras[database.images[g.image_id2][1]]
    kp1, kp2 = database.keypoints(g.image_id1), database.keypoints(g.image_id2)
    if np.max(g.inliers[:, 0]) >= len(kp1) or np.max(g.inliers[:, 1]) >= len(kp2):
        return None, "inliers without keypoints"
    x1 = cam1.normalize(kp1[g.inliers[:, 0]])
    x2 = cam2.normalize(kp2[g.inliers[:, 1]])
    finite = np.all(np.isfinite(x1), 1) & np.all(np.isfinite(x2), 1)  # unprojectable
    x1, x2 = x1[finite], x2[finite]
    k1, k2 = cam1.calibration(), cam2.calibration()
    candidates = [("E", g.E), ("F", None if g.F is None else k2.T @ g.F @ k1)]
    h = None if g.H is None else np.linalg.inv(k2) @ g.H @ k1
    candidates.insert(0 if g.config in HOMOGRAPHY_CONFIGS else 2, ("H", h))
    for source, m in candidates:
        if m is None:
            continue
        if source == "H":
            r, count = rotation_from_homography(m, x1, x2, panoramic=g.config == 5)
        else:
            r, count = rotation_from_essential(m, x1, x2)
        if r is not None and count >= MIN_POINTS:
            return r, source
    return None, "no decomposition passes cheirality"


def components(edge_i, edge_j, num_images):
    """Connected-component labels `[N]` of the edge list, 0 for the largest (ties: the
    one holding the lowest vertex), then by decreasing size."""
    graph = scipy.sparse.coo_matrix((np.ones(len(edge_i)), (edge_i, edge_j)),
                                    (num_images, num_images))
    _, labels = scipy.sparse.csgraph.connected_components(graph, directed=False)
    order = np.argsort(-np.bincount(labels), kind="stable")
    return np.argsort(order)[labels]


def average(database, weights="inliers", robust="gm"):
    """Averages the database's rotations. Returns `(rotations, summary)`: rotations maps
    image_id -> world-to-camera `[3, 3]` for the largest component; summary is a dict of
    counts and the images left out. Raises DatabaseError when no pair gives a rotation."""
    # JAX loads here, once the database has been read: refusals come without its start-up.
    from earnet_jax.averaging import sparse
    from earnet_jax.averaging.options import CaraOptions

    if weights not in ("inliers", "uniform"):
        raise ValueError(f"weights must be inliers or uniform, got {weights!r}")
    ids = sorted(database.images)
    index = {image_id: k for k, image_id in enumerate(ids)}
    skipped, sources, edges = collections.Counter(), collections.Counter(), {}
    for g in database.geometries:
        if g.image_id1 not in index or g.image_id2 not in index or g.image_id1 == g.image_id2:
            skipped["unknown image"] += 1
            continue
        r, what = relative_rotation(g, database)
        if r is None:
            skipped[what] += 1
            continue
        sources[what] += 1
        i, j = index[g.image_id1], index[g.image_id2]
        if i > j:  # pair ids order the image ids; kept in case a writer did not
            i, j, r = j, i, r.T
        edges[(i, j)] = (r, len(g.inliers))
    for reason, count in sorted(skipped.items()):
        log.warning("skipped %d pairs: %s", count, reason)
    if not edges:
        raise DatabaseError(f"no two-view geometry gives a rotation (skipped: {dict(skipped)})")
    keys = sorted(edges)
    edge_i = np.array([k[0] for k in keys], np.int32)
    edge_j = np.array([k[1] for k in keys], np.int32)
    rel = np.stack([edges[k][0] for k in keys])
    conf = np.array([edges[k][1] for k in keys], np.float64)
    conf = np.ones_like(conf) if weights == "uniform" else conf / max(conf.max(), 1.0)
    labels = components(edge_i, edge_j, len(ids))
    keep = labels == 0
    inside = keep[edge_i]  # both ends share a component
    sub = np.cumsum(keep) - 1  # the component's images renumbered 0..n-1
    n = int(keep.sum())
    options = CaraOptions(robust=None if robust == "none" else robust,
                          weighting="uniform" if weights == "uniform" else "confidence")
    result = sparse.sparse_cara(sub[edge_i[inside]], sub[edge_j[inside]], rel[inside],
                                conf[inside], n, options)
    rot = np.asarray(result.rotations, np.float64)
    rot = _project(rot @ rot[0].T)  # gauge: the component's first image id gets the identity
    left_out = [database.images[ids[k]][0] for k in np.flatnonzero(~keep)]
    if left_out:
        log.warning("%d of %d images are outside the largest connected component (%d "
                    "images) and are not written: %s", len(left_out), len(ids), n,
                    ", ".join(left_out))
    summary = dict(num_images=len(ids), num_geometries=len(database.geometries),
                   num_pairs_used=int(inside.sum()), num_pairs_outside=int((~inside).sum()),
                   skipped=dict(skipped), sources=dict(sources),
                   component_sizes=np.bincount(labels).tolist(), num_registered=n,
                   left_out=left_out, weights=weights, robust=robust, ok=bool(result.ok))
    return {ids[k]: rot[sub[k]] for k in np.flatnonzero(keep)}, summary


def _project(m):
    """Nearest rotations `[..., 3, 3]` (float64 rounding of the solver's float32)."""
    u, _, vt = np.linalg.svd(m)
    d = np.linalg.det(u @ vt)
    return u @ (vt * np.stack([np.ones_like(d), np.ones_like(d), d], -1)[..., :, None])


def write_model(out, database, rotations):
    """Writes cameras.txt, images.txt, points3D.txt (and with pycolmap the .bin files) to
    `out`; returns the directory."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list with one line of data per camera:",
             "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
             f"# Number of cameras: {len(database.cameras)}"]
    for camera_id, c in sorted(database.cameras.items()):
        params = " ".join(repr(float(p)) for p in c.params)
        lines.append(f"{camera_id} {c.model_name} {c.width} {c.height} {params}")
    (out / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(rotations)}, mean observations per image: 0"]
    for image_id, r in sorted(rotations.items()):
        x, y, z, w = Rotation.from_matrix(r).as_quat(canonical=True).tolist()
        name, camera_id = database.images[image_id]
        lines += [f"{image_id} {w!r} {x!r} {y!r} {z!r} 0 0 0 {camera_id} {name}", ""]
    (out / "images.txt").write_text("\n".join(lines) + "\n")
    (out / "points3D.txt").write_text(
        "# 3D point list with one line of data per point:\n"
        "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n"
        "# Number of points: 0, mean track length: 0\n")
    stale = [out / f"{n}.bin" for n in BINARY_FILES if (out / f"{n}.bin").exists()]
    if pycolmap is not None:
        rec = pycolmap.Reconstruction()
        rec.read_text(str(out))  # read_text: not an earlier run's .bin files
        rec.write_binary(str(out))
    elif stale:  # COLMAP would read them before the text files
        log.warning("removing %s of an earlier model", ", ".join(p.name for p in stale))
        for p in stale:
            p.unlink()
    return out


def run(database_path, out, weights="inliers", robust="gm", reader="auto"):
    """Reads, averages and writes (module docstring); returns the summary dict."""
    database = read_database(database_path, reader)
    try:
        rotations, summary = average(database, weights, robust)
    except DatabaseError as e:
        raise DatabaseError(f"{database_path}: {e}") from None
    finally:
        database.close()
    write_model(out, database, rotations)
    summary = dict(database=str(database_path), **summary)
    (pathlib.Path(out) / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def main(argv):
    del argv
    cfg = flags.FLAGS
    logging.basicConfig(level=logging.INFO)
    try:
        s = run(cfg.database, cfg.out, cfg.weights, cfg.robust, cfg.reader)
    except DatabaseError as e:
        print(f"colmap: error: {e}", file=sys.stderr)
        sys.exit(1)
    print(f"wrote {s['num_registered']} of {s['num_images']} images to {cfg.out} from "
          f"{s['num_pairs_used']} pairs (sources {s['sources']}, skipped {s['skipped']}, "
          f"left out {len(s['left_out'])})")


def _define_flags():
    """CLI flags, defined only when run as a script (other CLIs share names)."""
    flags.DEFINE_string("database", None, "COLMAP database (.db).", required=True)
    flags.DEFINE_string("out", None, "Output model directory.", required=True)
    flags.DEFINE_enum("weights", "inliers", ["inliers", "uniform"],
                      "Edge weights: inlier count / largest, or all 1.")
    flags.DEFINE_enum("robust", "gm", list(ROBUST_CHOICES), "Robust loss of sparse_cara.")
    flags.DEFINE_enum("reader", "auto", ["auto", "pycolmap", "sqlite"],
                      "Database reader (auto: pycolmap when importable).")


if __name__ == "__main__":
    _define_flags()
    app.run(main)
