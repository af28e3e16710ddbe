"""ScanNet as exported by SensReader (also the layout of the synthetic scenes).

    ROOT/scannetv2_{train,val,test}.txt        one scan name a line
    ROOT/{scans,scans_test,.}/sceneXXXX_YY/
        color/<k>.jpg   depth/<k>.png (uint16 mm, 0 = none)   pose/<k>.txt (4x4 c2w)
        intrinsic/intrinsic_color.txt   intrinsic/intrinsic_depth.txt   (4x4 or 3x3)

Frame numbers k are unpadded, so they are sorted numerically. Lost tracking
writes poses full of -inf: such frames are skipped and counted, as are
frames with a missing/truncated colour or depth file.
"""

import logging
import pathlib

import numpy as np

from earnet_jax.data.frames import Scan, collect_frames

log = logging.getLogger(__name__)

SCAN_DIRS = ("scans", "scans_test", ".")


def _intrinsics(path):
    """SensReader writes 4x4 intrinsics; the top-left 3x3 is K."""
    if not path.is_file():
        raise FileNotFoundError(f"missing intrinsics file {path}")
    return np.loadtxt(path, dtype=np.float64)[:3, :3]


def split_scans(root, split):
    """Scan names of a split: `scannetv2_<split>.txt`; 'trainval' = train + val."""
    root = pathlib.Path(root)
    parts = ("train", "val") if split == "trainval" else (split,)
    names = []
    for part in parts:
        path = root / f"scannetv2_{part}.txt"
        if not path.is_file():
            raise FileNotFoundError(f"split file {path} not found")
        names += [s.strip() for s in path.read_text().split() if s.strip()]
    return names


def scan_dir(root, name):
    """Directory of scan `name` under any of `SCAN_DIRS`, or None."""
    for sub in SCAN_DIRS:
        d = pathlib.Path(root) / sub / name
        if d.is_dir():
            return d
    return None


def read_scan(path, frame_range=None):
    """Reads one exported scan directory into a `Scan`.

    frame_range: optional `(a, b)`: keep frame numbers a <= k < b.
    """
    path = pathlib.Path(path)
    scan = Scan(scan_id=path.name, frames=[])
    k_depth = _intrinsics(path / "intrinsic" / "intrinsic_depth.txt")
    pose_files = sorted((path / "pose").glob("*.txt"), key=lambda p: int(p.stem))
    if not pose_files:
        raise FileNotFoundError(f"no pose files in {path / 'pose'}")
    candidates = ((int(f.stem), f, path / "color" / f"{f.stem}.jpg",
                   path / "depth" / f"{f.stem}.png") for f in pose_files)
    return collect_frames(scan, candidates, k_depth, frame_range)


def read_split(root, split, frame_range=None):
    """All readable scans of a split. A listed scan that is absent or has no
    usable files is logged and returned in `missing` (name -> reason)."""
    scans, missing = [], {}
    for name in split_scans(root, split):
        d = scan_dir(root, name)
        if d is None:
            missing[name] = "scan directory not found"
            log.warning("scan %s listed in split %s not found under %s", name, split, root)
            continue
        try:
            scans.append(read_scan(d, frame_range))
        except (FileNotFoundError, ValueError) as e:
            missing[name] = str(e)
            log.warning("skipping scan %s: %s", name, e)
    return scans, missing
