"""Sharded data preparation (earnet_jax.data.shards) against the whole-index path
(make_sets.build_index + prepare.prepare): the same sets and images, from 1 or 2
jax.distributed processes, after a SIGKILL and a rerun, with unreadable scans skipped,
and the same training batches with an exact resume."""

import json
import os
import pathlib
import runpy
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from absl import flags
from test_distributed import TINY, _launch

from earnet_jax.data import make_sets, pipeline, prepare, shards, sources, synthetic

NUM_SCANS = 40
IMAGE_SIZE = (24, 32)
# Cheap scans: 64x48 colour, depth at 160x120 (the benchmark uses ScanNet's 640x480).
GENERATE = dict(num_frames=24, size=(64, 48), depth_size=(160, 120), seed=5)
SETS = dict(sets_per_scan=3, frame_step=1, overlap_range=(0.3, 0.9))


def _settings(root, **changes):
    return shards.settings("synthetic", root, "train", image_size=IMAGE_SIZE,
                           **dict(SETS, **changes))


@pytest.fixture(scope="module")
def scans_root(tmp_path_factory):
    """NUM_SCANS cheap synthetic scans, all of them in the train split."""
    root = tmp_path_factory.mktemp("scans")
    synthetic.generate_dataset(root, num_scans=NUM_SCANS, num_workers=2, **GENERATE)
    names = [synthetic.scan_name(k) for k in range(NUM_SCANS)]
    (root / "scannetv2_train.txt").write_text("".join(f"{n}\n" for n in names))
    return root


@pytest.fixture(scope="module")
def whole(scans_root, tmp_path_factory):
    """Today's path: one index of every scan, prepared into one array."""
    out = tmp_path_factory.mktemp("whole")
    index = make_sets.build_index("synthetic", scans_root, "train", out / "sets.npz", **SETS)
    return prepare.prepare(index, out, IMAGE_SIZE)


@pytest.fixture(scope="module")
def sharded(scans_root, tmp_path_factory):
    """The sharded path, one process with 2 workers."""
    out = tmp_path_factory.mktemp("sharded")
    result = shards.prepare_shards(out, _settings(scans_root), num_workers=2)
    assert len(result["redone"]) == NUM_SCANS and not result["skipped"]
    return result["manifest"]


def _shard_arrays(out_dir):
    """`{scan: (arrays of its .npz, images of its .npy)}` of a shards folder."""
    found = {}
    for npz in sorted((pathlib.Path(out_dir) / "scans").glob("*.npz")):
        with np.load(npz) as z:
            arrays = {k: z[k] for k in z.files if k != "meta"}
        found[npz.stem] = (arrays, np.load(npz.with_suffix(".npy")))
    return found


def _assert_same_shards(a, b):
    assert a.keys() == b.keys()
    for name in a:
        (arrays_a, images_a), (arrays_b, images_b) = a[name], b[name]
        assert arrays_a.keys() == arrays_b.keys()
        for key in arrays_a:
            np.testing.assert_array_equal(arrays_a[key], arrays_b[key], err_msg=f"{name} {key}")
        np.testing.assert_array_equal(images_a, images_b, err_msg=name)


def test_shards_hold_the_whole_index_sets_and_images(whole, sharded):
    reference = make_sets.load_index(whole)
    manifest = shards.load_manifest(sharded)
    assert manifest["num_sets"] == len(reference["scan"]) > NUM_SCANS
    assert [s["scan"] for s in manifest["scans"]] == [synthetic.scan_name(k)
                                                      for k in range(NUM_SCANS)]
    # The index arrays of every set, scan by scan in split order, bit for bit.
    found = _shard_arrays(sharded.parent)
    for key in ("scan", "frame_ids", "image_paths", "rotations", "intrinsics", "overlaps",
                "angles", "outlier"):
        joined = np.concatenate([found[s["scan"]][0][key] for s in manifest["scans"]])
        np.testing.assert_array_equal(joined, reference[key], err_msg=key)
    # And the same elements through both sources (images: the same decoded pixels).
    ref_source = pipeline.SetSource(whole, IMAGE_SIZE)
    shard_source = shards.ShardedSetSource(sharded, IMAGE_SIZE)
    assert len(shard_source) == len(ref_source)
    for i in range(len(ref_source)):
        a, b = ref_source[i], shard_source[i]
        assert a.keys() == b.keys()
        for key in a:
            assert a[key].dtype == b[key].dtype
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"set {i} {key}")


