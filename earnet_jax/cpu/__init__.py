"""The CPU layer set and process settings: XLA:CPU-specific implementations of the
model's layers (direct and Winograd convolutions, strided-convolution and BatchNorm
backward passes, max pooling, depthwise shifts, the fusion barrier) and the host
tuning the entry points apply (`process`). Chosen through `earnet_jax.models.layers`;
every kernel matches plain Flax / lax to rounding."""
