"""Training data: the train and test sources of a config, their prepared indices, and
the Grain datasets training and its evaluations read.

A source is one dataset split (`source_defaults()`): the entries of
`config.data.train_sources` / `val_sources` / `test_sources`, or (train and test) the
one dataset of the flat data keys. Validation sources select each stage's exported
model; no frame may belong to sources of two splits (`check_disjoint`).
`prepare_data` samples each source's image sets (`make_sets`) and decodes them at
training size (`prepare`) once per data config, under the run directory.
"""

import json
import math
import os
import pathlib
import sys
import time

import jax
from jax.experimental import multihost_utils

from earnet_jax import run_dir
from earnet_jax.data import make_sets, pipeline, prepare, shards, synthetic, textures

# Splits a config may give sources for; the index seed of split k is data.index_seed + k.
SPLITS = ("train", "test", "val")


def log(message):
    """Progress line on stderr, from process 0 only."""
    if jax.process_index() == 0:
        print(message, file=sys.stderr, flush=True)


def source_defaults():
    """Fields of one entry of `data.<split>_sources` (overlap_range None:
    `data.overlap_range`; weight: train sources only). sampling: "overlap",
    "angle" (pairwise rotation angle in angle_range degrees, and overlap in
    overlap_range where there is depth: wider baselines) or None (angle without
    depth, else overlap; `make_sets`); angle_range None: `make_sets.DEFAULT_ANGLE_RANGE`."""
    return dict(dataset="synthetic", root="", split="train", frame_range=None, frame_step=1,
                sets_per_scan=100, overlap_range=None, sampling=None, angle_range=None,
                weight=1.0)


def data_sources(config, workdir, split):
    """`[(name, source dict)]` of a split (`SPLITS`), roots resolved: the
    `data.<split>_sources` entries, or for train and test the one dataset of the flat data
    keys (validation has no flat keys: no entries, no validation)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    data = config.data
    entries = data[f"{split}_sources"].to_dict()
    if not entries and split != "val":
        entries = {data.dataset: dict(
            dataset=data.dataset, root=data.root, split=data[f"{split}_split"],
            frame_range=data[f"{split}_frame_range"], frame_step=data.frame_step,
            sets_per_scan=data[f"{split}_sets_per_scan"])}
    sources = []
    for name, entry in entries.items():
        unknown = set(entry) - set(source_defaults())
        if unknown:
            raise ValueError(f"data.{split}_sources.{name}: unknown keys {sorted(unknown)}; "
                             f"valid: {sorted(source_defaults())}")
        source = dict(source_defaults(), **entry)
        weight = float(source["weight"])
        if split == "train" and not (math.isfinite(weight) and weight > 0):
            raise ValueError(f"data.train_sources.{name}: weight must be a positive number, "
                             f"got {source['weight']!r} (remove the source to leave it out)")
        if source["dataset"] == "synthetic" and not source["root"]:
            source["root"] = str(run_dir.synthetic_data_dir(workdir))
        if not source["root"]:
            raise ValueError(f"data.{split}_sources.{name}: root is empty")
        for key in ("frame_range", "overlap_range", "angle_range"):
            if source[key] is not None:
                source[key] = tuple(source[key])
        source["overlap_range"] = source["overlap_range"] or tuple(data.overlap_range)
        source["angle_range"] = source["angle_range"] or make_sets.DEFAULT_ANGLE_RANGE
        if source["sampling"] not in (None, *make_sets.SAMPLINGS):
            raise ValueError(f"data.{split}_sources.{name}: sampling must be None or one of "
                             f"{make_sets.SAMPLINGS}, got {source['sampling']!r}")
        sources.append((name, source))
    return sources


def _frames_meet(a, b):
    """Whether frame ranges `a`, `b` (`(first, end)` or None = every frame) share a frame."""
    if a is None or b is None:
        return True
    return max(a[0], b[0]) < min(a[1], b[1])


def check_disjoint(config, workdir):
    """Raises ValueError naming both sources when a frame could lie in sources of two
    splits: the same dataset and root, the same dataset split (or one of them "all"), and
    frame ranges that meet (None meets all).

    Validation frames must not be trained on, and test frames must be in neither.
    """
    by_split = {split: data_sources(config, workdir, split) for split in SPLITS}
    for k, first in enumerate(SPLITS):
        for second in SPLITS[k + 1:]:
            for name_a, a in by_split[first]:
                for name_b, b in by_split[second]:
                    same = (a["dataset"] == b["dataset"]
                            and (a["split"] == b["split"] or "all" in (a["split"], b["split"]))
                            and pathlib.Path(a["root"]).resolve()
                            == pathlib.Path(b["root"]).resolve())
                    if same and _frames_meet(a["frame_range"], b["frame_range"]):
                        raise ValueError(
                            f"{first} source '{name_a}' and {second} source '{name_b}' share "
                            f"frames of {a['dataset']} {a['root']} ({a['split']}): frame "
                            f"ranges {a['frame_range']} and {b['frame_range']}; give them "
                            f"disjoint frame_range values")


def is_sharded(config, split, source):
    """Whether a source is prepared scan by scan into shards (`data.shards`): train
    sources of ScanNet layout."""
    return (split == "train" and config.data.get("shards", False)
            and source["dataset"] in shards.DATASETS)


def shard_settings(config, split, source):
    """`shards.settings` of a sharded source: what its shards must have been made with."""
    data = config.data
    return shards.settings(
        source["dataset"], source["root"], source["split"], image_size=data.image_size,
        keep_aspect_ratio=data.keep_aspect_ratio, sets_per_scan=source["sets_per_scan"],
        set_size=data.set_size, overlap_range=source["overlap_range"],
        seed=data.index_seed + SPLITS.index(split), frame_range=source["frame_range"],
        frame_step=source["frame_step"], sampling=source["sampling"],
        angle_range=source["angle_range"])


def _shards_dir(config, workdir, split, name):
    if config.data.get("shards_dir", ""):
        return pathlib.Path(config.data.shards_dir) / name
    tag = prepare.size_tag(config.data.image_size, config.data.keep_aspect_ratio)
    return run_dir.index_dir(workdir, split, name) / f"shards_{tag}"


def prepared_index(config, workdir, split, name=None):
    """Prepared index of source `name` of a split (default: its first source): the
    `.npz` of `prepare.prepare`, or a sharded source's manifest."""
    sources = dict(data_sources(config, workdir, split))
    name = name or next(iter(sources))
    if is_sharded(config, split, sources[name]):
        return _shards_dir(config, workdir, split, name) / shards.MANIFEST
    return run_dir.prepared_index_file(workdir, split, name, config.data.image_size,
                                       config.data.keep_aspect_ratio)


