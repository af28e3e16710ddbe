"""Figures are written, and the confidence binning matches a plain numpy reference."""

import jax
import numpy as np

from earnet_jax import geometry
from earnet_jax.evaluation import figures


def _reference_bins(conf, err, num_bins):
    """Per-bin mean / median / count by explicit masks."""
    mean, median, count = [], [], []
    for k in range(num_bins):
        lo, hi = k / num_bins, (k + 1) / num_bins
        mask = (conf >= lo) & ((conf < hi) | ((k == num_bins - 1) & (conf == 1.0)))
        count.append(mask.sum())
        mean.append(err[mask].mean() if mask.any() else np.nan)
        median.append(np.median(err[mask]) if mask.any() else np.nan)
    return np.array(mean), np.array(median), np.array(count)


def test_confidence_bins_match_numpy_reference():
    rng = np.random.default_rng(0)
    conf = np.concatenate([rng.uniform(0, 0.6, 500), [0.0, 1.0, 0.05, 0.95]])  # bins > 0.6 empty
    err = rng.gamma(2.0, 5.0, conf.size) * (1.5 - conf)
    stats = figures.confidence_bins(conf, err, 20)
    mean, median, count = _reference_bins(conf, err, 20)
    np.testing.assert_array_equal(stats["count"], count)
    np.testing.assert_allclose(stats["mean"], mean, equal_nan=True)
    np.testing.assert_allclose(stats["median"], median, equal_nan=True)
    assert stats["count"].sum() == conf.size
    assert np.isnan(stats["mean"][15])  # an empty bin stays NaN, not 0
    np.testing.assert_allclose(stats["edges"], np.linspace(0, 1, 21))


def test_confidence_bins_drop_non_finite():
    stats = figures.confidence_bins([0.1, 0.1, 0.5], [1.0, np.nan, 3.0], 10)
    assert stats["count"].sum() == 2
    assert stats["mean"][1] == 1.0


def test_all_figures_are_written(tmp_path):
    rng = np.random.default_rng(1)
    conf = rng.uniform(0, 1, 200)
    err = rng.gamma(2.0, 3.0, 200)
    stats = figures.plot_error_vs_confidence(conf, err, tmp_path / "conf.png")
    assert stats["count"].sum() == 200

    n = 7
    c = rng.uniform(0, 1, (n, n))
    figures.plot_set_matrices(c + c.T, 10 * (c + c.T), tmp_path / "set.png", outliers=[5, 6])

    key = jax.random.PRNGKey(0)
    gt = np.asarray(geometry.random_rotations(key, (40,)), np.float64)
    pred = gt @ np.asarray(geometry.exp_so3(np.array([0.3, 0.0, 0.1], np.float32)))  # gauge offset
    centers = np.cumsum(rng.normal(size=(40, 3)), 0)
    figures.plot_frustums(pred, gt, centers, tmp_path / "frustums3d.png", every=2,
                          text="mean 0.0 / median 0.0")
    figures.plot_frustums(pred, gt, centers, tmp_path / "frustums2d.png", top_down=True)

    ks = [0, 2, 4]
    summary = [dict(mean=m, median=m / 2) for m in (1.0, 2.0, 3.0)]
    figures.plot_corruption_curves(ks, {"full": summary, "w/o confidence": summary[::-1]},
                                   tmp_path / "corrupt.png")
    for name in ("conf", "set", "frustums3d", "frustums2d", "corrupt"):
        path = tmp_path / f"{name}.png"
        assert path.stat().st_size > 1000, name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_frustum_geometry():
    """Apex at the centre, base centre along the optical axis (third row of R)."""
    rot = np.asarray(geometry.exp_so3(np.array([0.2, -0.4, 0.9], np.float32)), np.float64)[None]
    center = np.array([[1.0, 2.0, 3.0]])
    lines = figures.frustum_lines(rot, center, scale=2.0)
    assert lines.shape == (1, 8, 2, 3)
    np.testing.assert_allclose(lines[0, :4, 0], np.repeat(center, 4, 0))
    base_center = lines[0, :4, 1].mean(0)
    np.testing.assert_allclose(base_center, center[0] + 2.0 * rot[0, 2], atol=1e-12)
