"""CARA options shared by the solvers: checks, robust weights, fallback, model config."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from earnet_jax import view_pairs as pairs
from earnet_jax.averaging import dense as averaging
from earnet_jax.averaging import options as averaging_options
from earnet_jax.averaging import sparse as sparse_averaging
from earnet_jax.averaging.options import CaraOptions
from earnet_jax.models import earnet as model_lib


def test_bad_names_raise_listing_the_valid_ones():
    rel, conf = jnp.tile(jnp.eye(3), (3, 1, 1)), jnp.ones(3)
    i, j = pairs.pair_indices(3)
    solvers = (lambda **kw: averaging.cara(rel, conf, **kw),
               lambda **kw: sparse_averaging.sparse_cara(i, j, rel, conf, 3, **kw))
    for solve in solvers:
        with pytest.raises(ValueError, match=r"robust must be one of \(None, 'l2', 'cauchy', "
                                             r"'gm', 'l1/2'\), got 'huber'"):
            solve(robust="huber")
        with pytest.raises(ValueError, match=r"weighting must be one of \('confidence', "
                                             r"'uniform'\), got 'oracle'"):
            solve(weighting="oracle")
        with pytest.raises(TypeError, match=r"unknown CARA options \['alpha_deg'\].*"
                                            r"robust_alpha_deg"):
            solve(alpha_deg=5.0)
    with pytest.raises(ValueError, match="robust must be one of"):
        sparse_averaging.classical_robust_averaging_edges(i, j, rel, conf, 3, robust="huber")


@pytest.mark.parametrize("field, value, message", [
    ("robust_start", "yes", "robust_start must be None, True or False, got 'yes'"),
    ("l1_iterations", -1, "l1_iterations must be an int >= 0, got -1"),
    ("l1_iterations", 2.5, "l1_iterations must be an int >= 0, got 2.5"),
    ("num_iterations", True, "num_iterations must be an int >= 0, got True"),
    ("l1_tol_deg", float("nan"), "l1_tol_deg must be a finite number >= 0, got nan"),
    ("ridge", -1e-6, "ridge must be a finite number >= 0"),
    ("robust_alpha_deg", 0.0, "robust_alpha_deg must be > 0"),
])
def test_bad_values_raise(field, value, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        CaraOptions(**{field: value})
    with pytest.raises(ValueError, match="must be"):
        averaging.cara(jnp.tile(jnp.eye(3), (3, 1, 1)), jnp.ones(3), **{field: value})


def test_where_the_robust_start_runs():
    """Default: edge lists with a redescending loss only; explicit values everywhere."""
    for robust in (None, "l2", "l1/2", "cauchy", "gm"):
        default = CaraOptions(robust=robust)
        assert default.uses_robust_start(True) == (robust in ("cauchy", "gm"))
        assert not default.uses_robust_start(False)
        for start in (True, False):
            options = CaraOptions(robust=robust, robust_start=start)
            assert options.uses_robust_start(True) == options.uses_robust_start(False) == start
    assert CaraOptions.from_model_config(dict(robust="gm")).uses_robust_start(True)


def _rho(robust, r, a):
    """The robust losses themselves (up to scale), for the IRLS weights `rho'(r) / r`."""
    if robust == "l2":
        return r**2
    if robust == "cauchy":
        return jnp.log1p(r**2 / a**2)
    if robust == "gm":
        return r**2 / (a**2 + r**2)
    return jnp.sqrt(r)  # l1/2


@pytest.mark.parametrize("robust", ["l2", "cauchy", "gm", "l1/2"])
def test_robust_weights_are_the_losses_irls_weights(robust):
    r = np.radians(np.array([0.1, 1.0, 5.0, 30.0, 120.0]))
    with jax.enable_x64(True):
        a = np.radians(5.0)
        expected = np.array([jax.grad(lambda x: _rho(robust, x, a))(x) / x for x in r])
        got_jax = averaging_options.robust_weights(jnp.asarray(r**2), robust, 5.0)
    got = averaging_options.robust_weights(r**2, robust, 5.0)
    assert isinstance(got, np.ndarray) and got.dtype == np.float64  # host solvers stay NumPy
    np.testing.assert_allclose(got_jax, got, rtol=1e-12)
    # Equal up to the dropped constant factor; exactly 1 at r = 0 where finite.
    np.testing.assert_allclose(got / expected, got[0] / expected[0], rtol=1e-9)
    if robust != "l1/2":
        assert averaging_options.robust_weights(np.zeros(1), robust, 5.0)[0] == 1.0
    assert np.isfinite(averaging_options.robust_weights(np.zeros(1), robust, 5.0)).all()


def test_finite_or_identity():
    good = Rotation.random(4, random_state=0).as_matrix()
    bad = good.copy()
    bad[2, 0, 0] = np.nan
    for xp in (np, jnp):
        rot, finite = averaging_options.finite_or_identity(xp.asarray(good))
        assert bool(finite)
        np.testing.assert_array_equal(rot, xp.asarray(good))
        rot, finite = averaging_options.finite_or_identity(xp.asarray(bad))
        assert not bool(finite)
        np.testing.assert_array_equal(rot, np.broadcast_to(np.eye(3), good.shape))


def test_options_from_model_config():
    cfg = model_lib.default_model_config()
    assert CaraOptions.from_model_config(cfg) == CaraOptions(num_iterations=3)
    cfg.num_iterations = 7
    assert CaraOptions.from_model_config(cfg, robust="gm") == CaraOptions(7, robust="gm")
    assert CaraOptions.from_model_config(dict(num_iterations=2, weighting="uniform",
                                              widths=(8,))) == CaraOptions(2, "uniform")
    with pytest.raises(ValueError, match="weighting must be one of"):
        CaraOptions.from_model_config(dict(weighting="l2"))
    assert hash(CaraOptions(2)) == hash(CaraOptions(2))  # a static jit argument


def test_fitted_pairs_average_with_their_own_robust_loss():
    """`pair_fit_robust` is the robust loss of the model's CARA where the pairs are fitted
    (an inference config, and the module at inference), from the robust start; training's
    averaging, its validation and the row name keep `robust`, the loss trained through."""
    from earnet_jax.evaluation import engine

    cfg = model_lib.default_model_config()
    cfg.update(encoder="efficientnet_lite0", pair_fit_robust="gm")
    assert CaraOptions.from_model_config(cfg).robust is None  # no fit: the trained loss
    cfg.pair_fit = "epipolar"
    # From the robust start on both solvers (the dense one's default is the paper's CAI).
    fitted = CaraOptions(num_iterations=3, robust="gm", robust_start=True)
    assert CaraOptions.from_model_config(cfg) == fitted
    assert CaraOptions.from_model_config(cfg, robust="cauchy").robust == "cauchy"
    assert engine.model_row_name(cfg) == "EAR-Net"
    net = model_lib.build_model(cfg)
    assert net.cara_options(train=False) == fitted
    assert net.cara_options(train=True) == CaraOptions(num_iterations=3)
    # Training's test rows average as the predictor does, its validation as trained.
    from earnet_jax import training

    assert training.eval_methods(cfg)["model"].options == fitted
    assert training.validation_methods(cfg)["model"].options == CaraOptions(num_iterations=3)


def test_every_robust_loss_means_the_same_to_dense_and_sparse():
    """One option set: both solvers of a complete graph agree for each loss, weighting and
    start (the robust start's trees may differ; its L1 steps run to convergence: the
    sparse solver's cost rule off)."""
    n = 5
    rng = np.random.default_rng(0)
    gt = Rotation.random(n, random_state=rng).as_matrix()
    i, j = pairs.pair_indices(n)
    noise = Rotation.from_rotvec(rng.normal(0, np.radians(4.0), (len(i), 3))).as_matrix()
    with jax.enable_x64(True):
        rel = jnp.asarray(noise @ gt[j] @ np.swapaxes(gt[i], -1, -2))
        conf = jnp.asarray(rng.uniform(0.1, 1.0, len(i)))
        for robust, weighting, start, atol in (("l2", "uniform", False, 1e-6),
                                               ("cauchy", "confidence", False, 1e-6),
                                               ("l1/2", "confidence", False, 1e-6),
                                               ("gm", "uniform", True, 1e-5)):
            # The dense solver runs the fixed T steps only; so does the sparse one here.
            options = CaraOptions(num_iterations=3, weighting=weighting, robust=robust,
                                  robust_start=start, l1_iterations=200, l1_tol_deg=1e-7,
                                  l1_cost_tol=0.0, robust_schedule="fixed")
            dense = averaging.cara(rel, conf, options)
            sparse = sparse_averaging.sparse_cara(i, j, rel, conf, n, options, cg_tol=1e-12)
            assert bool(dense.ok) and bool(sparse.ok)
            s = np.asarray(sparse.rotations)
            d = np.asarray(dense.rotations)
            np.testing.assert_allclose(s @ (s[0].T @ d[0]), d, atol=atol)
