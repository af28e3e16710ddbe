"""Grain input pipeline over index files (raw from make_sets, or prepared).

    ds = make_dataset("prepared_256x256.npz", image_size=256, batch_size=8, seed=0, train=True)
    it = iter(ds)
    batch = next(it)   # images [B, N, H, W, 3] uint8 RGB (the model normalises them
                       # the way its encoder wants),
                       # rotations [B, N, 3, 3] float32 world-to-camera ground truth,
                       # outlier [B, N] bool (only for corrupted-set indices),
                       # jitter [B, 3] float32 colour-jitter factors (train, augment)
                       # (train with rotation_augment: images warped, rotations dR R;
                       # with mirror_probability: images flipped, rotations S R S)
    state = it.get_state()   # JSON-able; it.set_state(state) resumes exactly

Order of operations: source -> (train: global shuffle + repeat) -> (several
indexes: weighted mixture) -> per-example random map (pair choice, decode, jitter
factors, rotation warp, mirror) -> shard `[process_index::process_count]` -> batch ->
read-ahead threads -> optional worker processes. (The map is lazy: a process decodes
only its own shard.)

Each process reads `read_threads` batches at a time and at most `prefetch_batches`
ahead of its consumer (`grain.ReadOptions`). Grain's defaults (16 threads, 500
elements) would hold up to 500 batches: at the paper's shapes 5.5 GB of images per
process, growing for as long as the training step is the slower side.

A training mixture (`make_dataset([a, b, c], weights=[2, 1, 1], ...)`) shuffles
and repeats every index on its own, then interleaves them deterministically
in proportion to the weights (`grain.MapDataset.mix`), so each dataset keeps
its share whatever its size, and the position is still one integer.
The host only gathers uint8 arrays and draws each set's colour-jitter factors;
the training step applies them on device (`earnet_jax.data.augment`). Rotation
augmentation (`earnet_jax.data.rotation_augment`) warps the chosen images on the host
and turns their labels; it needs the index's `intrinsics` (indexes prepared before
they existed are refused with it on, and read as before with it off). Every random
choice comes from Grain's per-element seeds derived from `seed`, so the stream is the
same for any num_workers and resumes exactly.

train=False: no shuffle, one pass in index order, and the last
batch is kept even when smaller than batch_size (drop_remainder=False): eval
code must not assume a fixed batch size.
"""

import pathlib

import grain
import jax
import numpy as np

from earnet_jax.data import augment as augment_lib
from earnet_jax.data import intrinsics as intrinsics_lib
from earnet_jax.data import mirror as mirror_lib
from earnet_jax.data import rotation_augment as rotation_lib
from earnet_jax.data import shards
from earnet_jax.data.make_sets import load_index
from earnet_jax.data.prepare import decode_image, image_hw, resize_image

# make_dataset's read-ahead when the caller names none (configs/default.py sets the same).
READ_AHEAD = dict(read_threads=2, prefetch_batches=4)


def read_ahead(data_config):
    """make_dataset's `read_threads` / `prefetch_batches` from a config's `data`, with
    `READ_AHEAD` for keys it lacks (run configs written before the keys existed)."""
    return {key: data_config.get(key, default) for key, default in READ_AHEAD.items()}


