"""Synthetic indoor scenes: the built-in default dataset.

Each scan is a room (axis-aligned box, z up, spanning `[0, size]`) with
textured walls/floor/ceiling and axis-aligned furniture boxes standing on the
floor along the walls. Frames are rendered by exact ray casting (vectorised
ray-plane / ray-box slab tests), so depth is exact up to float32 rounding.
Cameras follow smooth handheld-like trajectories: a slow positional walk in
the free centre of the room while the view sweeps yaw and pitch at different
frequencies (a Lissajous pattern), so that 7-image sets with pairwise
overlap in [0.4, 0.8] exist.

Textures are procedural (default) or, with `textures="photos"`, crops of real
photographs (`textures.py`: scikit-image's bundled photos and optionally
frames of real training ranges). Photo textures come from their own random
stream, so a seed renders the same geometry, poses, depth and sensor noise in
both modes; only the colours differ.

Output is the ScanNet SensReader layout (see `scannet.py`), so the same
reader, sampler and pipeline run on it:

    OUT/scans/sceneXXXX_00/{color/<k>.jpg, depth/<k>.png, pose/<k>.txt,
                            intrinsic/intrinsic_{color,depth}.txt, scene.json}
    OUT/scannetv2_train.txt, OUT/scannetv2_test.txt  (last ~20% of scans: test)

    python -m earnet_jax.data.synthetic --out DIR --scans 20 --frames 100 --size 160x120 \
        [--textures photos [--texture_frames ROOT:FIRST:LAST ...]]
"""

import dataclasses
import json
import multiprocessing
import os
import pathlib
import time

import cv2
import numpy as np
from absl import app, flags

from earnet_jax.data import textures as photo_textures

TEXTURE_MODES = ("procedural", "photos")
TEXTURE_SIZE = 256
TEXEL_METRES = 0.01  # one texel per centimetre: a texture repeats every 2.56 m
# Furniture stands in a band of this width along the walls; the camera stays
# out of it, so it never enters a box.
WALL_BAND = 1.2


@dataclasses.dataclass
class Room:
    """Scene geometry and appearance.

    size: `[3]` room extent in metres (room = `[0, size]`, z up).
    boxes: `[B, 2, 3]` min / max corners of furniture boxes.
    textures: `[T, S, S, 3]` uint8 RGB; face_texture: `[6 + 6 B]` texture
        index per face (face `2 * axis + side`, room first, then box b at
        `6 + 6 b + 2 * axis + side`; side 0 = min plane, 1 = max plane).
    light: `[3]` point-light position.
    """

    size: np.ndarray
    boxes: np.ndarray
    textures: np.ndarray
    face_texture: np.ndarray
    light: np.ndarray


# ---------------------------------------------------------------- textures


def _noise(rng, size, octaves=5):
    """Multi-scale value noise in [0, 1], 1/f-like spectrum. `[S, S]`."""
    out = np.zeros((size, size), np.float32)
    total = 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        amp = 0.6 ** o
        grid = rng.random((cells, cells)).astype(np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
    out /= total
    return np.clip((out - out.mean()) / (out.std() + 1e-6) * 0.18 + 0.5, 0, 1)


def _random_colour(rng, sat=(0.1, 0.6), val=(0.35, 0.95)):
    hsv = np.uint8([[[rng.integers(0, 180), rng.uniform(*sat) * 255, rng.uniform(*val) * 255]]])
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32)


