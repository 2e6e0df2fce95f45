"""`once`: compute a value into buffers that XLA cannot fuse (and so repeat) into its consumers.

XLA CPU fuses cheap producers into every consumer fusion; behind a gather that means the
gather and everything before it run once per consumer (measured: the water pass took 3× its
parts' sum). A conditional was the usual boundary (`jaxcaustics._kernels.materialized`), but
XLA turns conditionals with cheap branches into selects and fuses straight through them. A
`while` loop whose trip count (1) XLA cannot know is a boundary it keeps. Reverse mode cannot
go through a loop, so the derivative is `fn`'s own (a `custom_jvp`): `once` is differentiable
like `fn`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax


def _first_float(args):
    for leaf in jax.tree_util.tree_leaves(args):
        if jnp.issubdtype(jnp.result_type(leaf), jnp.floating) and jnp.size(leaf):
            return jnp.ravel(leaf)[0]
    raise ValueError("once needs a floating-point argument")


def _loop(fn, args):
    x = _first_float(args)
    trips = 1 + (x != x).astype(jnp.int32)  # 1 (2 for NaN): unknown to XLA
    shapes = jax.eval_shape(fn, *args)
    zeros = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
    return lax.while_loop(lambda c: c[0] < trips, lambda c: (c[0] + 1, fn(*args)), (jnp.int32(0), zeros))[1]


def once(fn, *args):
    """`fn(*args)` (a pytree of arrays), computed once into buffers; needs a floating-point
    argument. Differentiable in forward and reverse mode like `fn`."""

    @jax.custom_jvp
    def run(*args):
        return _loop(fn, args)

    @run.defjvp
    def run_jvp(primals, tangents):
        return _loop(fn, primals), jax.jvp(fn, primals, tangents)[1]

    return run(*args)
