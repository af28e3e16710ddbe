"""Grain pipeline: shapes, determinism, exact resume, eval pass, pairs, workers, read-ahead,
mixtures, aspect-ratio-keeping preparation."""

import time

import cv2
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
    assert batch["images"].shape == (3, 7, 32, 32, 3) and batch["images"].dtype == np.uint8
    assert batch["rotations"].shape == (3, 7, 3, 3) and batch["rotations"].dtype == np.float32
    assert set(batch) == {"images", "rotations", "jitter"}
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


@pytest.mark.parametrize("read_threads, prefetch_batches", [(2, 3), (0, 0)])
def test_reads_at_most_prefetch_batches_ahead(prepared, monkeypatch, read_threads,
                                              prefetch_batches):
    """The sets read while the consumer waits are bounded by the read-ahead settings,
    and the stream is the same as with no read-ahead (Grain's defaults would read up
    to 500 batches ahead)."""
    reads = []
    original = pipeline.SetSource.__getitem__
    monkeypatch.setattr(pipeline.SetSource, "__getitem__",
                        lambda self, i: reads.append(i) or original(self, i))
    batch_size = 2
    it = iter(pipeline.make_dataset(prepared, image_size=32, batch_size=batch_size, seed=3,
                                    train=True, read_threads=read_threads,
                                    prefetch_batches=prefetch_batches))
    first = next(it)
    time.sleep(0.5)  # let the read-ahead threads run as far as they may
    ahead = len(reads) / batch_size - 1  # batches read beyond the consumed one
    if read_threads and prefetch_batches:  # the buffer, plus one batch per thread in flight
        assert 1 <= ahead <= prefetch_batches + read_threads
    else:
        assert ahead == 0
    serial = next(iter(pipeline.make_dataset(prepared, image_size=32, batch_size=batch_size,
                                             seed=3, train=True, read_threads=0,
                                             prefetch_batches=0)))
    np.testing.assert_array_equal(first["images"], serial["images"])
    with pytest.raises(ValueError, match="read_threads"):
        pipeline.make_dataset(prepared, image_size=32, batch_size=2, seed=0, train=True,
                              read_threads=-1)


@pytest.fixture(scope="module")
def other_prepared(tmp_path_factory):
    """A second dataset (other scans, so its rotations differ from the first's)."""
    root = tmp_path_factory.mktemp("pipeline_other")
    synthetic.generate_dataset(root, num_scans=2, num_frames=40, size=(64, 48), seed=8,
                               num_workers=1)
    index = make_sets.build_index("scannet", root, "train", root / "sets.npz", sets_per_scan=4,
                                  overlap_range=(0.3, 0.9), seed=0)
    return prepare.prepare(index, root / "prepared", 32)


def _source_of(batch, rotation_sets):
    """Which index each set of a batch comes from, by its exact ground-truth rotations."""
    found = []
    for rotations in batch["rotations"]:
        hits = [k for k, sets in enumerate(rotation_sets)
                if np.any(np.all(sets == rotations[None], axis=(1, 2, 3)))]
        assert len(hits) == 1
        found.append(hits[0])
    return found


def test_weighted_mixture_proportions_and_resume(prepared, other_prepared):
    sets = [make_sets.load_index(f)["rotations"].astype(np.float32)
            for f in (prepared, other_prepared)]
    make = lambda: pipeline.make_dataset(  # noqa: E731
        [prepared, other_prepared], weights=[3.0, 1.0], image_size=32, batch_size=4, seed=0,
        train=True)
    batches = _take(iter(make()), 100)
    origin = np.concatenate([_source_of(b, sets) for b in batches])
    assert abs(np.mean(origin == 0) - 0.75) < 0.05, np.mean(origin == 0)
    it = iter(make())
    _take(it, 5)
    state = it.get_state()
    resumed = iter(make())
    resumed.set_state(state)
    for a, b in zip(_take(it, 3), _take(resumed, 3), strict=True):
        np.testing.assert_array_equal(a["images"], b["images"])
        np.testing.assert_array_equal(a["rotations"], b["rotations"])


