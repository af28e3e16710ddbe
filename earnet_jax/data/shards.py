"""Image sets and prepared images sharded by scan, for datasets of thousands of scans.

`prepare_shards` does what `make_sets.build_index` and `prepare.prepare` do, one scan at
a time, and writes each scan's result as a shard of its own:

    OUT/scans/<scan>.npz           the scan's prepared-index arrays (make_sets module
                                   docstring, with image_idx into the scan's own images);
                                   meta: the settings it was made with
    OUT/scans/<scan>.npy           uint8 `[U, H, W, 3]`: its distinct images, resized
    OUT/scans/<scan>.skipped.json  why a scan gave no shard (also named in the log)
    OUT/manifest.json              settings, scans in split order with their set counts,
                                   skipped scans and skipped frames

A scan's sets come from its own seed (`make_sets.scan_sets`), so the shards hold the
sets of `build_index` bit for bit, whatever the number of workers. Worker k of P
takes scans k, k + P, ... of the split (`--shard k --num_shards P`: one task of a
SLURM or Kubernetes array job; in `train.py`, the processes of a `jax.distributed` run,
`data.shards`) and runs them over `num_workers` processes of its own (the overlap work
is NumPy-bound). Files are written under temporary names and renamed, the `.npz` last,
so a preparation killed midway and run again redoes only the scans without a finished
shard of the same settings. A worker that finds every scan of the split done writes the
manifest (atomically: workers that finish together write the same bytes).

`ShardedSetSource` reads a manifest as one Grain random-access source with the elements
of `pipeline.SetSource`, in the order `build_index` would give them. It holds the set
counts, a few scans' metadata (`cache_scans`) and the images it is asked for: images are
read with `os.pread`, not memory-mapped, so a process's memory is bounded by its
read-ahead, not by the dataset (`benchmarks/prepare_scale.py` measures it).

    python -m earnet_jax.data.shards --root DIR --split trainval --out DIR \
        --image_size 256x256 --sets_per_scan 150 --frame_step 10 \
        [--shard k --num_shards P] [--num_workers W]

Only ScanNet-layout datasets (`scannet`, `synthetic`) are sharded: they are the ones
with thousands of scans.
"""

import collections
import json
import logging
import multiprocessing
import os
import pathlib
import threading
import time

import cv2
import grain
import numpy as np
from absl import app, flags

from earnet_jax.data import make_sets, prepare, scannet
from earnet_jax.data import rotation_augment as rotation_lib

log = logging.getLogger(__name__)

DATASETS = ("scannet", "synthetic")
MANIFEST = "manifest.json"
FORMAT = 1


def settings(dataset, root, split, *, image_size, keep_aspect_ratio=False, sets_per_scan,
             set_size=7, overlap_range=(0.4, 0.8), seed=0, frame_range=None, frame_step=1,
             grid_width=40, rel_tol=0.1, sampling=None,
             angle_range=make_sets.DEFAULT_ANGLE_RANGE):
    """The settings of a sharded preparation (`make_sets.build_index` arguments, without
    outliers, and `prepare.prepare`'s), as the JSON-able dict every shard records."""
    if dataset not in DATASETS:
        raise ValueError(f"sharded preparation reads ScanNet-layout datasets {DATASETS}, "
                         f"not {dataset!r}: prepare it with make_sets and prepare")
    if sampling not in (None, "auto", *make_sets.SAMPLINGS):
        raise ValueError(f"unknown sampling {sampling!r} (auto, {make_sets.SAMPLINGS})")
    return dict(
        format=FORMAT, dataset=dataset, root=str(pathlib.Path(root).resolve()), split=split,
        image_size=list(prepare.image_hw(image_size)), keep_aspect_ratio=bool(keep_aspect_ratio),
        sets_per_scan=int(sets_per_scan), set_size=int(set_size),
        overlap_range=[float(v) for v in overlap_range], seed=int(seed),
        frame_range=[int(v) for v in frame_range] if frame_range else None,
        frame_step=int(frame_step), grid_width=int(grid_width), rel_tol=float(rel_tol),
        sampling=None if sampling == "auto" else sampling,
        angle_range=[float(v) for v in angle_range])


def _scan_files(out_dir, name):
    base = pathlib.Path(out_dir) / "scans" / name
    return (base.with_name(name + ".npz"), base.with_name(name + ".npy"),
            base.with_name(name + ".skipped.json"))


def _shard_settings(npz_file):
    """The settings a finished shard records, or None when it has none readable."""
    try:
        with np.load(npz_file, allow_pickle=False) as z:
            return json.loads(str(z["meta"]))["settings"]
    except (OSError, ValueError, KeyError):
        return None


