"""The frame record shared by every dataset reader, and file checks.

A reader turns one scan (ScanNet scene, 7-Scenes sequence, DTU scan) into a
`Scan`: its usable `Frame`s plus what was skipped and why. Frames whose files
are missing, truncated or whose pose is invalid are never silently dropped:
each skip is logged with the file name and counted in `Scan.skipped`.
"""

import collections
import dataclasses
import logging
import os

import jax
import jax.numpy as jnp
import numpy as np

from earnet_jax.geometry import project_to_so3

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Frame:
    """One posed image.

    pose: `[4, 4]` camera-to-world `T_wc` (rotation block projected onto SO(3)).
    intrinsics: `[3, 3]` K of the depth map when there is one (overlap is
        computed on depth), otherwise of the image.
    depth_path: None for datasets without depth (DTU); overlap then uses a
        fronto-parallel plane at `nominal_depth` (see `overlap.py`).
    """

    frame_id: int
    image_path: str
    depth_path: str | None
    pose: np.ndarray
    intrinsics: np.ndarray
    nominal_depth: float | None = None

    @property
    def rotation(self):
        """Absolute rotation, world-to-camera: `R = R_wc^T`. `[3, 3]`."""
        return self.pose[:3, :3].T


@dataclasses.dataclass
class Scan:
    """A scan's usable frames (sorted by frame id) and its skip record.

    depth_scale: depth PNG units per metre (1000 for millimetres).
    depth_invalid: raw depth values that mean "no measurement" besides 0.
    skipped: reason -> list of offending file names.
    """

    scan_id: str
    frames: list[Frame]
    depth_scale: float = 1000.0
    depth_invalid: tuple[int, ...] = ()
    skipped: dict[str, list[str]] = dataclasses.field(
        default_factory=lambda: collections.defaultdict(list))

    def skip(self, reason, path):
        """Records (and logs) one skipped frame."""
        self.skipped[reason].append(str(path))
        log.warning("%s: skipping frame (%s): %s", self.scan_id, reason, path)

    def skip_counts(self):
        return {k: len(v) for k, v in self.skipped.items()}


def image_problem(path):
    """Cheap integrity check of an image file without decoding it.

    Returns None when the file looks complete, else a reason: 'missing',
    'empty', or 'truncated' (JPEG without its end-of-image marker FFD9, PNG
    without its IEND chunk) -- truncated JPEGs decode "successfully" in
    OpenCV with grey bottom rows, so decoding alone does not catch them.
    """
    try:
        size = os.path.getsize(path)
    except OSError:
        return "missing"
    if size == 0:
        return "empty"
    with open(path, "rb") as f:
        head = f.read(8)
        f.seek(max(0, size - 64))
        tail = f.read()
    if head[:2] == b"\xff\xd8":
        return None if b"\xff\xd9" in tail else "truncated"
    if head == b"\x89PNG\r\n\x1a\n":
        return None if b"IEND" in tail else "truncated"
    return None


def project_rotations(poses):
    """Projects the rotation blocks of `[F, 4, 4]` poses onto SO(3) (float64)."""
    poses = np.array(poses, np.float64)
    if len(poses):
        with jax.enable_x64(True):
            poses[:, :3, :3] = np.asarray(project_to_so3(jnp.asarray(poses[:, :3, :3])))
    return poses


def valid_pose(pose):
    """False for ScanNet's lost-tracking poses (rows of -inf) or NaNs."""
    return bool(np.all(np.isfinite(pose)))


def load_matrix(path, shape):
    """`np.loadtxt` with the file name in the error on failure."""
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read matrix file {path}: {e}") from e
    if m.size != np.prod(shape):
        raise ValueError(f"{path}: expected {shape} values, got {m.shape}")
    return m.reshape(shape)


def collect_frames(scan, candidates, intrinsics, frame_range=None):
    """Fills `scan.frames` from `(frame_id, pose_file, image_path, depth_path)` candidates.

    Frames outside `frame_range` (`(a, b)`: ids a <= k < b) are left out;
    frames with an unreadable or invalid pose, or a missing/truncated image
    or depth file, are skipped and counted. Rotations are projected onto SO(3).
    """
    ids, poses, images, depths = [], [], [], []
    for k, pose_file, image, depth in candidates:
        if frame_range is not None and not frame_range[0] <= k < frame_range[1]:
            continue
        try:
            pose = load_matrix(pose_file, (4, 4))
        except ValueError:
            scan.skip("unreadable_pose", pose_file)
            continue
        if not valid_pose(pose):
            scan.skip("invalid_pose", pose_file)
            continue
        problem = next(((p, f) for f in (image, depth) if (p := image_problem(f))), None)
        if problem:
            scan.skip(f"{problem[0]}_file", problem[1])
            continue
        ids.append(k)
        poses.append(pose)
        images.append(str(image))
        depths.append(str(depth))
    poses = project_rotations(poses)
    scan.frames = [Frame(k, im, d, p, intrinsics)
                   for k, im, d, p in zip(ids, images, depths, poses, strict=True)]
    return scan
