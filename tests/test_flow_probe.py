"""benchmarks/flow_probe.py's regression against numpy's least squares."""

import importlib.util
import pathlib

import numpy as np

_PATH = pathlib.Path(__file__).resolve().parent.parent / "benchmarks" / "flow_probe.py"
_spec = importlib.util.spec_from_file_location("flow_probe", _PATH)
flow_probe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(flow_probe)


def test_ridge_without_penalty_is_least_squares_and_the_penalty_shrinks():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 4)) * [1.0, 3.0, 0.1, 10.0] + [0.0, 5.0, -2.0, 1.0]
    y = x @ rng.normal(size=(4, 3)) + rng.normal(size=3) + 0.1 * rng.normal(size=(200, 3))
    design = np.c_[x, np.ones(len(x))]
    expected = design @ np.linalg.lstsq(design, y, rcond=None)[0]
    np.testing.assert_allclose(flow_probe.fit_ridge(x, y, 0.0)(x), expected, atol=1e-8)
    # A penalty shrinks the slopes, not the intercept: the mean prediction stays the mean.
    shrunk = flow_probe.fit_ridge(x, y, 10.0)(x)
    np.testing.assert_allclose(shrunk.mean(0), y.mean(0), atol=1e-8)
    assert np.abs(shrunk - y.mean(0)).sum() < np.abs(expected - y.mean(0)).sum()