def _atomic_write(path, write):
    """Calls `write(temporary path)` and renames the result to `path`."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def index_scan(config, name):
    """Reads scan `name` of `config` (`settings()`) and samples its sets: `(scan, sets,
    index arrays)` (`make_sets.scan_sets`, `make_sets.set_arrays`). Raises OSError or
    ValueError for a scan that cannot be read."""
    scan_dir = scannet.scan_dir(config["root"], name)
    if scan_dir is None:
        raise FileNotFoundError(f"scan directory not found under {config['root']}")
    scan = scannet.read_scan(scan_dir, tuple(config["frame_range"] or ()) or None)
    scan.frames = scan.frames[::config["frame_step"]]
    if not scan.frames:
        raise ValueError(f"no valid frame (skipped: {scan.skip_counts()})")
    sets = make_sets.scan_sets(
        scan, sets_per_scan=config["sets_per_scan"], set_size=config["set_size"],
        overlap_range=tuple(config["overlap_range"]), seed=config["seed"],
        grid_width=config["grid_width"], rel_tol=config["rel_tol"],
        sampling=make_sets.resolve_sampling(config["sampling"], [scan]),
        angle_range=tuple(config["angle_range"]))
    index = make_sets.set_arrays([(0, *s) for s in sets], [scan], [scan],
                                 set_size=config["set_size"], num_outliers=0, seed=config["seed"])
    return scan, sets, index


def _prepare_scan(job):
    """Indexes and prepares one scan into its shard; returns `(name, status, reason)`:
    status "done" (reason None) or "skipped" (why, also in its `.skipped.json`)."""
    out_dir, name, config = job
    npz_file, npy_file, skipped_file = _scan_files(out_dir, name)
    start = time.perf_counter()
    try:
        scan, sets, index = index_scan(config, name)
        hw = config["image_size"]
        arrays = {}

        def write_images(tmp):
            if sets:
                arrays.update(prepare.decode_images(index, tmp, hw, config["keep_aspect_ratio"],
                                                    num_threads=2))
            else:
                with open(tmp, "wb") as f:
                    np.save(f, np.zeros((0, *hw, 3), np.uint8))
                arrays.update(index, image_idx=np.zeros((0, config["set_size"]), np.int64))

        skipped_frames = scan.skip_counts()
        meta = dict(settings=config, scan=name, skipped_frames=skipped_frames)

        def write_index(tmp):
            with open(tmp, "wb") as f:
                np.savez(f, **arrays, meta=np.array(json.dumps(meta)))

        npz_file.unlink(missing_ok=True)  # the marker of a finished shard goes first
        _atomic_write(npy_file, write_images)
        _atomic_write(npz_file, write_index)
    except (OSError, ValueError, cv2.error) as e:  # a scan that cannot be read stops itself only
        reason = f"{type(e).__name__}: {e}"
        log.warning("skipping scan %s: %s", name, reason)
        _atomic_write(skipped_file, lambda tmp: tmp.write_text(json.dumps(
            dict(settings=config, reason=reason))))
        return name, "skipped", reason
    skipped_file.unlink(missing_ok=True)
    log.info("%s: %d sets, %d images in %.1f s", name, len(sets),
             int(arrays["image_idx"].max()) + 1 if sets else 0, time.perf_counter() - start)
    return name, "done", None


def _is_done(out_dir, name, config):
    npz_file, npy_file, _ = _scan_files(out_dir, name)
    return npy_file.is_file() and _shard_settings(npz_file) == config


def prepare_shards(out_dir, config, *, shard=0, num_shards=1, num_workers=1):
    """Prepares worker `shard`'s share of the scans of `config` (`settings()`) into
    `out_dir`, skipping those already done with these settings; writes the manifest when
    every scan of the split is done. Returns `{"done": [...], "redone": [...],
    "skipped": {name: reason}, "manifest": path or None}` for this worker."""
    if not 0 <= shard < num_shards:
        raise ValueError(f"shard must be in [0, num_shards), got {shard} of {num_shards}")
    out_dir = pathlib.Path(out_dir)
    (out_dir / "scans").mkdir(parents=True, exist_ok=True)
    names = scannet.split_scans(config["root"], config["split"])
    mine = names[shard::num_shards]
    todo = [n for n in mine if not _is_done(out_dir, n, config)]
    log.info("shard %d of %d: %d scans, %d to prepare", shard, num_shards, len(mine), len(todo))
    for name in todo:  # a killed run's partial files (only this worker writes its scans')
        for tmp in (out_dir / "scans").glob(f".{name}.*.tmp"):
            tmp.unlink()
    jobs = [(str(out_dir), n, config) for n in todo]
    workers = max(1, min(num_workers, len(jobs)))
    if workers > 1:
        # spawn: the caller may have imported (multithreaded) JAX.
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            results = list(pool.imap_unordered(_prepare_scan, jobs))
    else:
        results = [_prepare_scan(job) for job in jobs]
    skipped = {name: detail for name, status, detail in results if status == "skipped"}
    manifest = write_manifest(out_dir, config, names)
    return dict(done=sorted(set(mine) - set(todo)),
                redone=sorted(n for n, status, _ in results if status == "done"),
                skipped=skipped, manifest=manifest)


def write_manifest(out_dir, config, names=None):
    """Writes `out_dir/manifest.json` when every scan of the split has a finished shard
    or a skip record of these settings; returns its path, or None while scans are left."""
    out_dir = pathlib.Path(out_dir)
    names = names if names is not None else scannet.split_scans(config["root"],
                                                                config["split"])
    scans, skipped, skipped_frames = [], {}, {}
    for name in names:
        npz_file, npy_file, skipped_file = _scan_files(out_dir, name)
        if npz_file.is_file() and npy_file.is_file():
            with np.load(npz_file, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                if meta["settings"] == config:
                    image_k = np.unique(z["intrinsics"].reshape(-1, 3, 3), axis=0)
                    scans.append(dict(scan=name, sets=len(z["rotations"]),
                                      intrinsics=image_k.tolist()))
                    if meta["skipped_frames"]:
                        skipped_frames[name] = meta["skipped_frames"]
                    continue
        if skipped_file.is_file():
            record = json.loads(skipped_file.read_text())
            if record["settings"] == config:
                skipped[name] = record["reason"]
                continue
        return None
    manifest = dict(settings=config, num_sets=sum(s["sets"] for s in scans), scans=scans,
                    skipped_scans=skipped, skipped_frames=skipped_frames)
    path = out_dir / MANIFEST
    _atomic_write(path, lambda tmp: tmp.write_text(json.dumps(manifest, indent=1)))
    if skipped:
        log.warning("%s: %d of %d scans skipped: %s", path, len(skipped), len(names),
                    ", ".join(sorted(skipped)))
    return path


def load_manifest(path, expected=None):
    """Reads a manifest; with `expected` settings, refuses one made with others, naming
    the keys that differ."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no manifest {path}: its preparation has not finished "
                                f"(run python -m earnet_jax.data.shards for every shard)")
    manifest = json.loads(path.read_text())
    if expected is not None and manifest["settings"] != expected:
        keys = sorted(k for k in set(expected) | set(manifest["settings"])
                      if expected.get(k) != manifest["settings"].get(k))
        raise ValueError(f"{path} was prepared with other settings than the config asks for "
                         f"(differing: {', '.join(keys)}): prepare it again into a new folder")
    return manifest