def make_texture(rng, size=TEXTURE_SIZE):
    """One procedural texture `[S, S, 3]` uint8: a base pattern (noise,
    stripes, tiles, wood grain or checker) modulated by multi-scale noise, with
    random rectangles / discs on top (posters, stains, shapes) for edges."""
    base = _random_colour(rng)
    second = _random_colour(rng)
    n = _noise(rng, size)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    kind = rng.integers(5)
    if kind == 0:
        mix = n
    elif kind == 1:
        period = rng.choice([16, 32, 64])
        mix = (((xx // (period / 2)) % 2) * 0.7 + 0.3 * n)
    elif kind == 2:
        period = rng.choice([32, 64, 128])
        lines = ((xx % period) < 3) | ((yy % period) < 3)
        mix = np.where(lines, 1.0, 0.3 * n)
    elif kind == 3:
        mix = 0.5 + 0.5 * np.sin(xx / rng.uniform(3, 9) + 8 * n)
    else:
        period = rng.choice([32, 64])
        mix = (((xx // period) + (yy // period)) % 2) * 0.8 + 0.2 * n
    img = base[None, None] * (1 - mix[..., None]) + second[None, None] * mix[..., None]
    img *= (0.75 + 0.5 * _noise(rng, size))[..., None]
    for _ in range(rng.integers(2, 7)):
        c = tuple(float(x) for x in _random_colour(rng, (0.2, 0.9), (0.1, 1.0)))
        x0, y0 = (int(v) for v in rng.integers(0, size, 2))
        if rng.random() < 0.5:
            w, h = (int(v) for v in rng.integers(10, size // 3, 2))
            cv2.rectangle(img, (x0, y0), (x0 + w, y0 + h), c, -1)
        else:
            cv2.circle(img, (x0, y0), int(rng.integers(5, size // 6)), c, -1)
    return np.clip(img, 0, 255).astype(np.uint8)


# ------------------------------------------------------------------ scene


def make_room(rng):
    """Random room with 3-7 furniture boxes along the walls."""
    size = np.array([rng.uniform(4.0, 7.0), rng.uniform(4.0, 6.5), rng.uniform(2.5, 3.1)])
    boxes = []
    for _ in range(rng.integers(3, 8)):
        ext = np.array([rng.uniform(0.3, 1.6), rng.uniform(0.3, 1.6), rng.uniform(0.3, 2.0)])
        wall = rng.integers(4)  # which wall the box stands against
        axis, side = wall // 2, wall % 2
        ext[axis] = min(ext[axis], WALL_BAND - 0.1)
        lo = np.zeros(3)
        other = 1 - axis
        lo[other] = rng.uniform(0, size[other] - ext[other])
        gap = rng.uniform(0, 0.15)
        lo[axis] = gap if side == 0 else size[axis] - ext[axis] - gap
        boxes.append([lo, lo + ext])
    boxes = np.array(boxes)
    num_textures = 6 + len(boxes)
    textures = np.stack([make_texture(rng) for _ in range(num_textures)])
    face_texture = np.concatenate([np.arange(6), np.repeat(6 + np.arange(len(boxes)), 6)])
    light = np.array([size[0] / 2, size[1] / 2, size[2] - 0.05])
    return Room(size, boxes, textures, face_texture, light)


def _look_rotation(yaw, pitch, roll):
    """Camera-to-world rotations `[F, 3, 3]` (OpenCV camera: x right, y down,
    z forward) looking along yaw/pitch in the z-up world, rolled about z."""
    fwd = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], -1)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right, axis=-1, keepdims=True)
    down = np.cross(fwd, right)
    r = np.stack([right, down, fwd], -1)
    c, s = np.cos(roll), np.sin(roll)
    z = np.zeros_like(roll)
    rz = np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                   np.stack([z, z, z + 1], -1)], -2)
    return r @ rz


def _smooth_signal(rng, t, amplitude, freqs):
    """Sum of random-phase sinusoids over t in [0, 1]: a smooth random walk."""
    out = np.zeros_like(t)
    for f in freqs:
        amp, phase = amplitude * rng.uniform(0.5, 1.0), rng.uniform(0, 2 * np.pi)
        out += amp * np.sin(2 * np.pi * f * t + phase)
    return out


def make_trajectory(rng, room, num_frames):
    """Smooth handheld-like camera-to-world poses `[F, 4, 4]`."""
    t = np.linspace(0, 1, num_frames)
    scale = num_frames / 100  # same angular speed per frame for any length
    lo = np.array([WALL_BAND + 0.1, WALL_BAND + 0.1, 1.1])
    hi = np.array([room.size[0] - WALL_BAND - 0.1, room.size[1] - WALL_BAND - 0.1, 1.7])
    centre = rng.uniform(lo, hi)
    pos = np.stack([centre[a] + _smooth_signal(rng, t, 0.35, rng.uniform(0.3, 1.2, 2) * scale)
                    for a in range(3)], -1)
    pos = np.clip(pos, lo, hi)
    yaw = (rng.uniform(-np.pi, np.pi) + np.radians(rng.uniform(-60, 60)) * t * scale
           + _smooth_signal(rng, t, np.radians(22), rng.uniform(1.5, 3.0, 2) * scale))
    pitch = np.radians(-12) + _smooth_signal(rng, t, np.radians(9),
                                             rng.uniform(3.0, 5.0, 2) * scale)
    roll = _smooth_signal(rng, t, np.radians(3), rng.uniform(1.0, 4.0, 2) * scale)
    poses = np.tile(np.eye(4), (num_frames, 1, 1))
    poses[:, :3, :3] = _look_rotation(yaw, pitch, roll)
    poses[:, :3, 3] = pos
    return poses


def default_intrinsics(width, height):
    """Pinhole K with a 58 degree horizontal field of view (ScanNet-like)."""
    f = 0.9 * width
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])


# -------------------------------------------------------------- rendering


def _safe_inv(d):
    return 1.0 / np.where(np.abs(d) < 1e-12, np.where(d < 0, -1e-12, 1e-12), d)


def cast_rays(room, origin, dirs):
    """Nearest hit of rays with the room (from inside) and the boxes.

    origin: `[3]`; dirs: `[P, 3]` (any length). Returns t `[P]` (hit point =
    origin + t * dirs) and face `[P]` int (see `Room`).
    """
    inv = _safe_inv(dirs)
    # Room from inside: the exit plane on each axis, nearest over axes.
    bound = np.where(dirs > 0, room.size, 0.0)
    t_axes = (bound - origin) * inv
    axis = np.argmin(t_axes, -1)
    t = np.take_along_axis(t_axes, axis[:, None], -1)[:, 0]
    face = 2 * axis + (np.take_along_axis(dirs, axis[:, None], -1)[:, 0] > 0)
    for b, (mn, mx) in enumerate(room.boxes):
        t1 = (mn - origin) * inv
        t2 = (mx - origin) * inv
        tmin = np.minimum(t1, t2)
        near_axis = np.argmax(tmin, -1)
        t_near = np.take_along_axis(tmin, near_axis[:, None], -1)[:, 0]
        t_far = np.min(np.maximum(t1, t2), -1)
        hit = (t_near <= t_far) & (t_near > 1e-6) & (t_near < t)
        entering_max = np.take_along_axis(dirs, near_axis[:, None], -1)[:, 0] < 0
        t = np.where(hit, t_near, t)
        face = np.where(hit, 6 + 6 * b + 2 * near_axis + entering_max, face)
    return t, face


def _bilinear(texture, x, y):
    """Wrapping bilinear lookup `[S, S, 3]` at float texel coords `[P]` -> `[P, 3]`."""
    s = texture.shape[0]
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64) % s, y0.astype(np.int64) % s
    x1, y1 = (x0 + 1) % s, (y0 + 1) % s
    tex = texture.astype(np.float32)
    return ((tex[y0, x0] * (1 - fx) + tex[y0, x1] * fx) * (1 - fy)
            + (tex[y1, x0] * (1 - fx) + tex[y1, x1] * fx) * fy)


def face_normals(face):
    """Outward-facing (towards the viewer) unit normals of faces `[P]` -> `[P, 3]`."""
    is_room = face < 6
    local = np.where(is_room, face, (face - 6) % 6)
    axis, side = local // 2, local % 2
    # Room faces face inwards (min plane: +axis), box faces outwards (max plane: +axis).
    sign = np.where(is_room, 1 - 2 * side, 2 * side - 1)
    n = np.zeros((len(face), 3))
    n[np.arange(len(face)), axis] = sign
    return n


def render(room, pose, k, width, height, rng=None):
    """Ray-casts one view.

    pose: `[4, 4]` camera-to-world; k: `[3, 3]`. Pixel (x, y) is the ray
    through `K^-1 [x, y, 1]`. Returns colour `[H, W, 3]` uint8, z-depth
    `[H, W]` float32 metres and face id `[H, W]` int.
    """
    yy, xx = np.mgrid[0:height, 0:width]
    pix = np.stack([xx.ravel(), yy.ravel(), np.ones(xx.size)], -1)
    rays_cam = pix @ np.linalg.inv(k).T  # z = 1: t along these rays is z-depth
    dirs = rays_cam @ pose[:3, :3].T
    origin = pose[:3, 3]
    t, face = cast_rays(room, origin, dirs)
    points = origin + t[:, None] * dirs
    normals = face_normals(face)
    colour = np.zeros((len(t), 3), np.float32)
    axis = np.where(face < 6, face, (face - 6) % 6) // 2
    for f in np.unique(face):
        sel = face == f
        a = axis[sel][0]
        u_axis, v_axis = [x for x in range(3) if x != a]
        colour[sel] = _bilinear(room.textures[room.face_texture[f]],
                                points[sel, u_axis] / TEXEL_METRES,
                                points[sel, v_axis] / TEXEL_METRES)
    to_light = room.light - points
    dist = np.linalg.norm(to_light, axis=-1)
    lambert = np.clip(np.sum(normals * to_light, -1) / dist, 0, 1)
    shade = 0.35 + 0.75 * lambert / (1 + 0.08 * dist**2)
    colour *= shade[:, None]
    if rng is not None:  # sensor noise
        colour += rng.normal(0, 2.0, colour.shape)
    colour = np.clip(colour, 0, 255).astype(np.uint8).reshape(height, width, 3)
    return colour, t.astype(np.float32).reshape(height, width), face.reshape(height, width)


# ---------------------------------------------------------------- writing


def _write_matrix(path, m):
    np.savetxt(path, m, fmt="%.9f")


def with_photo_textures(room, bank, seed):
    """`room` with its textures replaced by photo crops from `bank` (a
    `textures.PhotoBank`), drawn from the stream spawned off `seed`. Returns the
    room and each texture's provenance (`textures.photo_texture`)."""
    rng = np.random.default_rng(np.random.SeedSequence(seed).spawn(1)[0])
    drawn = [photo_textures.photo_texture(rng, bank, TEXTURE_SIZE)
             for _ in range(len(room.textures))]
    return (dataclasses.replace(room, textures=np.stack([t for t, _ in drawn])),
            [source for _, source in drawn])


def generate_scan(scan_dir, *, num_frames, size, seed, bank=None, depth_size=None):
    """Renders one scan into `scan_dir` (ScanNet layout). Returns the `Room`.

    seed: int or list of ints (a `np.random.default_rng` seed, kept in scene.json).
    bank: a `textures.PhotoBank` for photo textures, None for procedural ones.
    depth_size: `(W, H)` of the depth maps when they differ from the colour images'
        `size` (ScanNet: 640x480 depth beside 1296x968 colour), upsampled from the
        rendered depth: a small colour size with a full-size depth is the cheap mode for
        scale tests of the data preparation (the depth is as coarse as the colour).
    """
    rng = np.random.default_rng(seed)
    width, height = size
    # Procedural textures are drawn (inside make_room) in photo mode too: the
    # trajectory and the sensor noise come after them from the same stream.
    room = make_room(rng)
    poses = make_trajectory(rng, room, num_frames)
    scene = {"size": room.size.tolist(), "boxes": room.boxes.tolist(), "seed": seed,
             "textures": "procedural" if bank is None else "photos"}
    if bank is not None:
        room, scene["texture_sources"] = with_photo_textures(room, bank, seed)
    k = default_intrinsics(width, height)
    depth_size = tuple(depth_size or size)
    k_depth = default_intrinsics(*depth_size)
    scan_dir = pathlib.Path(scan_dir)
    for sub in ("color", "depth", "pose", "intrinsic"):
        (scan_dir / sub).mkdir(parents=True, exist_ok=True)
    for name, kk in (("color", k), ("depth", k_depth)):
        k4 = np.eye(4)
        k4[:3, :3] = kk
        _write_matrix(scan_dir / "intrinsic" / f"intrinsic_{name}.txt", k4)
    for n, pose in enumerate(poses):
        colour, depth, _ = render(room, pose, k, width, height, rng)
        if depth_size != (width, height):
            # Nearest upsampling: each depth pixel inside a rendered pixel takes its depth,
            # consistent with k_depth (`intrinsics.resized_intrinsics`), if blocky.
            depth = cv2.resize(depth, depth_size, interpolation=cv2.INTER_NEAREST)
        cv2.imwrite(str(scan_dir / "color" / f"{n}.jpg"), colour[..., ::-1],
                    [cv2.IMWRITE_JPEG_QUALITY, 92])
        depth_mm = np.clip(np.rint(depth * 1000), 0, 65535).astype(np.uint16)
        cv2.imwrite(str(scan_dir / "depth" / f"{n}.png"), depth_mm)
        _write_matrix(scan_dir / "pose" / f"{n}.txt", pose)
    (scan_dir / "scene.json").write_text(json.dumps(scene))
    return room


def _generate_one(args):
    scan_dir, num_frames, size, seed, bank, depth_size = args
    generate_scan(scan_dir, num_frames=num_frames, size=size, seed=seed, bank=bank,
                  depth_size=depth_size)
    return scan_dir


def scan_name(k):
    return f"scene{k:04d}_00"


def generate_dataset(out_dir, *, num_scans, num_frames=100, size=(160, 120), seed=0,
                     num_workers=None, textures="procedural", texture_frames=(),
                     depth_size=None):
    """Writes `num_scans` synthetic scans plus split files. Returns `out_dir`.

    Deterministic from `seed` (scan k uses seed sequence `[seed, k]`).
    The last `max(1, num_scans // 5)` scans form the test split (all scans
    are train when num_scans == 1). num_workers: processes (default: CPUs).
    textures: one of TEXTURE_MODES. texture_frames: `((root, (first, last)),
    ...)` 7-Scenes-layout frame ranges whose colour images join the bundled
    photos in "photos" mode. They are used as given: the caller passes training
    frames only (`sources._render_synthetic` checks a config's ranges).
    depth_size: `(W, H)` of the depth maps, None: `size` (`generate_scan`).
    """
    if textures not in TEXTURE_MODES:
        raise ValueError(f"textures must be one of {TEXTURE_MODES}, got {textures!r}")
    texture_frames = photo_textures.parse_frame_ranges(texture_frames)
    if texture_frames and textures != "photos":
        raise ValueError(f"texture_frames are photo textures: set textures='photos' "
                         f"(got {textures!r})")
    bank = photo_textures.photo_bank(texture_frames) if textures == "photos" else None
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    names = [scan_name(k) for k in range(num_scans)]
    num_test = max(1, num_scans // 5) if num_scans > 1 else 0
    jobs = [(str(out_dir / "scans" / n), num_frames, tuple(size),
             [seed, k], bank, depth_size) for k, n in enumerate(names)]
    workers = min(num_workers or os.cpu_count() or 1, num_scans)
    if workers > 1:
        # spawn: the parent may have imported (multithreaded) JAX.
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            list(pool.imap_unordered(_generate_one, jobs))
    else:
        for job in jobs:
            _generate_one(job)
    (out_dir / "scannetv2_train.txt").write_text(
        "".join(f"{n}\n" for n in names[:num_scans - num_test]))
    (out_dir / "scannetv2_test.txt").write_text(
        "".join(f"{n}\n" for n in names[num_scans - num_test:]))
    return out_dir


def parse_size(text):
    """`"WxH"` -> `(W, H)` (the generator's --size and --depth_size)."""
    width, height = (int(v) for v in text.lower().split("x"))
    return width, height


def main(argv):
    del argv
    cfg = flags.FLAGS
    width, height = parse_size(cfg.size)
    start = time.perf_counter()
    texture_frames = []
    for entry in cfg.texture_frames:
        try:
            root, first, last = entry.rsplit(":", 2)
            texture_frames.append((root, (int(first), int(last))))
        except ValueError:
            raise app.UsageError(f"--texture_frames: ROOT:FIRST:LAST, got {entry!r}") from None
    out = generate_dataset(cfg.out, num_scans=cfg.scans, num_frames=cfg.frames,
                           size=(width, height), seed=cfg.seed, num_workers=cfg.workers or None,
                           textures=cfg.textures, texture_frames=texture_frames,
                           depth_size=parse_size(cfg.depth_size) if cfg.depth_size else None)
    print(f"wrote {cfg.scans} scans x {cfg.frames} frames ({width}x{height}) to {out} "
          f"in {time.perf_counter() - start:.1f} s")


def _define_flags():
    """CLI flags, defined only when run as a script (other CLIs share names)."""
    flags.DEFINE_string("out", None, "Output directory.", required=True)
    flags.DEFINE_integer("scans", 20, "Number of scans.")
    flags.DEFINE_integer("frames", 100, "Frames per scan.")
    flags.DEFINE_string("size", "160x120", "Image size WxH.")
    flags.DEFINE_string("depth_size", "", "Depth map size WxH (default: --size); a small "
                        "--size with 640x480 depth is the cheap mode for scale tests.")
    flags.DEFINE_integer("seed", 0, "Random seed.")
    flags.DEFINE_integer("workers", 0, "Processes (0 = number of CPUs).")
    flags.DEFINE_enum("textures", "procedural", TEXTURE_MODES, "Texture source.")
    flags.DEFINE_multi_string("texture_frames", [], "ROOT:FIRST:LAST: 7-Scenes-layout "
                              "training frames (ids FIRST <= k < LAST) as photo textures.")


if __name__ == "__main__":
    _define_flags()
    app.run(main)
