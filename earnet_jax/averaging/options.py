"""Options of the rotation averagers, shared by the dense (`averaging`) and edge-list
(`sparse_averaging`) solvers: their names, defaults and checks, the IRLS weights of the
robust losses, when the robust start runs, and the identity fallback for non-finite
solutions.

Works on NumPy arrays (the host solvers) and on JAX arrays or tracers alike.
"""

import dataclasses
import math
import numbers

import jax
import jax.numpy as jnp
import numpy as np

WEIGHTINGS = ("confidence", "uniform")
ROBUST_LOSSES = (None, "l2", "cauchy", "gm", "l1/2")
# The redescending losses: with them the edge-list solver starts robustly by default.
REDESCENDING_LOSSES = ("cauchy", "gm")
# The robust steps of the edge-list solver (`CaraOptions.robust_schedule`).
ROBUST_SCHEDULES = (None, "fixed", "graduated")
# The "graduated" schedule ends at this multiple of robust_alpha_deg unless
# robust_alpha_end_deg is set: after the robust start the residual filter of a wide
# GM does the outlier rejection, and inliers keep near-quadratic weights (the choice
# is measured in docs/averaging.md).
GRADUATED_ALPHA_FACTOR = 2.0
# l1/2 weights r^-1.5 are capped at r = 1e-4 rad, so that exact edges stay finite.
_L_HALF_MIN_SQ = 1e-8


