"""Datasets: readers (ScanNet, 7-Scenes, DTU, synthetic), overlap-based set
sampling, and the Grain input pipeline.

Modules are imported explicitly (`from earnet_jax.data import pipeline`) so
that light tools (the synthetic generator's worker processes) do not pull in
JAX.
"""
