"""7-Scenes (Shotton et al. 2013): one scan per sequence.

    ROOT[/<scene>]/seq-XX/frame-XXXXXX.{color.png|color.jpg, depth.png, pose.txt}
    ROOT[/<scene>]/{TrainSplit.txt, TestSplit.txt}   lines "sequence1", ... (optional)
    camera-intrinsics.txt                            3x3 K (optional; default below)

Depth is uint16 millimetres with 0 = hole and 65535 = invalid. The pose
files' rotation blocks are not exactly orthonormal: they are projected onto
SO(3) on reading. Scan ids are sequence paths relative to ROOT
(e.g. "chess/seq-01", or "seq-01" for a bare sequence folder).
"""

import logging
import pathlib
import re

import numpy as np

from earnet_jax.data.frames import Scan, collect_frames, load_matrix

log = logging.getLogger(__name__)

# The official 7-Scenes calibration (fx = fy = 585, principal point at the centre).
DEFAULT_INTRINSICS = np.array([[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])
INVALID_DEPTH = 65535


def _intrinsics(seq_dir, root):
    for d in (seq_dir, seq_dir.parent, pathlib.Path(root)):
        path = d / "camera-intrinsics.txt"
        if path.is_file():
            return load_matrix(path, (3, 3))
    return DEFAULT_INTRINSICS


def read_scan(seq_dir, root=None, frame_range=None):
    """Reads one sequence folder into a `Scan` (frame_range: ids a <= k < b)."""
    seq_dir = pathlib.Path(seq_dir)
    root = pathlib.Path(root) if root is not None else seq_dir.parent
    scan = Scan(scan_id=seq_dir.relative_to(root).as_posix(), frames=[],
                depth_invalid=(INVALID_DEPTH,))
    k = _intrinsics(seq_dir, root)
    pose_files = sorted(seq_dir.glob("frame-*.pose.txt"))
    if not pose_files:
        raise FileNotFoundError(f"no frame-*.pose.txt files in {seq_dir}")
    return collect_frames(scan, (_frame_files(seq_dir, f) for f in pose_files), k, frame_range)


def _frame_files(seq_dir, pose_file):
    """`(frame_id, pose, colour (.png, else .jpg), depth)` paths of one 7-Scenes frame."""
    stem = pose_file.name[: -len(".pose.txt")]
    image = next((p for p in (seq_dir / f"{stem}.color.png", seq_dir / f"{stem}.color.jpg")
                  if p.exists()), seq_dir / f"{stem}.color.png")
    return int(stem.split("-")[1]), pose_file, image, seq_dir / f"{stem}.depth.png"


def _split_sequences(scene_dir, split):
    """Sequence folder names listed in <scene>/{Train,Test}Split.txt, or None."""
    name = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}.get(split)
    path = scene_dir / name if name else None
    if path is None or not path.is_file():
        return None
    nums = [int(m.group(1)) for m in re.finditer(r"sequence(\d+)", path.read_text())]
    return {f"seq-{n:02d}" for n in nums}


def read_split(root, split, frame_range=None):
    """All sequences under ROOT (one or two levels deep) of a split.

    split: 'train' / 'test' use the scene's split files when present, 'all'
    (or a scene without split files) takes every sequence. Returns
    `(scans, missing)`; unreadable sequences are logged into `missing`.
    """
    root = pathlib.Path(root)
    seqs = sorted({p for p in list(root.glob("seq-*")) + list(root.glob("*/seq-*")) if p.is_dir()})
    if not seqs:
        raise FileNotFoundError(f"no seq-* folders under {root}")
    scans, missing = [], {}
    for seq in seqs:
        wanted = None if split == "all" else _split_sequences(seq.parent, split)
        if wanted is not None and seq.name not in wanted:
            continue
        try:
            scans.append(read_scan(seq, root, frame_range))
        except (FileNotFoundError, ValueError) as e:
            missing[seq.relative_to(root).as_posix()] = str(e)
            log.warning("skipping sequence %s: %s", seq, e)
    return scans, missing
