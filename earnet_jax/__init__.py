"""earnet-jax: EAR-Net absolute rotation estimation in JAX/Flax."""

import importlib

# Inference entry points, imported on first use so that `import earnet_jax`
# stays cheap for the submodules (data pipeline, geometry) that do not need them.
_LAZY = {
    "Prediction": "earnet_jax.inference",
    "load_predictor": "earnet_jax.inference",
    "make_predict_fn": "earnet_jax.inference",
    "predict_scene": "earnet_jax.inference",
}

__all__ = list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'earnet_jax' has no attribute {name!r}")
