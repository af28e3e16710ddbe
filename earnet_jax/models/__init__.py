"""The networks: EAR-Net (`earnet`), its encoders (ResNet18 there, EfficientNet-Lite0 in
`efficientnet`), input normalisation, imported-weight trees, and the layer sets the
networks are built from (`layers`: plain Flax, or the CPU kernels of `earnet_jax.cpu`)."""