class SetSource(grain.sources.RandomAccessDataSource):
    """Random access to the image sets of an index file.

    Element: dict(images uint8 `[N, H, W, 3]`, rotations float32 `[N, 3, 3]`,
    outlier bool `[N]`, and with `rotation_ranges` or `with_intrinsics` intrinsics float64
    `[N, 3, 3]`, K of these images, where the index holds them). A prepared index reads
    its memory-mapped array
    (opened lazily, so the source pickles cheaply into worker processes); a
    raw index decodes and resizes with OpenCV on access.

    rotation_ranges: the rotation augmentation the elements are for (None: off). The
    index must hold intrinsics then; a prepared index's cameras are checked against
    the ranges here (`rotation_augment.border_safe_zoom`), so that a field of view too
    narrow for them fails before training starts.
    """

    def __init__(self, index_file, image_size, keep_aspect_ratio=False, rotation_ranges=None,
                 with_intrinsics=False):
        index = load_index(index_file)
        self._image_size = image_hw(image_size)
        self._keep_aspect_ratio = keep_aspect_ratio
        self._rotations = index["rotations"].astype(np.float32)
        self._outlier = index["outlier"]
        self._paths = index["image_paths"]
        self._image_idx = index.get("image_idx")
        self._intrinsics = (index.get("intrinsics")
                            if rotation_ranges is not None or with_intrinsics else None)
        if rotation_ranges is not None and self._intrinsics is None:
            stamp = pathlib.Path(index_file).parent / "data_config.json"
            raise ValueError(
                f"{index_file} holds no intrinsics (made before rotation augmentation "
                f"existed): make and prepare it again (make_sets, prepare; in a train.py "
                f"workdir, delete {stamp} and train.py does), or set the angles of "
                f"data.rotation_augment to 0")
        self.has_outliers = bool(self._outlier.any())
        self.has_intrinsics = self._intrinsics is not None
        self._images_file = None
        self._images = None
        if self._image_idx is not None:
            meta = index["meta"]
            prepared = (image_hw(meta["image_size"]), meta.get("keep_aspect_ratio", False))
            if prepared != (self._image_size, keep_aspect_ratio):
                raise ValueError(f"{index_file} was prepared at (H, W), keep_aspect_ratio = "
                                 f"{prepared}, not {(self._image_size, keep_aspect_ratio)}")
            self._images_file = str(pathlib.Path(index_file).parent / meta["images_file"])
            if rotation_ranges is not None:
                for k in np.unique(self._intrinsics.reshape(-1, 3, 3), axis=0):
                    rotation_lib.border_safe_zoom(k, self._image_size, rotation_ranges)

    def __len__(self):
        return len(self._rotations)

    def __getitem__(self, i):
        element = {"rotations": self._rotations[i], "outlier": self._outlier[i]}
        if self._image_idx is not None:
            if self._images is None:
                self._images = np.load(self._images_file, mmap_mode="r")
            element["images"] = np.asarray(self._images[self._image_idx[i]])
            if self._intrinsics is not None:
                element["intrinsics"] = self._intrinsics[i]
            return element
        decoded = [decode_image(p) for p in self._paths[i]]
        element["images"] = np.stack([resize_image(rgb, self._image_size, self._keep_aspect_ratio)
                                      for rgb in decoded])
        if self._intrinsics is not None:
            element["intrinsics"] = np.stack([
                intrinsics_lib.resized_intrinsics(k, rgb.shape[:2], self._image_size,
                                                  self._keep_aspect_ratio)
                for k, rgb in zip(self._intrinsics[i], decoded, strict=True)])
        return element

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_images"] = None
        return state


class _MakeExample(grain.transforms.RandomMap):
    def __init__(self, images_per_example, keep_outlier, augment, rotation_ranges=None,
                 random_order=False, reverse=False, mirror_probability=0.0,
                 keep_intrinsics=False):
        self._k = images_per_example
        self._keep_outlier = keep_outlier
        self._augment = augment
        self._rotation_ranges = rotation_ranges
        self._random_order = random_order
        self._reverse = reverse
        self._mirror_probability = mirror_probability
        self._keep_intrinsics = keep_intrinsics

    def random_map(self, element, rng):
        n = len(element["rotations"])
        if self._k is not None:
            sel = rng.choice(n, self._k, replace=False)  # in random order
            element = {k: v[sel if self._random_order else np.sort(sel)]
                       for k, v in element.items()}
        elif self._random_order:  # else whole sets pass through uncopied
            sel = rng.permutation(n)
            element = {k: v[sel] for k, v in element.items()}
        if self._reverse:
            element = {k: v[::-1] for k, v in element.items()}
        if not self._keep_outlier:
            element = {k: v for k, v in element.items() if k != "outlier"}
        if self._augment:
            element = dict(element, jitter=augment_lib.draw_factors(rng))
        if self._rotation_ranges is not None:
            # Drawn after the jitter factors, so those stay what they were without it.
            element = dict(element)
            if rng.random() < self._rotation_ranges.probability:
                element["images"], element["rotations"], element["intrinsics"] = (
                    rotation_lib.augment_images(element["images"], element["rotations"],
                                                element["intrinsics"], self._rotation_ranges,
                                                rng))
        # Drawn last (and only when on), so the draws above stay what they were without it.
        if self._mirror_probability > 0 and rng.random() < self._mirror_probability:
            element = dict(element)
            flipped = mirror_lib.mirror_set(element["images"], element["rotations"],
                                            element.get("intrinsics"))
            element["images"], element["rotations"] = flipped[:2]
            if "intrinsics" in element:
                element["intrinsics"] = flipped[2]
        if "intrinsics" in element:
            element = dict(element)
            cameras = element.pop("intrinsics")
            if self._keep_intrinsics:
                element["intrinsics"] = np.asarray(cameras, np.float32)
        return element