def num_sets(config, workdir, split, name):
    """Number of sets of a prepared source."""
    index = prepared_index(config, workdir, split, name)
    if index.suffix == ".json":
        return shards.load_manifest(index)["num_sets"]
    return len(make_sets.load_index(index)["scan"])


def _render_synthetic(config, workdir, root):
    syn = config.data.synthetic
    texture_frames = textures.parse_frame_ranges(syn.texture_frames)
    if texture_frames:
        # No validation or test frame may reach training as a texture.
        textures.check_training_frames(
            texture_frames, [s for _, s in data_sources(config, workdir, "train")],
            [s for split in ("val", "test") for _, s in data_sources(config, workdir, split)])
    log(f"rendering {syn.num_scans} synthetic scans x {syn.num_frames} frames "
        f"({syn.textures} textures) into {root}")
    start = time.perf_counter()
    synthetic.generate_dataset(root, num_scans=syn.num_scans, num_frames=syn.num_frames,
                               size=tuple(syn.render_size), seed=syn.seed,
                               textures=syn.textures, texture_frames=texture_frames)
    log(f"rendered in {time.perf_counter() - start:.0f} s")
    _render_stamp(root).write_text(_render_settings(config))


def _render_stamp(root):
    return pathlib.Path(root) / "render_config.json"


def _render_settings(config):
    syn = config.data.synthetic.to_dict()
    return json.dumps({k: syn[k] for k in _RENDER_KEYS}, sort_keys=True, default=list)


# The data.synthetic keys that decide what is rendered.
_RENDER_KEYS = ("num_scans", "num_frames", "render_size", "seed", "textures", "texture_frames")


def _check_rendered(config, root):
    """Stops when the rooms rendered in `root` were rendered with other settings than
    `config`'s: training would silently use rooms the config does not describe."""
    stamp = _render_stamp(root)
    if not stamp.is_file():
        log(f"warning: {root} holds rooms rendered before their settings were recorded; "
            f"data.synthetic is not checked against them")
        return
    if stamp.read_text() != _render_settings(config):
        raise ValueError(
            f"the synthetic rooms in {root} were rendered with {stamp.read_text()}, but "
            f"the config asks for {_render_settings(config)}: use a new workdir or delete "
            f"{root} to render them again")


def prepare_data(config, workdir):
    """Makes the prepared index of every source (once; rebuilt when its data config
    changes): renders synthetic data if a source asks for it and it is absent, samples
    image sets (make_sets) and decodes them at training size (prepare), on process 0;
    sharded sources (`is_sharded`) are prepared by every process, each its share."""
    check_disjoint(config, workdir)
    every = [(split, name, source) for split in SPLITS
             for name, source in data_sources(config, workdir, split)]
    if jax.process_index() == 0:
        for _, _, source in every:
            root = pathlib.Path(source["root"])
            if source["dataset"] == "synthetic":
                if not (root / "scannetv2_test.txt").is_file():
                    _render_synthetic(config, workdir, root)
                elif root == run_dir.synthetic_data_dir(workdir):
                    _check_rendered(config, root)
    sharded = [(split, name, s) for split, name, s in every if is_sharded(config, split, s)]
    if sharded:
        multihost_utils.sync_global_devices("render_data")
    for split, name, source in sharded:
        _prepare_sharded(config, workdir, split, name, source)
    if jax.process_index() == 0:
        for split, name, source in every:
            if not is_sharded(config, split, source):
                _prepare_whole(config, workdir, split, name, source)
    multihost_utils.sync_global_devices("prepare_data")
    for split, name, source in sharded:  # every process reads them: every process checks
        shards.load_manifest(prepared_index(config, workdir, split, name),
                             shard_settings(config, split, source))


