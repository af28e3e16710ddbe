"""DTU in the MVSNet preprocessing layout.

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

The cameras are shared by all scans (same robot-arm positions). There is no
depth in this layout, so `Frame.depth_path` is None and overlap uses a plane
at the middle of the depth range (`depth_min + depth_interval * 192 / 2`,
MVSNet's 192 depth planes; DTU units are millimetres).
"""

import logging
import pathlib

import numpy as np

from earnet_jax.data.frames import Frame, Scan, image_problem, project_rotations

log = logging.getLogger(__name__)

DEPTH_PLANES = 192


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


def _camera_dir(root):
    for d in (root / "Cameras", root / "Cameras" / "train"):
        if any(d.glob("*_cam.txt")):
            return d
    raise FileNotFoundError(f"no *_cam.txt under {root / 'Cameras'}")


def read_scan(scan_dir, cameras, light=3):
    """One scan folder: view v pairs cameras[v] with rect_{v+1:03d}_{light}_r5000.png."""
    scan_dir = pathlib.Path(scan_dir)
    scan = Scan(scan_id=scan_dir.name.removesuffix("_train"), frames=[])
    ids, poses, images, ks, depths = [], [], [], [], []
    for v, (extrinsic, k, (dmin, dint)) in sorted(cameras.items()):
        image = scan_dir / f"rect_{v + 1:03d}_{light}_r5000.png"
        problem = image_problem(image)
        if problem:
            scan.skip(f"{problem}_file", image)
            continue
        ids.append(v)
        poses.append(np.linalg.inv(extrinsic))
        images.append(str(image))
        ks.append(k)
        depths.append(dmin + dint * DEPTH_PLANES / 2)
    poses = project_rotations(poses)
    scan.frames = [Frame(v, im, None, p, k, d)
                   for v, im, p, k, d in zip(ids, images, poses, ks, depths, strict=True)]
    return scan


def read_split(root, split, frame_range=None):
    """Every `Rectified/scan*` folder (DTU is test-only in the paper; `split`
    names a `<split>.txt` list of scan ids when ROOT has one). frame_range
    selects view numbers. Returns `(scans, missing)`."""
    root = pathlib.Path(root)
    cam_dir = _camera_dir(root)
    cameras = {}
    for path in sorted(cam_dir.glob("*_cam.txt")):
        v = int(path.name.split("_")[0])
        if frame_range is None or frame_range[0] <= v < frame_range[1]:
            cameras[v] = read_cam(path)
    dirs = sorted(p for p in (root / "Rectified").glob("scan*") if p.is_dir())
    listed = root / f"{split}.txt"
    if listed.is_file():
        names = set(listed.read_text().split())
        dirs = [d for d in dirs if d.name.removesuffix("_train") in names]
    scans, missing = [], {}
    for d in dirs:
        scan = read_scan(d, cameras)
        if scan.frames:
            scans.append(scan)
        else:
            missing[scan.scan_id] = "no readable images"
            log.warning("DTU scan %s has no readable images", d)
    return scans, missing