class _ScanShard:
    """One scan's shard open for reading: its set arrays and its image file."""

    def __init__(self, npz_file, npy_file, config, with_intrinsics):
        with np.load(npz_file, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta["settings"] != config:
                raise ValueError(f"shard {npz_file} disagrees with its manifest's settings: "
                                 f"it was prepared again with others; rewrite the manifest")
            self.rotations = z["rotations"].astype(np.float32)
            self.outlier = z["outlier"]
            self.image_idx = z["image_idx"]
            self.intrinsics = z["intrinsics"] if with_intrinsics else None
        with open(npy_file, "rb") as f:
            read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                           (2, 0): np.lib.format.read_array_header_2_0}
            shape, _, dtype = read_header[np.lib.format.read_magic(f)](f)
            self.offset = f.tell()
        if dtype != np.uint8 or tuple(shape[1:]) != (*config["image_size"], 3):
            raise ValueError(f"{npy_file}: images {dtype} {shape}, expected uint8 "
                             f"[U, {config['image_size'][0]}, {config['image_size'][1]}, 3]")
        self.image_shape = tuple(shape[1:])
        self.fd = os.open(npy_file, os.O_RDONLY)

    def images(self, rows):
        """uint8 `[len(rows), H, W, 3]`, read without mapping the file."""
        size = int(np.prod(self.image_shape))
        out = np.empty((len(rows), *self.image_shape), np.uint8)
        for n, r in enumerate(rows):
            out[n] = np.frombuffer(os.pread(self.fd, size, self.offset + int(r) * size),
                                   np.uint8).reshape(self.image_shape)
        return out

    def close(self):
        os.close(self.fd)


