"""Photo textures for the synthetic rooms: tileable crops of real photographs.

A texture is a random square crop of one photograph, resized to the
renderer's texture size and cross-faded at its borders so that it tiles
without a seam (the renderer wraps textures every `size` texels). Photos come
from a `PhotoBank` of groups: scikit-image's bundled sample photographs (they
ship with the package; nothing is downloaded), and the colour frames of
7-Scenes-layout datasets in given frame-id ranges. A texture picks a group
uniformly, then a photo of it, so that a few hundred frames do not crowd out
the bundled photos.

Frame ranges are the caller's promise that the frames are training data:
`check_training_frames` verifies it against a config's sources (see
`earnet_jax.data.sources._render_synthetic`).
"""

import dataclasses
import functools
import pathlib
import re

import cv2
import numpy as np

# Natural photographs of skimage.data that load offline (the package also
# bundles charts, micrographs and astronomy, whose statistics are not a room's).
SKIMAGE_PHOTOS = ("astronaut", "chelsea", "coffee", "rocket", "motorcycle", "brick", "grass",
                  "gravel", "camera")
SKIMAGE_PREFIX = "skimage:"
# Cross-fade band at the wrap-around seams, in texels of the output texture.
BLEND_TEXELS = 24
# Crop side as a fraction of the photo's shorter side: a wall shows between
# a detail and the whole photo over one texture period.
CROP_FRACTION = (0.35, 1.0)
_FRAME_NAME = re.compile(r"frame-(\d+)\.color\.(png|jpg)$")


@dataclasses.dataclass(frozen=True)
class PhotoBank:
    """Photos to crop textures from, in groups.

    groups: tuples of photo names, each `skimage:<name>` (one of
        SKIMAGE_PHOTOS) or an image file path.
    """

    groups: tuple[tuple[str, ...], ...]


def parse_frame_ranges(entries):
    """Validated `((root, (first, last)), ...)` from a config's `texture_frames`
    (frame ids first <= k < last, both explicit). Raises ValueError otherwise."""
    out = []
    for entry in entries:
        try:
            root, (first, last) = entry
        except (TypeError, ValueError):
            raise ValueError(f"texture_frames: entries are (root, (first, last)), "
                             f"got {entry!r}") from None
        if not isinstance(root, str) or not root:
            raise ValueError(f"texture_frames: root must be a non-empty path, got {root!r}")
        if not (isinstance(first, int) and isinstance(last, int) and 0 <= first < last):
            raise ValueError(f"texture_frames: ({root!r}, ...): frame range must be two "
                             f"integers 0 <= first < last, got {(first, last)!r}")
        out.append((root, (first, last)))
    return tuple(out)


def frame_images(root, frame_range):
    """Colour image paths (sorted) of the 7-Scenes-layout frames under root
    (`seq-*` one or two levels deep, `.png` preferred over `.jpg`, as
    `seven_scenes.py` reads them) with ids first <= k < last.

    Raises FileNotFoundError when root holds no sequence, ValueError when
    the range holds no frame.
    """
    root = pathlib.Path(root)
    seqs = sorted(p for p in [*root.glob("seq-*"), *root.glob("*/seq-*")] if p.is_dir())
    if not seqs:
        raise FileNotFoundError(f"texture frames: no seq-* folders under {root} "
                                "(7-Scenes layout expected)")
    images, ids = {}, []
    for seq in seqs:
        for path in sorted(seq.iterdir()):
            match = _FRAME_NAME.fullmatch(path.name)
            if not match:
                continue
            k = int(match.group(1))
            ids.append(k)
            key = (seq, k)
            if frame_range[0] <= k < frame_range[1] and (
                    key not in images or match.group(2) == "png"):
                images[key] = str(path)
    if not images:
        span = f"{min(ids)}..{max(ids)}" if ids else "none"
        raise ValueError(f"texture frames: no frame with id in [{frame_range[0]}, "
                         f"{frame_range[1]}) under {root} (frame ids there: {span})")
    return [images[key] for key in sorted(images)]


def photo_bank(frame_ranges=()):
    """The bundled photos plus one group per `(root, (first, last))` frame range."""
    groups = [tuple(SKIMAGE_PREFIX + name for name in SKIMAGE_PHOTOS)]
    groups += [tuple(frame_images(root, frame_range)) for root, frame_range in frame_ranges]
    return PhotoBank(tuple(groups))


def _contains(outer, inner):
    """Whether frame range `outer` (None: all frames) holds all of `inner`."""
    return outer is None or (outer[0] <= inner[0] and inner[1] <= outer[1])


