"""benchmarks/match_fit.py's matches and fits against closed forms and scipy rotations."""

import importlib.util
import pathlib

import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from earnet_jax.models import match_rotation

_PATH = pathlib.Path(__file__).resolve().parent.parent / "benchmarks" / "match_fit.py"
_spec = importlib.util.spec_from_file_location("match_fit", _PATH)
match_fit = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(match_fit)

K = np.array([[160.0, 0.0, 79.5], [0.0, 160.0, 59.5], [0.0, 0.0, 1.0]])


def test_mutual_matches_find_a_sub_cell_shift_of_a_quadratic_peak():
    # Correlation of first-map cell (a, b) with second-map cell (c, d): a bowl whose top
    # sits at (a + 0.3, b - 0.2): parabolas through three samples find it exactly.
    h, w, shift = 6, 8, np.array([0.3, -0.2])
    a, b, c, d = np.meshgrid(*(np.arange(n) for n in (h, w, h, w)), indexing="ij")
    q = -((c - a - shift[0]) ** 2 + (d - b - shift[1]) ** 2)[None].astype(np.float64)
    cells, mutual = match_rotation.mutual_matches(jnp.asarray(q.reshape(1, h * w, h * w)), w)
    first = match_fit.pixels(match_rotation.cell_grid(h, w), (h, w), (120, 160))
    second, mutual = match_fit.pixels(cells, (h, w), (120, 160)), np.asarray(mutual)
    stride = np.array([160 / w, 120 / h])  # pixels per cell, (x, y)
    inside = np.zeros((h, w), bool)
    inside[1:-1, 1:-1] = True  # the parabola needs a neighbour on both sides
    inside = inside.ravel()
    np.testing.assert_allclose(second[0, inside] - first[inside],
                               np.broadcast_to(shift[::-1] * stride, (inside.sum(), 2)),
                               atol=1e-3)  # float32 matches
    assert mutual[0, inside].all()


def _pixels(points, rotation, translation):
    cam = points @ rotation.T + translation
    pix = cam @ K.T
    return pix[:, :2] / pix[:, 2:]


def test_refit_and_essential_recover_a_known_rotation():
    rng = np.random.default_rng(0)
    true = Rotation.from_euler("YXZ", [7.0, -4.0, 3.0], degrees=True).as_matrix()
    points = np.c_[rng.uniform(-2, 2, (200, 2)), rng.uniform(3, 8, 200)]
    first = _pixels(points, np.eye(3), np.zeros(3))
    # Rotation only: every match obeys R exactly, except a quarter moved at random.
    second = _pixels(points, true, np.zeros(3))
    outliers = rng.random(200) < 0.25
    second[outliers] += rng.uniform(-40, 40, (outliers.sum(), 2))
    start = Rotation.from_rotvec(np.radians(5.0) * np.array([0.6, 0.8, 0.0])).as_matrix() @ true
    mutual = np.ones((1, 200), bool)
    refined = match_fit.refined_rotations(K[None], first, second[None], mutual, start[None],
                                          scale=0.005, iterations=20)
    angle = Rotation.from_matrix(refined[0] @ true.T).magnitude()
    assert np.degrees(angle) < 0.05
    # With a translation the rotation-only fit is biased, the five-point solve is not.
    moved = _pixels(points, true, np.array([0.4, 0.1, 0.2]))
    essential = match_fit.essential_rotations(K[None], first, moved[None], mutual,
                                              np.eye(3)[None])
    assert np.degrees(Rotation.from_matrix(essential[0] @ true.T).magnitude()) < 0.1
    biased = match_fit.refined_rotations(K[None], first, moved[None], mutual, true[None],
                                         scale=0.005)
    assert np.degrees(Rotation.from_matrix(biased[0] @ true.T).magnitude()) > 1.0
    # Too few mutual matches: the fallback is kept.
    few = np.zeros((1, 200), bool)
    few[0, :match_fit.MIN_MATCHES - 1] = True
    kept = match_fit.essential_rotations(K[None], first, moved[None], few, start[None])
    np.testing.assert_array_equal(kept[0], start)
