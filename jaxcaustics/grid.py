"""The pool grid: cell-centre sample positions over the square x, z ∈ [-1, 1].

Sample `(i, j)` of an `(N, N)` field sits at `x = -1 + (j + 0.5)·2/N`, `z = -1 + (i + 0.5)·2/N`
(row `i` along z, column `j` along x), in world units.
"""

from __future__ import annotations

import jax.numpy as jnp

from ._checks import check_grid_size

POOL_HALF_SIZE = 1.0
"""Half the side of the pool square, world units."""


def spacing(n: int) -> float:
    """Grid spacing `2/N` of an `(N, N)` field over the pool, world units (`n` an integer)."""
    return 2.0 * POOL_HALF_SIZE / check_grid_size("n", n, minimum=1)


def cell_centers(n: int, dtype=jnp.float32) -> jnp.ndarray:
    """Cell-centre coordinates, shape `(N,)`: `-1 + (k + 0.5)·2/N`, world units."""
    n = check_grid_size("n", n, minimum=1)
    return -POOL_HALF_SIZE + (jnp.arange(n, dtype=dtype) + 0.5) * spacing(n)


def mesh(n: int, dtype=jnp.float32) -> tuple[jnp.ndarray, jnp.ndarray]:
    """World `(x, z)` of every sample, each of shape `(N, N)` (`x` varies along columns)."""
    c = cell_centers(n, dtype)
    z, x = jnp.meshgrid(c, c, indexing="ij")
    return x, z