def test_mixture_misuse_is_rejected(prepared, other_prepared):
    with pytest.raises(ValueError, match="2 indexes"):
        pipeline.make_dataset([prepared, other_prepared], weights=[1.0], image_size=32,
                              batch_size=2, seed=0, train=True)
    with pytest.raises(ValueError, match="for training"):
        pipeline.make_dataset([prepared, other_prepared], image_size=32, batch_size=2, seed=0,
                              train=False)
    with pytest.raises(ValueError, match="prepared at"):
        pipeline.make_dataset(prepared, image_size=(32, 48), batch_size=2, seed=0, train=False)


def test_prepare_keeps_aspect_ratio(index_file, tmp_path):
    prepared_file = prepare.prepare(index_file, tmp_path, (24, 24), keep_aspect_ratio=True)
    batch = next(iter(pipeline.make_dataset(prepared_file, image_size=(24, 24), batch_size=1,
                                            seed=0, train=False, keep_aspect_ratio=True)))
    path = make_sets.load_index(index_file)["image_paths"][0, 0]
    rgb = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)  # 48x64
    expected = cv2.resize(rgb, (32, 24), interpolation=cv2.INTER_AREA)[:, 4:28]
    np.testing.assert_array_equal(batch["images"][0, 0], expected)


def test_jitter_factors_follow_the_set_not_the_batch_layout(prepared):
    """Train batches carry per-set jitter factors drawn from the element's own RNG: the same
    global stream split into other batch sizes carries the same factors, in range."""
    def factors(batch_size, num_batches):
        it = iter(pipeline.make_dataset(prepared, image_size=32, batch_size=batch_size, seed=4,
                                        train=True))
        return np.concatenate([next(it)["jitter"] for _ in range(num_batches)])

    a, b = factors(2, 6), factors(4, 3)
    assert a.shape == (12, 3) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert np.all(np.abs(a - 1) <= 0.25) and len(np.unique(a[:, 0])) == 12
    plain = next(iter(pipeline.make_dataset(prepared, image_size=32, batch_size=2, seed=4,
                                            train=True, augment=False)))
    assert "jitter" not in plain
    evaluation = next(iter(pipeline.make_dataset(prepared, image_size=32, batch_size=2, seed=4,
                                                 train=False)))
    assert "jitter" not in evaluation


@pytest.mark.parametrize("images_per_example", [2, None])
def test_random_image_order_keeps_each_image_with_its_label(prepared, images_per_example):
    """random_order: pairs come in both orders and whole sets permuted, each image still
    beside its own rotation (looked up in the index-order eval pass); without it the
    images keep their set's order."""
    eval_sets = list(pipeline.make_dataset(prepared, image_size=32, batch_size=4, seed=0,
                                           train=False))
    images = np.concatenate([b["images"] for b in eval_sets])  # [S, N, 32, 32, 3]
    rotations = np.concatenate([b["rotations"] for b in eval_sets])
    where = {}  # rotation -> {set: position}; sets share frames
    for s, rs in enumerate(rotations):
        for k, r in enumerate(rs):
            where.setdefault(r.tobytes(), {})[s] = k
    for random_order in (False, True):
        it = iter(pipeline.make_dataset(prepared, image_size=32, batch_size=4, seed=3,
                                        train=True, images_per_example=images_per_example,
                                        random_order=random_order))
        orders = []
        for batch in _take(it, 10):
            for ims, rs in zip(batch["images"], batch["rotations"], strict=True):
                found = [where[r.tobytes()] for r in rs]
                s = min(set.intersection(*(set(f) for f in found)))  # a set holding all
                for image, f in zip(ims, found, strict=True):
                    np.testing.assert_array_equal(image, images[s, f[s]])
                orders.append([f[s] for f in found])
        in_order = sum(o == sorted(o) for o in orders)  # of 40 examples
        if not random_order:
            assert in_order == 40
        else:  # a pair is in order half the time, a set of 7 in 1 of 5040
            assert (10 < in_order < 30) if images_per_example == 2 else in_order < 3