def test_training_batches_from_shards_equal_and_resume(whole, sharded):
    kwargs = dict(image_size=IMAGE_SIZE, batch_size=4, seed=3, train=True, read_threads=2,
                  prefetch_batches=2, rotation_augment=dict(yaw_deg=5.0, pitch_deg=0.0,
                                                            roll_deg=0.0, probability=0.5))

    def batches(index, n, state=None):
        it = iter(pipeline.make_dataset(index, **kwargs))
        if state is not None:
            it.set_state(state)
        return [next(it) for _ in range(n)], it.get_state()

    reference, _ = batches(whole, 6)
    first, state = batches(sharded, 3)
    resumed, _ = batches(sharded, 3, json.loads(json.dumps(state)))
    for a, b in zip(reference, first + resumed, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def test_killed_preparation_redoes_only_unfinished_scans(scans_root, sharded, tmp_path):
    out = tmp_path / "killed"
    config = _settings(scans_root)
    proc = subprocess.Popen(
        [sys.executable, "-m", "earnet_jax.data.shards", "--dataset=synthetic",
         f"--root={scans_root}", "--split=train", f"--out={out}",
         f"--image_size={IMAGE_SIZE[0]}x{IMAGE_SIZE[1]}",
         f"--sets_per_scan={SETS['sets_per_scan']}",
         f"--overlap_min={SETS['overlap_range'][0]}", f"--overlap_max={SETS['overlap_range'][1]}",
         "--num_workers=1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while len(list((out / "scans").glob("*.npz"))) < 5 and time.monotonic() < deadline:
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    finished = {p.stem for p in (out / "scans").glob("*.npz")}
    assert 5 <= len(finished) < NUM_SCANS and not (out / shards.MANIFEST).exists()
    result = shards.prepare_shards(out, config)
    assert set(result["done"]) == finished
    assert set(result["redone"]) == {synthetic.scan_name(k) for k in range(NUM_SCANS)} - finished
    assert not list((out / "scans").glob(".*.tmp"))  # the killed run's partial files went
    _assert_same_shards(_shard_arrays(out), _shard_arrays(sharded.parent))
    assert json.loads(result["manifest"].read_text()) == json.loads(sharded.read_text())
    # A rerun finds everything done; other settings are refused by name.
    assert shards.prepare_shards(out, config)["redone"] == []
    with pytest.raises(ValueError, match="differing: sets_per_scan"):
        shards.load_manifest(result["manifest"], _settings(scans_root, sets_per_scan=4))


def test_unreadable_scans_are_named_and_skipped(tmp_path, caplog):
    root = tmp_path / "scans"
    synthetic.generate_dataset(root, num_scans=4, num_workers=1, **GENERATE)
    names = [synthetic.scan_name(k) for k in range(4)]
    (root / "scannetv2_train.txt").write_text("".join(f"{n}\n" for n in names))
    scans = root / "scans"
    # No intrinsics; a depth map cut in its middle (its end, which the reader's cheap
    # check looks at, is kept, so only decoding finds it); a depth map cut at its end
    # (that frame is skipped and counted; its scan stays).
    (scans / names[0] / "intrinsic" / "intrinsic_depth.txt").unlink()
    depth = scans / names[1] / "depth" / "5.png"
    data = depth.read_bytes()
    depth.write_bytes(data[:len(data) // 3] + data[-64:])
    cut = scans / names[2] / "depth" / "7.png"
    cut.write_bytes(cut.read_bytes()[:100])
    with caplog.at_level("WARNING"):
        result = shards.prepare_shards(tmp_path / "out", _settings(root))
    assert set(result["skipped"]) == {names[0], names[1]}
    assert "intrinsic" in result["skipped"][names[0]]
    assert "depth" in result["skipped"][names[1]]
    manifest = shards.load_manifest(result["manifest"])
    assert set(manifest["skipped_scans"]) == {names[0], names[1]}
    assert manifest["skipped_frames"] == {names[2]: {"truncated_file": 1}}
    assert [s["scan"] for s in manifest["scans"]] == names[2:]
    assert all(s["sets"] > 0 for s in manifest["scans"])
    for name in names[:2]:
        assert any(name in r.getMessage() for r in caplog.records)


def distributed_worker(root, workdir, *argv):
    """One process of the 2-process preparation: train.py's `prepare_data`."""
    flags.FLAGS(sys.argv[:1], known_only=True)
    from earnet_jax import sharding

    kwargs = dict(a.removeprefix("--config.").split("=", 1) for a in argv)
    sharding.initialize_distributed(True, kwargs["coordinator_address"],
                                    int(kwargs["num_processes"]), int(kwargs["process_id"]))
    config = runpy.run_path(str(TINY))["get_config"]()
    config.data.update(root=root, image_size=IMAGE_SIZE, set_size=7, shards=True, shard_workers=1,
                       train_sets_per_scan=SETS["sets_per_scan"], test_sets_per_scan=1,
                       overlap_range=SETS["overlap_range"])
    sources.prepare_data(config, workdir)
    manifest = sources.prepared_index(config, workdir, "train")
    assert sources.num_sets(config, workdir, "train", None) > 0
    print(f"manifest {manifest}", file=sys.stderr)


def test_two_distributed_processes_prepare_like_one(scans_root, sharded, tmp_path,
                                                    subprocess_env):
    # The reference ran under this process's XLA flags (the rotations' projection runs in
    # JAX), not the subprocesses' cheaper compiler level.
    env = dict(subprocess_env, XLA_FLAGS=os.environ.get("XLA_FLAGS", ""))
    errs = _launch([__file__, "distributed_worker", scans_root, tmp_path / "w"], env, 2, 1)
    manifest = pathlib.Path(errs[0].rsplit("manifest ", 1)[1].split()[0])
    assert "shard 0 of 2" in errs[0]
    _assert_same_shards(_shard_arrays(manifest.parent), _shard_arrays(sharded.parent))
    assert shards.load_manifest(manifest)["scans"] == shards.load_manifest(sharded)["scans"]


if __name__ == "__main__":
    globals()[sys.argv[1]](*sys.argv[2:])


def test_training_takes_shards_made_by_the_command_and_refuses_other_settings(
        tiny_dataset_root, tmp_path):
    """`data.shards_dir`: shards the standalone command made with the config's settings are
    read as they are (not prepared again); a manifest of other settings is refused."""
    config = runpy.run_path(str(TINY))["get_config"]()
    config.data.update(root=str(tiny_dataset_root), shards=True,
                       shards_dir=str(tmp_path / "shards"))
    data = config.data
    made = dict(dataset="synthetic", root=tiny_dataset_root, split="train",
                image_size=data.image_size, set_size=data.set_size,
                sets_per_scan=data.train_sets_per_scan)  # what the CLI's flags give
    result = shards.prepare_shards(tmp_path / "shards" / "synthetic", shards.settings(**made))
    manifest = result["manifest"]
    stamp = manifest.stat().st_mtime_ns
    sources.prepare_data(config, tmp_path / "w")
    assert sources.prepared_index(config, tmp_path / "w", "train") == manifest
    assert manifest.stat().st_mtime_ns == stamp
    config.data.train_sets_per_scan += 1
    with pytest.raises(ValueError, match="differing: sets_per_scan"):
        sources.prepare_data(config, tmp_path / "w2")