def make_dataset(index_files, *, image_size, batch_size: int, seed: int, train: bool,
                 weights=None, images_per_example: int | None = None, num_workers: int = 0,
                 read_threads: int = READ_AHEAD["read_threads"],
                 prefetch_batches: int = READ_AHEAD["prefetch_batches"], augment: bool = True,
                 keep_aspect_ratio: bool = False, rotation_augment=None,
                 random_order: bool = False, reverse: bool = False,
                 mirror_probability: float = 0.0, intrinsics: bool = False):
    """Batched image sets as a `grain.IterDataset` (see module docstring).

    index_files: one index path, or several for a training mixture; a `.json` path is
        the manifest of a sharded preparation (`shards.ShardedSetSource`).
    image_size: int S (S x S) or `(H, W)`; prepared indexes must match it.
    weights: mixture weights, one per index (default: equal); train only.
    images_per_example: None = whole sets; k = k random images of a set (2:
        pairs for the pretraining stage).
    num_workers: worker processes (0 = in-process). Outside `absl.app.run`,
        call `flags.FLAGS(sys.argv, known_only=True)` before using workers.
    read_threads: threads of each process that read (decode, gather) batches in
        parallel; 0 = read in the consuming thread.
    prefetch_batches: batches each process reads ahead of its consumer (0 = none).
    augment: draw colour-jitter factors per set (train only; the step applies them).
    keep_aspect_ratio: how raw indexes resize (prepared ones are checked).
    rotation_augment: `rotation_augment.RotationRanges`, a mapping of its fields (a
        config's `data.rotation_augment`) or None; train only, off at 0 degrees.
        Every index must hold intrinsics then.
    random_order: (train only) each example's images, with their labels, in a random
        order instead of the index's (frame order): a walk's sets then carry each
        relative rotation as often as its inverse, so that the direction the camera
        turned in the training frames is not learned as a prior.
    reverse: each example's images, with their labels, in reversed order: the same
        sets as a model would get them in the other order (validation, `val_reversed`).
    mirror_probability: (train only) the share of examples flipped left to right, with
        their labels mirrored (`earnet_jax.data.mirror`).
    intrinsics: batches carry the index's K of the images they hold, `[B, N, 3, 3]`
        float32 (where the index has them; training needs them), moved with the
        rotation augmentation's zoom and the mirror: for a model's `pair_fit` and
        `match_intrinsics`.
    """
    if isinstance(index_files, str | pathlib.Path):
        index_files = [index_files]
    if weights is not None and len(weights) != len(index_files):
        raise ValueError(f"{len(weights)} mixture weights for {len(index_files)} indexes")
    if weights is not None and (min(weights) < 0 or sum(weights) <= 0):
        raise ValueError(f"mixture weights must be >= 0 with a positive sum, got {weights}")
    if read_threads < 0 or prefetch_batches < 0:
        raise ValueError(f"read_threads and prefetch_batches must be >= 0, got "
                         f"{read_threads} and {prefetch_batches}")
    if not 0.0 <= mirror_probability <= 1.0:
        raise ValueError(f"mirror_probability must be in [0, 1], got {mirror_probability}")
    if len(index_files) > 1 and not train:
        raise ValueError("a mixture of indexes is for training; evaluate each index on its own")
    rotation_ranges = rotation_lib.RotationRanges.from_config(rotation_augment)
    rotation_ranges = rotation_ranges if train and rotation_ranges.active else None
    sources = [(shards.ShardedSetSource if pathlib.Path(f).suffix == ".json" else SetSource)(
        f, image_size, keep_aspect_ratio, rotation_ranges, intrinsics)
        for f in index_files]
    without_k = [str(f) for f, s in zip(index_files, sources, strict=True)
                 if not getattr(s, "has_intrinsics", True)]
    if intrinsics and train and without_k:
        raise ValueError(f"training reads each image's K (model.match_intrinsics), but "
                         f"{without_k} hold none (made before indexes recorded them): make "
                         f"and prepare them again")
    keep_outlier = any(s.has_outliers for s in sources)
    parts = [grain.MapDataset.source(s).seed(seed + k) for k, s in enumerate(sources)]
    if train:
        parts = [p.shuffle().repeat() for p in parts]
    ds = parts[0] if len(parts) == 1 else grain.MapDataset.mix(parts, weights)
    # Random map before sharding: each example's randomness follows its global position,
    # so the global batches are the same sets for any number of processes.
    ds = ds.random_map(_MakeExample(images_per_example, keep_outlier, augment and train,
                                    rotation_ranges, random_order and train, reverse,
                                    mirror_probability if train else 0.0, intrinsics))
    ds = ds[jax.process_index()::jax.process_count()]
    ds = ds.batch(batch_size, drop_remainder=train)
    it = ds.to_iter_dataset(grain.ReadOptions(num_threads=read_threads,
                                              prefetch_buffer_size=prefetch_batches))
    if num_workers > 0:
        it = it.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers))
    return it
