"""Grain pipeline: shapes, determinism, exact resume, eval pass, pairs, workers."""

import numpy as np
import pytest

from earnet_jax.data import make_sets, pipeline, prepare, synthetic


@pytest.fixture(scope="module")
def index_file(tmp_path_factory):
    root = tmp_path_factory.mktemp("pipeline")
    synthetic.generate_dataset(root, num_scans=3, num_frames=60, size=(64, 48), seed=7,
                               num_workers=1)
    return make_sets.build_index("scannet", root, "train", root / "sets.npz", sets_per_scan=5,
                                 overlap_range=(0.3, 0.9), seed=0)


@pytest.fixture(scope="module")
def prepared(index_file, tmp_path_factory):
    return prepare.prepare(index_file, tmp_path_factory.mktemp("prepared"), 32)


def _take(it, n):
    return [next(it) for _ in range(n)]


def test_batches_shapes_and_ground_truth(prepared, index_file):
    it = iter(pipeline.make_dataset(prepared, image_size=32, batch_size=3, seed=0, train=True))
    batch = next(it)
    assert batch["images"].shape == (3, 7, 32, 32, 3) and batch["images"].dtype == np.float32
    assert batch["rotations"].shape == (3, 7, 3, 3) and batch["rotations"].dtype == np.float32
    assert set(batch) == {"images", "rotations"}
    index = make_sets.load_index(index_file)
    gt = index["rotations"].astype(np.float32).reshape(-1, 9)
    for r in batch["rotations"].reshape(-1, 9):  # every rotation comes from the index
        assert np.min(np.abs(gt - r).max(-1)) == 0


def test_deterministic_and_resumes_exactly(prepared):
    make = lambda: pipeline.make_dataset(prepared, image_size=32, batch_size=2, seed=1,  # noqa: E731
                                         train=True)
    it = iter(make())
    _take(it, 3)
    state = it.get_state()
    expected = _take(it, 4)
    again = _take(iter(make()), 7)[3:]
    resumed_it = iter(make())
    resumed_it.set_state(state)
    resumed = _take(resumed_it, 4)
    for a, b, c in zip(expected, again, resumed, strict=True):
        np.testing.assert_array_equal(a["images"], b["images"])
        np.testing.assert_array_equal(a["images"], c["images"])
        np.testing.assert_array_equal(a["rotations"], c["rotations"])
    other = next(iter(pipeline.make_dataset(prepared, image_size=32, batch_size=2, seed=2,
                                            train=True)))
    assert not np.array_equal(other["images"], expected[0]["images"])


def test_eval_single_pass_in_order_keeps_remainder(prepared, index_file):
    index = make_sets.load_index(index_file)
    ds = pipeline.make_dataset(prepared, image_size=32, batch_size=4, seed=0, train=False)
    batches = list(ds)
    assert [len(b["rotations"]) for b in batches] == [4, 4, 2]
    rotations = np.concatenate([b["rotations"] for b in batches])
    np.testing.assert_array_equal(rotations, index["rotations"].astype(np.float32))
    # Raw index (decode on the fly) gives the same images as the prepared one.
    raw = next(iter(pipeline.make_dataset(index_file, image_size=32, batch_size=4, seed=0,
                                          train=False)))
    np.testing.assert_allclose(raw["images"], batches[0]["images"], atol=1e-6)


def test_pairs_and_workers(prepared):
    kw = dict(image_size=32, batch_size=2, seed=4, train=True, images_per_example=2)
    serial = _take(iter(pipeline.make_dataset(prepared, **kw)), 3)
    assert serial[0]["images"].shape == (2, 2, 32, 32, 3)
    parallel = _take(iter(pipeline.make_dataset(prepared, num_workers=1, **kw)), 3)
    for a, b in zip(serial, parallel, strict=True):
        np.testing.assert_array_equal(a["images"], b["images"])
        np.testing.assert_array_equal(a["rotations"], b["rotations"])
