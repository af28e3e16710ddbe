"""A fusion barrier for training activations on XLA:CPU (the CPU layer set's `barrier`).

For a convolution's kernel gradient XLA:CPU transposes the convolution's input to
batch-last layout, and fuses the input's producers (BatchNorm, residual add, ReLU,
often of two blocks) into that transposing loop, which then recomputes them with
strided reads. `lax.optimization_barrier` does not stop it (XLA:CPU removes it before
fusion); the output of a conditional cannot be fused, so the consumers read the
stored activation. `python benchmarks/layers.py` and `benchmarks/step_ablation.py`
("no barrier") measure it.

Both branches return `x`, so the barrier never changes a value. The predicate is
computed from a replicated `token` (a BatchNorm scale, which XLA cannot fold):
under a data-parallel mesh every device evaluates it on its own copy, without a
collective, and a NaN in `x` changes nothing.
"""

import jax

# Below this many elements (4 MB of float32) the recomputed reads stay in cache and the
# conditional's fixed cost wins (benchmarks/step_ablation.py --shape=synthetic, variant
# "barrier all sizes").
MIN_ELEMENTS = 1 << 20


def barrier(x, token):
    """`x` as a stored array that later fusions read instead of recomputing, for at
    least `MIN_ELEMENTS` elements; otherwise `x` itself. `token`: a replicated array
    whose first element sets the (always equivalent) branch."""
    if x.size < MIN_ELEMENTS:
        return x
    first = token.reshape(-1)[0]
    # The branches differ only in form (x * 1 is x, NaN included) so that XLA keeps them.
    return jax.lax.cond(first == first, lambda x: x, lambda x: x * 1, x)