class _ReadsIntrinsics:
    """A model that "fits" (`pair_fit`) and returns as each pair's confidence its first
    image's fx in the K the engine gave it, plus 1000 times its fy in the head's K
    (`head_intrinsics`, where given)."""

    pair_fit = "epipolar"
    match_intrinsics = True

    def __init__(self):
        self.shapes = None  # (head's images, fit's images) shapes, as traced

    def apply(self, variables, images, train, use_averaging, intrinsics, fit_images=None,
              head_intrinsics=None):
        import jax.numpy as jnp

        from earnet_jax.view_pairs import pair_indices

        self.shapes = images.shape, None if fit_images is None else fit_images.shape

        i, _ = pair_indices(images.shape[1])
        conf = jnp.zeros(images.shape[:1] + i.shape) if intrinsics is None else \
            intrinsics[:, i, 0, 0]
        if head_intrinsics is not None:
            conf = conf + 1000 * head_intrinsics[:, i, 1, 1]
        rel = jnp.broadcast_to(jnp.eye(3), conf.shape + (3, 3))
        return type("Out", (), dict(relative_rotations=rel, confidences=conf))


def test_evaluation_batches_carry_each_images_intrinsics(prepared, index_file):
    """With `intrinsics=True` evaluation batches hold each image's K moved from the image
    file's 64x48 grid to the prepared 32x32 one (pixel edges on pixel edges: x' + 0.5 =
    (x + 0.5) s), and the evaluation engine hands them to a model with `pair_fit` (with a
    `head_input`, the batch's images as the fit's and resized for the head, their K moved
    to the head's grid for its match base); training batches hold them only when asked
    (`model.match_intrinsics`)."""
    from earnet_jax.evaluation import engine
    from earnet_jax.models import earnet as model_lib

    index = make_sets.load_index(index_file)
    batch = next(iter(pipeline.make_dataset(prepared, image_size=32, batch_size=3, seed=0,
                                            train=False, intrinsics=True)))
    sx, sy = 32 / 64, 32 / 48
    moved = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
    np.testing.assert_allclose(batch["intrinsics"], moved @ index["intrinsics"][:3], rtol=1e-6)
    for intrinsics in (False, True):
        train = next(iter(pipeline.make_dataset(prepared, image_size=32, batch_size=3, seed=0,
                                                train=True, intrinsics=intrinsics)))
        assert ("intrinsics" in train) == intrinsics
    cameras = np.unique(moved @ index["intrinsics"].reshape(-1, 3, 3), axis=0)
    for k in train["intrinsics"].reshape(-1, 3, 3):  # the shuffled sets' own cameras
        assert np.abs(cameras - k).max((1, 2)).min() < 1e-5
    methods = {"EAR-Net": engine.variant_method("EAR-Net", model_lib.default_model_config())}
    i, _ = np.triu_indices(batch["images"].shape[1], 1)
    for head_input in (None, ((16, 24), False)):  # batches at the fit's own size
        model = _ReadsIntrinsics()
        _, extras = engine.evaluate_sets(engine.Predictor(model, head_input=head_input), {},
                                         [batch], methods, with_extras=True)
        # Without a head_input the model reads `intrinsics` on the images' own grid; with
        # one, the head's K is moved 32x32 -> 16x24 (squashed): fy' = fy 16 / 32.
        head_fy = 0 if head_input is None else batch["intrinsics"][:, i, 1, 1] * 16 / 32
        np.testing.assert_allclose(extras["confidences"],
                                   (batch["intrinsics"][:, i, 0, 0] + 1000 * head_fy).ravel(),
                                   rtol=1e-6)
        shape = batch["images"].shape
        assert model.shapes == ((shape, None) if head_input is None else
                                ((*shape[:2], 16, 24, 3), shape))
