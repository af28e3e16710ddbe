"""DTU in the two layouts it comes in: MVSNet's preprocessing and IDR / NeuS.

MVSNet layout (`read_split` picks it when `ROOT/Cameras` holds cam files):

    ROOT/Cameras[/train]/XXXXXXXX_cam.txt   view v (0-based): world-to-camera extrinsic,
                                            intrinsic, "depth_min depth_interval"
    ROOT/Rectified/scanN[_train]/rect_{v+1:03d}_{light}_r5000.png

A cam.txt reads:

    extrinsic
    r11 r12 r13 t1  ...  (4 rows)
    <blank>
    intrinsic
    fx 0 cx  ...  (3 rows)
    <blank>
    depth_min depth_interval

The cameras are shared by all scans (same robot-arm positions).

IDR / NeuS layout (`ROOT/scan*/cameras*.npz`):

    ROOT/scanN/cameras_sphere.npz or cameras.npz   world_mat_v, scale_mat_v (4 x 4)
    ROOT/scanN/image/000000.png ...                view v = the number in the name
    ROOT/scanN/mask/...                            (not read)

`world_mat_v` is the projection `K [R | t]` (up to scale) and `scale_mat_v`
maps the unit sphere around the object into the world; as in IDR's
`load_K_Rt_from_P`, `P = world_mat @ scale_mat` is decomposed into K and the
pose in the normalised frame (a uniform scale and a shift: rotations and K
are those of `world_mat`).

Neither layout has depth, so `Frame.depth_path` is None: sets are sampled by
viewing angle (`make_sets`), and the informative overlap of the index uses a
fronto-parallel plane through the middle of the object (MVSNet:
`depth_min + depth_interval * 192 / 2`, its 192 depth planes, millimetres;
IDR: the depth of the normalised frame's origin, the sphere centre).
"""

import logging
import pathlib

import cv2
import numpy as np

from earnet_jax.data.frames import Frame, Scan, image_problem, project_rotations

log = logging.getLogger(__name__)

DEPTH_PLANES = 192
IDR_CAMERA_FILES = ("cameras_sphere.npz", "cameras.npz")  # first present wins
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def read_cam(path):
    """Parses a cam.txt: `(extrinsic [4, 4] world-to-camera, K [3, 3], (dmin, dint))`."""
    try:
        words = pathlib.Path(path).read_text().split()
        e = words.index("extrinsic")
        i = words.index("intrinsic")
        extrinsic = np.array(words[e + 1:e + 17], np.float64).reshape(4, 4)
        k = np.array(words[i + 1:i + 10], np.float64).reshape(3, 3)
        depth = tuple(float(w) for w in words[i + 10:i + 12])
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot parse DTU camera file {path}: {err}") from err
    if len(depth) < 2:
        raise ValueError(f"{path}: missing depth_min / depth_interval line")
    return extrinsic, k, depth


def decompose_projection(p):
    """`K [R | t]` (up to a non-zero scale) -> `(K [3, 3] with K[2, 2] = 1, R [3, 3]
    world-to-camera, camera centre [3])`, or None when p is not finite or singular.

    The sign of p is chosen so that `det(K R) > 0`, and the RQ factors so that
    K has a positive diagonal; R is then a rotation.
    """
    p = np.asarray(p, np.float64)[:3, :4]
    if not np.all(np.isfinite(p)):
        return None
    det = np.linalg.det(p[:, :3])
    if not abs(det) > 1e-12 * np.abs(p[:, :3]).max() ** 3:
        return None
    k, r, c = cv2.decomposeProjectionMatrix(np.sign(det) * p)[:3]
    flip = np.diag(np.sign(np.diag(k)))
    k, r = k @ flip, flip @ r
    if np.linalg.det(r) <= 0 or k[2, 2] <= 0:
        return None
    return k / k[2, 2], r, c[:3, 0] / c[3, 0]


def _camera_dir(root):
    """MVSNet camera folder of ROOT, or None."""
    for d in (root / "Cameras", root / "Cameras" / "train"):
        if any(d.glob("*_cam.txt")):
            return d
    return None


def _idr_camera_file(scan_dir):
    return next((scan_dir / n for n in IDR_CAMERA_FILES if (scan_dir / n).is_file()), None)


def read_scan(scan_dir, cameras, light=3):
    """MVSNet scan folder: view v pairs cameras[v] with rect_{v+1:03d}_{light}_r5000.png."""
    scan_dir = pathlib.Path(scan_dir)
    scan = Scan(scan_id=scan_dir.name.removesuffix("_train"), frames=[])
    views = []
    for v, (extrinsic, k, (dmin, dint)) in sorted(cameras.items()):
        image = scan_dir / f"rect_{v + 1:03d}_{light}_r5000.png"
        problem = image_problem(image)
        if problem:
            scan.skip(f"{problem}_file", image)
            continue
        views.append((v, str(image), np.linalg.inv(extrinsic), k, dmin + dint * DEPTH_PLANES / 2))
    return _fill(scan, views)


