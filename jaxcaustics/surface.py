"""Surface normals reconstructed from a heightfield."""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp

from . import grid
from ._checks import check_choice, check_square_field

NormalMethod = Literal["central", "forward"]


def height_gradient(height: jnp.ndarray, method: NormalMethod = "central", spacing=None):
    """`(∂h/∂x, ∂h/∂z)` at the samples, each `(N, N)`, dimensionless (world/world).

    - `"central"`: `(h[j+1] − h[j−1]) / 2dx`, second order; at the edges the reflecting
      (clamped) extension is used, which gives the zero normal slope of a mirrored field.
    - `"forward"`: `(h[j+1] − h[j]) / dx`, first order: the paper's triangle through
      `h(u, v)`, `h(u + dx, v)`, `h(u, v + dy)`.
    """
    n = height.shape[-1]
    dx = grid.spacing(n) if spacing is None else spacing
    p = jnp.pad(height, 1, mode="edge")
    if method == "central":
        gx = (p[1:-1, 2:] - p[1:-1, :-2]) / (2 * dx)
        gz = (p[2:, 1:-1] - p[:-2, 1:-1]) / (2 * dx)
    else:
        gx = (p[1:-1, 2:] - height) / dx
        gz = (p[2:, 1:-1] - height) / dx
    return gx, gz


def normals_from_gradient(gx, gz) -> jnp.ndarray:
    """Unit normals `(…, 3)` (y up) of the surface `y = h(x, z)` with slopes `gx, gz`."""
    n = jnp.stack([-gx, jnp.ones_like(gx), -gz], axis=-1)
    return n / jnp.sqrt(1.0 + gx * gx + gz * gz)[..., None]


@jax.jit(static_argnames=("method",))
def _normals(height, method, spacing):
    return normals_from_gradient(*height_gradient(height, method, spacing))


def normals(height: jnp.ndarray, method: NormalMethod = "central", spacing=None) -> jnp.ndarray:
    """Unit surface normals of a heightfield, y up.

    **Arguments:**

    - `height`: `(N, N)` heights, world units (row `i` along z, column `j` along x).
    - `method`: `"central"` (default; second order, measured ~N× more accurate on smooth
      surfaces) or `"forward"` (the paper's triangle, first order).
    - `spacing`: sample spacing in world units; default `2/N` (the pool).

    **Returns:** `(N, N, 3)` unit normals `(n_x, n_y, n_z)` with `n_y > 0`.
    """
    check_square_field("height", height)
    check_choice("method", method, ("central", "forward"))
    dx = grid.spacing(height.shape[0]) if spacing is None else spacing
    return _normals(jnp.asarray(height), method, jnp.asarray(dx, jnp.asarray(height).dtype))
