"""Rotation-averaging metrics: per-camera errors after gauge alignment, and their summary.

Protocol (paper Sec. 4): error of camera i is the angle of `R^_i^T R_i S*`
with `S*` the chordal alignment of the whole set (`geometry.align_rotations`),
in degrees. A summary reports mean, median, Acc@10deg and NS/NT.
"""

import jax.numpy as jnp
import numpy as np

from earnet_jax import geometry


def rotation_errors_deg(pred, gt):
    """Per-camera error in degrees after gauge alignment. `[..., N, 3, 3] x 2 -> [..., N]`."""
    return jnp.degrees(geometry.aligned_errors(pred, gt))


class ErrorAccumulator:
    """Collects per-camera errors of image sets and summarises them.

    A set fails when its `ok` flag is False or any of its errors is not
    finite. Failed sets count in NT (total) but not in NS (successful), and
    their errors are excluded from mean / median / Acc@10deg, which are over
    the cameras of successful sets only (NaN when there are none).
    """

    def __init__(self, threshold_deg=10.0):
        self.threshold_deg = threshold_deg
        self._errors = []
        self._num_sets = 0
        self._num_ok = 0

    def add(self, errors, ok):
        """errors: `[B, N]` degrees; ok: `[B]` bool."""
        errors = np.asarray(errors, np.float64)
        ok = np.asarray(ok, bool).reshape(errors.shape[0])
        good = ok & np.all(np.isfinite(errors), -1)
        self._errors.append(errors[good].ravel())
        self._num_sets += errors.shape[0]
        self._num_ok += int(good.sum())

    def summary(self):
        """dict(mean, median, acc10 (fraction in [0, 1]), ns, nt)."""
        errors = np.concatenate(self._errors) if self._errors else np.zeros(0)
        empty = errors.size == 0
        return dict(
            mean=float("nan") if empty else float(errors.mean()),
            median=float("nan") if empty else float(np.median(errors)),
            acc10=float("nan") if empty else float(np.mean(errors < self.threshold_deg)),
            ns=self._num_ok,
            nt=self._num_sets,
        )