class ShardedSetSource(grain.sources.RandomAccessDataSource):
    """The sets of a manifest as one random-access source: elements as
    `pipeline.SetSource`'s, in split order (scan by scan, each scan's sets in order).

    expected: the settings the caller's config asks for (`settings()`), or None.
    cache_scans: scans whose metadata and open image file are kept (LRU).
    """

    def __init__(self, manifest_file, image_size, keep_aspect_ratio=False, rotation_ranges=None,
                 with_intrinsics=False, expected=None, cache_scans=64):
        manifest = load_manifest(manifest_file, expected)
        config = manifest["settings"]
        prepared = (tuple(config["image_size"]), config["keep_aspect_ratio"])
        if prepared != (prepare.image_hw(image_size), bool(keep_aspect_ratio)):
            raise ValueError(f"{manifest_file} was prepared at (H, W), keep_aspect_ratio = "
                             f"{prepared}, not {(prepare.image_hw(image_size), keep_aspect_ratio)}")
        self._config = config
        self._dir = pathlib.Path(manifest_file).parent
        self._names = [s["scan"] for s in manifest["scans"]]
        self._starts = np.cumsum([0] + [s["sets"] for s in manifest["scans"]])
        missing = [n for n in self._names if not all(
            f.is_file() for f in _scan_files(self._dir, n)[:2])]
        if missing:
            raise FileNotFoundError(f"{manifest_file}: {len(missing)} shards missing "
                                    f"(first: {missing[0]}); prepare them again")
        self._with_intrinsics = rotation_ranges is not None or with_intrinsics
        if rotation_ranges is not None:
            for k in np.unique(np.concatenate(
                    [np.reshape(s["intrinsics"], (-1, 3, 3)) for s in manifest["scans"]]), axis=0):
                rotation_lib.border_safe_zoom(k, config["image_size"], rotation_ranges)
        self._cache_scans = cache_scans
        self._open = collections.OrderedDict()
        self._lock = threading.Lock()

    has_outliers = False  # shards are made without outlier images

    def __len__(self):
        return int(self._starts[-1])

    def _shard(self, scan):
        with self._lock:
            if scan in self._open:
                self._open.move_to_end(scan)
                return self._open[scan]
        npz_file, npy_file, _ = _scan_files(self._dir, self._names[scan])
        shard = _ScanShard(npz_file, npy_file, self._config, self._with_intrinsics)
        with self._lock:
            if scan in self._open:  # another thread opened it meanwhile
                shard.close()
                return self._open[scan]
            self._open[scan] = shard
            while len(self._open) > self._cache_scans:
                self._open.popitem(last=False)[1].close()
        return shard

    def __getitem__(self, i):
        if not 0 <= i < len(self):
            raise IndexError(f"set {i} of {len(self)}")
        scan = int(np.searchsorted(self._starts, i, side="right")) - 1
        local = i - int(self._starts[scan])
        shard = self._shard(scan)
        element = {"rotations": shard.rotations[local], "outlier": shard.outlier[local],
                   "images": shard.images(shard.image_idx[local])}
        if self._with_intrinsics:
            element["intrinsics"] = shard.intrinsics[local]
        return element

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_open"], state["_lock"] = collections.OrderedDict(), None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state, _lock=threading.Lock())


def main(argv):
    del argv
    cfg = flags.FLAGS
    logging.basicConfig(level=logging.INFO)
    config = settings(cfg.dataset, cfg.root, cfg.split,
                      image_size=prepare.parse_image_size(cfg.image_size),
                      keep_aspect_ratio=cfg.keep_aspect_ratio, sets_per_scan=cfg.sets_per_scan,
                      set_size=cfg.set_size, overlap_range=(cfg.overlap_min, cfg.overlap_max),
                      seed=cfg.seed, frame_range=make_sets.parse_range(cfg.frame_range),
                      frame_step=cfg.frame_step,
                      sampling=cfg.sampling, angle_range=(cfg.angle_min, cfg.angle_max))
    start = time.perf_counter()
    result = prepare_shards(cfg.out, config, shard=cfg.shard, num_shards=cfg.num_shards,
                            num_workers=cfg.num_workers or os.cpu_count())
    print(f"shard {cfg.shard} of {cfg.num_shards}: {len(result['redone'])} scans prepared, "
          f"{len(result['done'])} already done, {len(result['skipped'])} skipped in "
          f"{time.perf_counter() - start:.1f} s; manifest: "
          f"{result['manifest'] or 'not yet (other shards are still missing)'}")


def _define_flags():
    """CLI flags, defined only when run as a script (other CLIs share names)."""
    flags.DEFINE_enum("dataset", "scannet", list(DATASETS), "Layout.")
    flags.DEFINE_string("root", None, "Dataset root.", required=True)
    flags.DEFINE_string("split", "train", "Split name (train/val/test/trainval).")
    flags.DEFINE_string("out", None, "Output folder of the shards and manifest.", required=True)
    flags.DEFINE_string("image_size", "256", "Training resolution: S (square) or HxW.")
    flags.DEFINE_bool("keep_aspect_ratio", False, "Scale and centre-crop instead of squashing.")
    make_sets.define_set_flags()
    flags.DEFINE_integer("shard", 0, "This worker's shard k (0 <= k < num_shards).")
    flags.DEFINE_integer("num_shards", 1, "Workers P sharing the scans.")
    flags.DEFINE_integer("num_workers", 0, "Processes of this worker (0 = CPUs).")


if __name__ == "__main__":
    _define_flags()
    app.run(main)