def read_idr_scan(scan_dir, frame_range=None):
    """IDR / NeuS scan folder (`cameras*.npz` + `image/`): a `Scan` whose frame ids are
    the view numbers (`scale_mat_v` absent: identity). Images without a camera, cameras
    without an image, unreadable images and projections that do not decompose are
    skipped and counted."""
    scan_dir = pathlib.Path(scan_dir)
    scan = Scan(scan_id=scan_dir.name, frames=[])
    camera_file = _idr_camera_file(scan_dir)
    if camera_file is None:
        raise FileNotFoundError(f"{scan_dir}: none of {', '.join(IDR_CAMERA_FILES)}")
    try:
        with np.load(camera_file, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot read DTU camera file {camera_file}: {err}") from err
    world = {int(k.removeprefix("world_mat_")): v for k, v in arrays.items()
             if k.startswith("world_mat_") and k.removeprefix("world_mat_").isdigit()}
    images = {}
    for path in sorted((scan_dir / "image").glob("*")):
        if path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        if not path.stem.isdigit():
            scan.skip("unnumbered_image", path)
            continue
        images[int(path.stem)] = path
    views = []
    for v in sorted(set(world) | set(images)):
        if frame_range is not None and not frame_range[0] <= v < frame_range[1]:
            continue
        if v not in world:
            scan.skip("missing_camera", images[v])
            continue
        if v not in images:
            scan.skip("missing_file", scan_dir / "image" / f"{v:06d}.png")
            continue
        problem = image_problem(images[v])
        if problem:
            scan.skip(f"{problem}_file", images[v])
            continue
        projection = np.asarray(world[v], np.float64)
        scale = arrays.get(f"scale_mat_{v}", np.eye(4))
        decomposed = (decompose_projection(projection @ scale)
                      if projection.shape in ((3, 4), (4, 4)) and np.shape(scale) == (4, 4)
                      else None)
        if decomposed is None:
            scan.skip("invalid_pose", f"{camera_file}:world_mat_{v}")
            continue
        k, r, centre = decomposed
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = r.T, centre
        views.append((v, str(images[v]), pose, k, float(-(r @ centre)[2])))
    return _fill(scan, views)


def _fill(scan, views):
    """Sets `scan.frames` from `(view, image, pose [4, 4] camera-to-world, K, nominal depth)`."""
    if views:
        ids, images, poses, ks, depths = zip(*views, strict=True)
        poses = project_rotations(poses)
        scan.frames = [Frame(v, im, None, p, k, d)
                       for v, im, p, k, d in zip(ids, images, poses, ks, depths, strict=True)]
    return scan


def _listed(root, split, dirs):
    """The scan folders a `ROOT/<split>.txt` lists (all of them without that file)."""
    listed = root / f"{split}.txt"
    if not listed.is_file():
        return dirs
    wanted = set(listed.read_text().split())
    return [d for d in dirs if d.name.removesuffix("_train") in wanted]


def read_split(root, split, frame_range=None):
    """Every scan of ROOT in either layout (DTU is test-only in the paper; `split`
    names a `<split>.txt` list of scan ids when ROOT has one). frame_range
    selects view numbers. Returns `(scans, missing)`; skipped images are counted
    per scan (`Scan.skipped`) and their total logged."""
    root = pathlib.Path(root)
    cam_dir = _camera_dir(root)
    idr_dirs = sorted(p for p in root.glob("scan*") if p.is_dir() and _idr_camera_file(p))
    if cam_dir is not None:
        cameras = {}
        for path in sorted(cam_dir.glob("*_cam.txt")):
            v = int(path.name.split("_")[0])
            if frame_range is None or frame_range[0] <= v < frame_range[1]:
                cameras[v] = read_cam(path)
        dirs = sorted(p for p in (root / "Rectified").glob("scan*") if p.is_dir())
        scans = [read_scan(d, cameras) for d in _listed(root, split, dirs)]
    elif idr_dirs:
        scans = [read_idr_scan(d, frame_range) for d in _listed(root, split, idr_dirs)]
    else:
        raise FileNotFoundError(
            f"no DTU dataset under {root}: expected the MVSNet layout (Cameras/*_cam.txt and "
            f"Rectified/scan*/) or the IDR / NeuS layout (scan*/{{{','.join(IDR_CAMERA_FILES)}}} "
            "and scan*/image/)")
    missing = {}
    for scan in scans:
        if not scan.frames:
            missing[scan.scan_id] = "no readable images"
            log.warning("DTU scan %s has no readable images", scan.scan_id)
    skipped = sum(sum(s.skip_counts().values()) for s in scans)
    if skipped:
        log.warning("DTU %s: %d images skipped in %d scans (per scan: Scan.skipped)",
                    root, skipped, sum(bool(s.skipped) for s in scans))
    return [s for s in scans if s.frames], missing