def _meets(a, b):
    """Whether frame ranges a and b (None: all frames) share a frame id."""
    return a is None or b is None or (a[0] < b[1] and b[0] < a[1])


def check_training_frames(frame_ranges, train_sources, held_out_sources):
    """Raises ValueError unless every `(root, (first, last))` of frame_ranges lies
    inside the frame range of a 7-Scenes train source of the same root whose split
    is "all" (a "train"/"test" split would pick sequences the range does not see),
    and meets no held-out (test or validation) source of that root.

    train_sources, held_out_sources: source dicts with dataset, root, split and
    frame_range (`earnet_jax.data.sources.source_defaults()` fields).
    """
    def same_root(source, root):
        return (source["dataset"] == "7scenes"
                and pathlib.Path(source["root"]).resolve() == pathlib.Path(root).resolve())

    for root, frame_range in frame_ranges:
        if not any(same_root(s, root) and s["split"] == "all"
                   and _contains(s["frame_range"], frame_range) for s in train_sources):
            raise ValueError(
                f"texture_frames: ({root!r}, {frame_range}) is not inside the frame range of a "
                "7scenes train source with split 'all' and the same root; texture frames "
                "must be training frames")
        for s in held_out_sources:
            if same_root(s, root) and _meets(s["frame_range"], frame_range):
                raise ValueError(
                    f"texture_frames: ({root!r}, {frame_range}) shares frames with the held-out "
                    f"source range {s['frame_range']} of that root")


@functools.cache
def _skimage_photo(name):
    # scikit-image (the dev extra) is needed only when photo textures are asked for.
    from skimage import data as skimage_data

    photo = (skimage_data.stereo_motorcycle()[0] if name == "motorcycle"
             else getattr(skimage_data, name)())
    photo.setflags(write=False)  # shared by every texture cut from it
    return photo


def load_photo(name):
    """A bank photo as `[H, W, 3]` uint8 RGB, or `[H, W]` uint8 for a grey one."""
    if name.startswith(SKIMAGE_PREFIX):
        short = name[len(SKIMAGE_PREFIX):]
        if short not in SKIMAGE_PHOTOS:
            raise ValueError(f"unknown bundled photo {short!r}; known: {SKIMAGE_PHOTOS}")
        return _skimage_photo(short)
    image = cv2.imread(name, cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"cannot read texture photo {name}")
    return image[..., ::-1]


def _tileable(image, blend):
    """`[S + m, S + m, 3]` -> `[S, S, 3]` that wraps without a seam: the first m
    rows / columns are cross-faded with the m beyond S, so texel 0 continues
    from texel S - 1."""
    size = image.shape[0] - blend
    ramp = ((np.arange(blend) + 0.5) / blend).astype(np.float32)
    out = image[:, :size].copy()
    out[:, :blend] = image[:, :blend] * ramp[:, None] + image[:, size:] * (1 - ramp[:, None])
    top = out[:blend] * ramp[:, None, None] + out[size:] * (1 - ramp[:, None, None])
    out = out[:size]
    out[:blend] = top
    return out


def photo_texture(rng, bank, size, blend=BLEND_TEXELS):
    """One tileable texture `[S, S, 3]` uint8 from a random crop of a bank photo.

    Returns the texture and its provenance dict (photo, crop box `[x, y, side]`,
    mirrored). Rows are flipped so that the photo stands upright on walls (the
    renderer's texture rows run up the z axis); grey photos are tinted.
    """
    group = bank.groups[rng.integers(len(bank.groups))]
    name = group[rng.integers(len(group))]
    photo = load_photo(name)
    h, w = photo.shape[:2]
    side = max(1, int(rng.uniform(*CROP_FRACTION) * min(h, w)))
    y0, x0 = int(rng.integers(0, h - side + 1)), int(rng.integers(0, w - side + 1))
    crop = cv2.resize(photo[y0:y0 + side, x0:x0 + side], (size + blend, size + blend),
                      interpolation=cv2.INTER_AREA if side > size + blend else cv2.INTER_CUBIC)
    crop = crop.astype(np.float32)
    if crop.ndim == 2:
        tint = rng.uniform(0.8, 1.2, 3).astype(np.float32)
        crop = crop[..., None] * (tint / tint.mean())
    mirrored = bool(rng.random() < 0.5)
    crop = crop[::-1, ::-1] if mirrored else crop[::-1]
    texture = np.clip(_tileable(crop, blend), 0, 255).astype(np.uint8)
    return texture, dict(photo=name, crop=[x0, y0, side], mirrored=mirrored)