def _prepare_whole(config, workdir, split, name, source):
    data = config.data
    out = run_dir.index_dir(workdir, split, name)
    shared = {k: data[k] for k in ("image_size", "keep_aspect_ratio", "set_size",
                                   "index_seed")}
    wanted = json.dumps(dict(source, **shared), sort_keys=True, default=list)
    stamp = run_dir.data_stamp_file(workdir, split, name)
    if prepared_index(config, workdir, split, name).is_file() and \
            stamp.is_file() and stamp.read_text() == wanted:
        return
    start = time.perf_counter()
    index = make_sets.build_index(
        source["dataset"], source["root"], source["split"],
        run_dir.sets_file(workdir, split, name),
        sets_per_scan=source["sets_per_scan"], set_size=data.set_size,
        overlap_range=source["overlap_range"], sampling=source["sampling"],
        angle_range=source["angle_range"], seed=data.index_seed + SPLITS.index(split),
        frame_range=source["frame_range"], frame_step=source["frame_step"])
    prepare.prepare(index, out, data.image_size, data.keep_aspect_ratio)
    stamp.write_text(wanted)
    log(f"{split} source '{name}' ({source['dataset']} {source['split']}): "
        f"{len(make_sets.load_index(index)['scan'])} sets of {data.set_size} images "
        f"({time.perf_counter() - start:.0f} s)")


def _prepare_sharded(config, workdir, split, name, source):
    """This process's share of a sharded source's scans (`shards.prepare_shards`). A
    manifest of other settings is prepared again under the workdir and refused in
    `data.shards_dir` (made outside training, perhaps by another config)."""
    expected = shard_settings(config, split, source)
    manifest = prepared_index(config, workdir, split, name)
    if manifest.is_file():
        try:
            shards.load_manifest(manifest, expected)
            return
        except ValueError:
            if config.data.get("shards_dir", ""):
                raise
    start = time.perf_counter()
    result = shards.prepare_shards(
        manifest.parent, expected, shard=jax.process_index(), num_shards=jax.process_count(),
        num_workers=config.data.get("shard_workers", 0) or os.cpu_count())
    log(f"{split} source '{name}' ({source['dataset']} {source['split']}), shard "
        f"{jax.process_index()} of {jax.process_count()}: {len(result['redone'])} scans "
        f"prepared, {len(result['done'])} already done, {len(result['skipped'])} skipped "
        f"({time.perf_counter() - start:.0f} s)")


def train_dataset(config, workdir, batch_size, *, seed, images_per_example=None):
    """Endless shuffled training batches of this process, drawn from the train sources in
    proportion to their weights: image pairs with `images_per_example=2` (pretraining),
    else whole sets."""
    sources = data_sources(config, workdir, "train")
    return pipeline.make_dataset(
        [prepared_index(config, workdir, "train", name) for name, _ in sources],
        weights=[float(source["weight"]) for _, source in sources],
        image_size=config.data.image_size, keep_aspect_ratio=config.data.keep_aspect_ratio,
        batch_size=batch_size, seed=seed, train=True, images_per_example=images_per_example,
        num_workers=config.data.num_workers, augment=config.data.augment,
        rotation_augment=config.data.get("rotation_augment"),
        random_order=config.data.get("random_image_order", False),
        mirror_probability=config.data.get("mirror_probability", 0.0),
        intrinsics=bool(config.model.get("match_intrinsics")),
        **pipeline.read_ahead(config.data))


def eval_dataset(config, workdir, batch_size, name=None, split="test", reverse=False,
                 image_size=None):
    """One pass over this process's share of the sets of a source of `split` (default: its
    first source), in index order; `reverse`: each set's images in reversed order.
    image_size: `(H, W)` other than `data.image_size` (a model's `fit_image_size`): the
    sets' images decoded from their files at that size instead of the prepared ones."""
    index = prepared_index(config, workdir, split, name)
    if image_size is not None:
        index = run_dir.sets_file(workdir, split, name or data_sources(config, workdir,
                                                                       split)[0][0])
    return pipeline.make_dataset(
        index, image_size=image_size or config.data.image_size,
        keep_aspect_ratio=config.data.keep_aspect_ratio, batch_size=batch_size,
        seed=config.seed, train=False, reverse=reverse, intrinsics=True,
        **pipeline.read_ahead(config.data))
