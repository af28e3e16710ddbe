"""earnet-jax: EAR-Net absolute rotation estimation in JAX/Flax."""
