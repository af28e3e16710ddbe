"""earnet-jax: EAR-Net absolute rotation estimation in JAX/Flax."""

import importlib
import os

# XLA:CPU hands convolutions and matmuls to YNNPACK fusions by default. On the CPU
# measured here XLA's own kernels are faster (benchmarks/training.py: paper-shape
# pretraining step 8.1 -> 5.6 s; inference 1.4x), so importing earnet_jax turns the
# fusions off unless XLA_FLAGS already sets them. XLA reads the flags when JAX creates
# its CPU backend (at the first computation), so import earnet_jax before computing.
_YNN_FUSIONS_FLAG = "--xla_cpu_experimental_ynn_fusion_type"
if _YNN_FUSIONS_FLAG not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {_YNN_FUSIONS_FLAG}=".strip()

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
