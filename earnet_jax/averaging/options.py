"""Options of the rotation averagers, shared by the dense (`averaging`) and edge-list
(`sparse_averaging`) solvers: their names, defaults and checks, the IRLS weights of the
robust losses, and the identity fallback for non-finite solutions.

Works on NumPy arrays (the host solvers) and on JAX arrays or tracers alike.
"""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

WEIGHTINGS = ("confidence", "uniform")
ROBUST_LOSSES = (None, "l2", "cauchy", "gm", "l1/2")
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
    """

    num_iterations: int = 3
    weighting: str = "confidence"
    robust: str | None = None
    robust_alpha_deg: float = 5.0
    ridge: float = 1e-6

    def __post_init__(self):
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {WEIGHTINGS}, got {self.weighting!r}")
        check_robust(self.robust)

    @classmethod
    def from_model_config(cls, model_config, **overrides):
        """The model's own CARA: the fields present in `model_config` (a ConfigDict or
        dict; `num_iterations` is T), then `overrides`."""
        present = {k: model_config[k] for k in _FIELDS if k in model_config}
        return resolve(cls(**present), **overrides)


_FIELDS = tuple(f.name for f in dataclasses.fields(CaraOptions))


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
    a_sq = math.radians(alpha_deg) ** 2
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
