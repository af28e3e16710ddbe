"""Sets sampled by viewing angle (`sampling.sample_sets_by_angle`) against brute force, and
the per-source sampling keys of a config reaching the index (`sources.prepare_data`)."""

import itertools
import math
import pathlib
import runpy

import ml_collections
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from earnet_jax import run_dir
from earnet_jax.data import make_sets, sampling, sources

TINY = pathlib.Path(__file__).resolve().parents[1] / "configs" / "tiny_test.py"


def _angle(r_i, r_j):
    """Geodesic angle of `R_ij = R_j R_i^T`, degrees, by scipy."""
    return np.degrees(Rotation.from_matrix(r_j @ r_i.T).magnitude())


def _tilted(seed, num, max_deg):
    """`[num, 3, 3]` rotations about random axes by up to `max_deg` / 2 each."""
    rng = np.random.default_rng(seed)
    axes = rng.normal(size=(num, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.radians(rng.uniform(0, max_deg / 2, (num, 1)))
    return Rotation.from_rotvec(axes * angles).as_matrix()


def test_relative_angles_match_scipy():
    r = Rotation.random(20, random_state=3).as_matrix()
    got = sampling.relative_angles(r)
    want = np.array([[_angle(a, b) for b in r] for a in r])
    np.testing.assert_allclose(got, want, atol=1e-5)
    # Roll counts: the same optical axis, 40 degrees about it.
    roll = Rotation.from_euler("z", [[0], [40]], degrees=True).as_matrix()
    assert sampling.relative_angles(roll)[0, 1] == pytest.approx(40.0)


@pytest.mark.parametrize("set_size", [3, 4])
def test_sets_by_angle_are_every_valid_set(set_size):
    """With attempts to spare, the grower returns exactly the sets whose every pair lies
    in range (brute force over all combinations), each once."""
    r = _tilted(0, 12, 60.0)
    lo, hi = 10.0, 40.0
    valid = {c for c in itertools.combinations(range(12), set_size)
             if all(lo <= _angle(r[a], r[b]) <= hi for a, b in itertools.combinations(c, 2))}
    assert 5 < len(valid) < math.comb(12, set_size)  # some, not all, combinations valid
    sets = sampling.sample_sets_by_angle(r, len(valid), set_size, (lo, hi), rng=0,
                                         max_attempts=50_000)
    rows = [tuple(row) for row in sets.tolist()]
    assert sets.shape == (len(valid), set_size) and len(set(rows)) == len(rows)
    assert set(rows) == valid and all(list(row) == sorted(row) for row in rows)
    few = sampling.sample_sets_by_angle(r, 3, set_size, (lo, hi), rng=1)
    assert few.shape == (3, set_size) and {tuple(row) for row in few.tolist()} <= valid


def test_allowed_pairs_restrict_the_sets():
    r = _tilted(0, 12, 60.0)
    allowed = np.ones((12, 12), bool)
    allowed[:, 0] = allowed[0, :] = False  # frame 0 may pair with none
    sets = sampling.sample_sets_by_angle(r, 20, 3, (10.0, 40.0), rng=0, allowed=allowed)
    assert len(sets) and not np.any(sets == 0)


def test_no_valid_set_gives_zero_rows():
    r = _tilted(1, 10, 20.0)  # every pair within 20 degrees
    empty = sampling.sample_sets_by_angle(r, 5, 3, (80.0, 90.0), rng=0)
    assert empty.shape == (0, 3) and empty.dtype == np.int64
    # Valid pairs, no valid triple: 0-1 and 1-2 are 20 degrees apart, 0-2 are 40.
    line = Rotation.from_euler("y", [[0], [20], [40]], degrees=True).as_matrix()
    assert sampling.sample_sets_by_angle(line, 5, 3, (15.0, 25.0), rng=0).shape == (0, 3)
    pairs = sampling.sample_sets_by_angle(line, 5, 2, (15.0, 25.0), rng=0)
    assert sorted(pairs.tolist()) == [[0, 1], [1, 2]]


def test_unknown_sampling_is_rejected(tiny_dataset_root, tmp_path):
    with pytest.raises(ValueError, match="unknown sampling 'angles'"):
        make_sets.build_index("scannet", tiny_dataset_root, "train", tmp_path / "x.npz",
                              sets_per_scan=1, sampling="angles")
    config = runpy.run_path(str(TINY))["get_config"]()
    config.data.train_sources = ml_collections.ConfigDict(
        dict(a=dict(dataset="synthetic", sampling="angles")))
    with pytest.raises(ValueError, match=r"data\.train_sources\.a: sampling must be"):
        sources.data_sources(config, tmp_path, "train")


def test_source_sampling_keys_reach_the_index(tiny_dataset_root, tmp_path):
    """A source with `sampling="angle"`, an angle range and a lower overlap bound of its
    own, beside one on the defaults (overlap sampling in data.overlap_range)."""
    config = runpy.run_path(str(TINY))["get_config"]()
    config.data.root = str(tiny_dataset_root)
    config.data.set_size = 3
    common = dict(dataset="synthetic", root=str(tiny_dataset_root), split="train",
                  sets_per_scan=4)
    config.data.train_sources = ml_collections.ConfigDict(dict(
        wide=dict(common, sampling="angle", angle_range=(10, 40), overlap_range=(0.3, 1.0)),
        plain=dict(common)))
    sources.prepare_data(config, tmp_path)
    wide = make_sets.load_index(run_dir.sets_file(tmp_path, "train", "wide"))
    plain = make_sets.load_index(run_dir.sets_file(tmp_path, "train", "plain"))
    assert (wide["meta"]["sampling"], plain["meta"]["sampling"]) == ("angle", "overlap")
    assert len(wide["scan"]) == len(plain["scan"]) == 4
    pairs = list(itertools.combinations(range(3), 2))
    for rot, ov in zip(wide["rotations"], wide["overlaps"], strict=True):
        for a, b in pairs:
            assert 10 <= _angle(rot[a], rot[b]) <= 40 and 0.3 <= ov[a, b] <= 1.0
    lo, hi = config.data.overlap_range
    assert all(lo <= ov[a, b] <= hi for ov in plain["overlaps"] for a, b in pairs)
    # The angle source reaches pairs the overlap range leaves out.
    assert min(ov[a, b] for ov in wide["overlaps"] for a, b in pairs) < lo