@dataclasses.dataclass(frozen=True)
class CaraOptions:
    """CARA settings; frozen, so hashable and usable as a static jit argument.

    num_iterations: T, the CAO (Gauss-Newton) steps; the paper's T = 3.
    weighting: "confidence" (edge weights = confidences) or "uniform" (all 1,
        the w/o-confidence ablation); the spanning tree uses the same weights.
    robust: None, or a loss of ROBUST_LOSSES whose IRLS weights
        (`robust_weights`) multiply the edge weights, recomputed every step.
    robust_alpha_deg: scale alpha of the Cauchy and Geman-McClure losses, degrees.
    ridge: added to the Laplacian's diagonal, so the solve stays finite when
        weights vanish.
    robust_start: start the T steps from the robust start (`averaging.robust`)
        instead of the paper's CAI: the maximum spanning tree over the weights
        times the edges' cycle consistency, then up to `l1_iterations` IRLS-L1
        steps (Chatterjee & Govindu's L1 stage). None: on for the redescending
        losses ("cauchy", "gm") on an edge list (`sparse_cara`), off for the
        dense `cara` (the paper's ablations); `uses_robust_start` resolves it.
    l1_iterations: most IRLS-L1 steps of the robust start.
    l1_tol_deg: the robust start stops once the mean update norm of an L1 step
        is below this, degrees.
    l1_cost_tol: the edge-list solver's robust start (`sparse_averaging.l1_stage`)
        also stops once an L1 step lowers the L1 cost `sum_e w_e |r_e|` by less
        than this fraction of it (0: off; the dense `cara` does not use it).
    robust_schedule: the robust steps of the edge-list solver (`sparse_cara`; the
        dense `cara` always runs "fixed"): "fixed", the T steps at alpha;
        "graduated", steps with alpha shrinking from `robust_alpha_start_deg` by
        `robust_decay` per step to `graduated_alpha_end_deg()` (robust_alpha_end_deg,
        or twice robust_alpha_deg), then steps until the mean
        update is below `robust_tol_deg`, at most `robust_max_iterations` in all;
        then, with `outlier_threshold_deg`, the edges whose residual exceeds it are
        dropped and the same steps run again at alpha (COLMAP's filter).
        None: "graduated" where `sparse_cara` runs the robust start with a
        redescending loss, "fixed" otherwise (`resolved_schedule`).
    outlier_threshold_deg: the residual filter of the "graduated" schedule, degrees
        (None, the default: no filter; COLMAP uses 10).
    """

    num_iterations: int = 3
    weighting: str = "confidence"
    robust: str | None = None
    robust_alpha_deg: float = 5.0
    ridge: float = 1e-6
    robust_start: bool | None = None
    l1_iterations: int = 50
    l1_tol_deg: float = 0.05
    l1_cost_tol: float = 1e-3
    robust_schedule: str | None = None
    robust_alpha_start_deg: float = 20.0
    robust_decay: float = 0.5
    robust_max_iterations: int = 20
    robust_tol_deg: float = 0.05
    robust_alpha_end_deg: float | None = None
    outlier_threshold_deg: float | None = None

    def __post_init__(self):
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {self.weighting!r}")
        check_robust(self.robust)
        if self.robust_start not in (None, True, False):
            raise ValueError(f"robust_start must be None, True or False, got "
                             f"{self.robust_start!r}")
        if self.robust_schedule not in ROBUST_SCHEDULES:
            raise ValueError(f"robust_schedule must be one of {ROBUST_SCHEDULES}, got "
                             f"{self.robust_schedule!r}")
        for name in ("num_iterations", "l1_iterations", "robust_max_iterations"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 0:
                raise ValueError(f"{name} must be an int >= 0, got {value!r}")
        for name in ("robust_alpha_deg", "l1_tol_deg", "l1_cost_tol", "ridge",
                     "robust_alpha_start_deg", "robust_tol_deg"):
            value = getattr(self, name)
            if not (isinstance(value, numbers.Real) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.robust_alpha_deg == 0:
            raise ValueError("robust_alpha_deg must be > 0")
        if not (isinstance(self.robust_decay, numbers.Real) and 0 < self.robust_decay <= 1):
            raise ValueError(f"robust_decay must be in (0, 1], got {self.robust_decay!r}")
        for name in ("robust_alpha_end_deg", "outlier_threshold_deg"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, numbers.Real)
                                          and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be None or a finite number > 0, got {value!r}")

    def uses_robust_start(self, edge_list):
        """Whether a solver runs the robust start: `robust_start`, or where it is None,
        `edge_list` (the solver is `sparse_cara`) and a redescending robust loss."""
        if self.robust_start is not None:
            return self.robust_start
        return edge_list and self.robust in REDESCENDING_LOSSES

    def graduated_alpha_end_deg(self):
        """The final alpha of the "graduated" schedule, degrees: `robust_alpha_end_deg`,
        or where None, GRADUATED_ALPHA_FACTOR x `robust_alpha_deg` (10 deg by default)."""
        if self.robust_alpha_end_deg is not None:
            return self.robust_alpha_end_deg
        return GRADUATED_ALPHA_FACTOR * self.robust_alpha_deg

    def resolved_schedule(self, edge_list):
        """The robust steps a solver runs: "fixed" or "graduated" (`robust_schedule`;
        where None, "graduated" for `sparse_cara` (`edge_list`) with the robust start
        and a redescending loss). The dense solver passes edge_list False."""
        if not edge_list:
            return "fixed"
        if self.robust_schedule is not None:
            return self.robust_schedule if self.robust in REDESCENDING_LOSSES else "fixed"
        robust_start = self.uses_robust_start(edge_list)
        return "graduated" if robust_start and self.robust in REDESCENDING_LOSSES else "fixed"

    @classmethod
    def from_model_config(cls, model_config, **overrides):
        """The model's own CARA at inference: the fields present in `model_config` (a
        ConfigDict or dict; `num_iterations` is T), then `overrides`. A model that refits
        its pairs (`pair_fit`) with a `pair_fit_robust` loss averages them with that loss
        from the robust start, on the dense solver too (`fitted_pairs_robust`)."""
        present = {k: model_config[k] for k in _FIELDS if k in model_config}
        if model_config.get("pair_fit"):
            present.update(fitted_pairs_robust(model_config.get("pair_fit_robust")))
        return resolve(cls(**present), **overrides)


_FIELDS = tuple(f.name for f in dataclasses.fields(CaraOptions))


def fitted_pairs_robust(loss):
    """The CARA fields of fitted pairs averaged with robust `loss` (None: no fields): the
    loss, from the robust start (its cycle-consistent spanning tree and IRLS-L1 steps),
    on either solver. `benchmarks/fit_weighting.py` measured the start's worth on
    validation sets."""
    return {} if loss is None else dict(robust=loss, robust_start=True)


def resolve(options=None, **overrides):
    """`options` (None: the defaults) with `overrides` of its fields applied and checked."""
    unknown = sorted(set(overrides) - set(_FIELDS))
    if unknown:
        raise TypeError(f"unknown CARA options {unknown}; valid: {_FIELDS}")
    return dataclasses.replace(options or CaraOptions(), **overrides)


def check_robust(robust):
    """Raises ValueError listing ROBUST_LOSSES unless `robust` is one of them."""
    if robust not in ROBUST_LOSSES:
        raise ValueError(f"robust must be one of {ROBUST_LOSSES}, got {robust!r}")


def robust_weights(residual_sq, robust, alpha_deg):
    """IRLS weights `rho'(r) / r` from squared residual norms `[E]` (radians^2) -> `[E]`.

    None or l2: 1; cauchy: `1 / (1 + r^2/a^2)`; gm (Geman-McClure):
    `(a^2 / (a^2 + r^2))^2`; l1/2: `r^-1.5`, capped at r = 1e-4 rad; a =
    radians(alpha_deg). Constant factors are dropped (they do not move a weighted
    least-squares solution). Written in r^2 so that the gradient is finite at r = 0.
    """
    check_robust(robust)
    xp = jnp if isinstance(residual_sq, jax.Array) else np
    a_sq = (alpha_deg * (math.pi / 180)) ** 2  # also for traced alphas
    if robust == "cauchy":
        return 1.0 / (1.0 + residual_sq / a_sq)
    if robust == "gm":
        return (a_sq / (a_sq + residual_sq)) ** 2
    if robust == "l1/2":
        return xp.maximum(residual_sq, _L_HALF_MIN_SQ) ** -0.75
    return xp.ones_like(residual_sq)


def finite_or_identity(rotations):
    """`(rotations, finite)`: identities `[..., N, 3, 3]` in place of all of them unless
    every entry is finite, and whether it was (bool scalar)."""
    xp = jnp if isinstance(rotations, jax.Array) else np
    finite = xp.all(xp.isfinite(rotations))
    return xp.where(finite, rotations, xp.eye(3, dtype=rotations.dtype)), finite
