"""Keep XLA from fusing an activation's producers into its consumers.

For a convolution's kernel gradient XLA:CPU transposes the convolution's input
to batch-last layout. XLA fuses the input's producers (BatchNorm, residual add,
ReLU, often of two blocks) into that transposing loop, which then recomputes
them with strided reads: 0.25 s for one `[40, 64, 64, 64]` input, against
0.03 s for the plain transpose of a stored array. `lax.optimization_barrier`
does not help (XLA:CPU removes it before fusion); the output of a conditional
cannot be fused, so the consumers read the stored activation.
"""

import jax
import jax.numpy as jnp

# Below this many elements (4 MB of float32) the recomputed reads stay in cache and the
# conditional's fixed cost wins: at the synthetic config's shapes (at most 256k
# elements) materialising every block made the pretraining step 1.25x slower
# (benchmarks/step_ablation.py --shape=synthetic --rounds=40; 1.17x in an earlier run).
MIN_ELEMENTS = 1 << 20


def materialize(x):
    """`x` as a stored array that later fusions read instead of recomputing, on the CPU
    backend and for at least `MIN_ELEMENTS` elements; otherwise `x` itself (other
    backends' fusions do not have this problem).

    The predicate (x's first element is not NaN) is one XLA cannot fold. When it
    is NaN the result is all NaN; in this network a NaN reaches every output
    through the next BatchNorm's statistics anyway, and training skips the step.
    """
    if jax.default_backend() != "cpu" or x.size < MIN_ELEMENTS:
        return x
    first = x[(0,) * x.ndim]
    return jax.lax.cond(first == first, lambda x: x, lambda x: jnp.full_like(x, jnp.nan), x)
