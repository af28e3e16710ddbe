"""earnet-jax: EAR-Net absolute rotation estimation in JAX/Flax.

Importing the package (or any module of it) changes no environment variable and
starts no compiler; the CPU host settings are the entry points' (`cpu.process`).

Subpackages: `models` (EAR-Net, encoders, layer sets), `averaging` (dense and sparse
CARA), `data` (readers, set sampling, sources, the Grain pipeline), `evaluation`
(engine, setups, metrics, tables, figures, the classical baseline), `torch` (PyTorch
model and conversion), `cpu` (XLA:CPU kernels and host settings). Top level: SO(3)
`geometry`, `losses`, `training`, `inference`, `sharding`, checkpoints and run dirs.
"""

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
