"""Small helpers shared by the caustic kernels (`caustics`, `footprint`, `_splat`).

- `materialized`: compute values once into buffers that later kernels read. XLA CPU
  duplicates cheap elementwise producers into every consumer fusion (and drops
  `optimization_barrier`); the copies may round differently (FMA), so a pixel index floored in
  one copy can disagree with weights computed in another. A conditional is a boundary XLA does
  not fuse across.
- `scatter_add`: a flat scatter-add with in-bounds indices (callers guarantee them).
- `cell_corners` / `cell_mean` / `cell_area`: the cells of an `(N+1, N+1)` corner lattice.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

_DN = lax.ScatterDimensionNumbers(
    update_window_dims=(), inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0,)
)


def materialized(fn, predicate, *args):
    """`fn(*args)`, computed once into buffers (see the module docstring).

    `predicate` is a traced boolean, true for valid input and never a constant XLA could fold;
    where it is false (invalid input) the result is NaN (zeros for integers).
    """
    shapes = jax.eval_shape(fn, *args)

    def fallback(*_):
        def fill(s):
            return jnp.full(s.shape, jnp.nan if jnp.issubdtype(s.dtype, jnp.floating) else 0, s.dtype)

        return jax.tree.map(fill, shapes)

    return lax.cond(predicate, fn, fallback, *args)


def scatter_add(image, index, values):
    """`image.ravel().at[index].add(values)` for flat, in-bounds `index` (any shape)."""
    return lax.scatter_add(
        image, index.reshape(-1, 1), values.reshape(-1), _DN,
        indices_are_sorted=False, unique_indices=False,
        mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS,
    )


def cell_corners(c):
    """Each cell's corners 00, 01, 10, 11 (z, x) of `(N+1, N+1)` corner values: four `(N, N)`."""
    return c[:-1, :-1], c[:-1, 1:], c[1:, :-1], c[1:, 1:]


def cell_mean(c):
    """The mean of each cell's four corner values, `(N, N)`."""
    c00, c01, c10, c11 = cell_corners(c)
    return 0.25 * (c00 + c01 + c10 + c11)


def cell_area(x, z):
    """Signed area of each cell's quad (corners 00, 01, 11, 10) of `(N+1, N+1)` corner
    positions `(x, z)`, `(N, N)` (half the cross product of the diagonals; positive for a grid
    with x along columns and z along rows)."""
    x00, x01, x10, x11 = cell_corners(x)
    z00, z01, z10, z11 = cell_corners(z)
    return 0.5 * ((x11 - x00) * (z10 - z01) - (x10 - x01) * (z11 - z00))
