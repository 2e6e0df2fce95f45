"""Surface normals reconstructed from a heightfield."""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp

from . import grid
import numpy as np

from ._checks import check_choice, check_square_field, concrete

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


def corner_slopes(height: jnp.ndarray):
    """Heights and slopes at the `(N+1, N+1)` cell corners of the water mesh.

    **Arguments:** `height`, `(N, N)` samples at cell centres (world units).

    **Returns:** `(h, gx, gz)`, each `(N+1, N+1)`: corner `(a, b)` sits at
    `x = -1 + b·2/N`, `z = -1 + a·2/N`; `h` is the mean of the four surrounding samples and
    `(gx, gz)` the compact second-order slopes there. The reflecting extension (edge samples
    mirrored) makes the slopes normal to the pool's edge vanish on it.
    """
    n = height.shape[-1]
    dx = grid.spacing(n)
    p = jnp.pad(height, 1, mode="edge")
    a, b, c, d = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]  # (z, x): 00, 01, 10, 11
    h = 0.25 * (a + b + c + d)
    gx = (b + d - a - c) / (2 * dx)
    gz = (c + d - a - b) / (2 * dx)
    return h, gx, gz


def normal_components(gx, gz):
    """Unit normal `(n_x, n_y, n_z)` (y up) of the surface `y = h(x, z)` with slopes
    `(gx, gz) = (∂h/∂x, ∂h/∂z)`, one array per component (shaped like `gx`)."""
    inv = 1.0 / jnp.sqrt(1.0 + gx * gx + gz * gz)
    return -gx * inv, inv * jnp.ones_like(gz), -gz * inv


def normals_from_gradient(gx, gz) -> jnp.ndarray:
    """Unit normals `(…, 3)` (y up) of the surface `y = h(x, z)` with slopes `gx, gz`."""
    return jnp.stack(normal_components(gx, gz), axis=-1)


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


def check_lit_surface(height, depth, light_dir) -> None:
    """Refuse water that the caustic maps cannot light meaningfully (concrete values only).

    - The surface must stay above the floor: `min(height) > −depth`.
    - Slopes must not overflow the heights' float type (heights such as ±1e38).
    - No self-shadowing: the sun must stand higher than the steepest slope that faces it.
      A facet whose slope towards the sun reaches the tangent of the sun's elevation faces
      away from it, and the crest in front of it shadows the water behind; the area-ratio
      method lights every facet directly, so it would create light from nothing there. By
      the mean value theorem this test (on the corner slopes) is exactly "no point of the
      mesh is shadowed by another".

    `height`: `(N, N)`; `depth`: scalar; `light_dir`: `(3,)`. `ValueError` naming the bound.
    """
    h, d = concrete(height), concrete(depth)
    l = None if light_dir is None else concrete(light_dir)
    if h is None:
        return
    h = h.astype(np.result_type(h.dtype, np.float32))
    if d is not None and np.min(h) <= -d:
        raise ValueError(
            f"height dips to {np.min(h):.4g}, at or below the floor y = -depth = {-d:.4g}: "
            "depth must exceed the deepest trough"
        )
    n = h.shape[-1]
    limit = np.sqrt(np.finfo(h.dtype).max) * grid.spacing(n) / 8
    if np.max(np.abs(h)) > limit:
        raise ValueError(
            f"height magnitude {np.max(np.abs(h)):.3g} overflows {h.dtype} slopes "
            f"(bound {limit:.3g} at N = {n})"
        )
    if l is None:
        return
    l = l / np.linalg.norm(l)
    horizontal = np.hypot(l[0], l[2])
    if horizontal == 0:
        return
    _, gx, gz = (np.asarray(a) for a in corner_slopes(h))
    # Slope towards the sun against the sun's elevation, both times `horizontal` (no overflow
    # for a nearly vertical sun).
    rise = np.max(-(l[0] * gx + l[2] * gz))
    if rise >= -l[1]:
        towards_sun, elevation = rise / horizontal, -l[1] / horizontal
        raise ValueError(
            f"light_dir {tuple(np.round(l, 6))} is too low for these waves: the sun's elevation "
            f"is {np.degrees(np.arctan(elevation)):.3g}° but the water slopes up to "
            f"{np.degrees(np.arctan(towards_sun)):.3g}° towards it, so the surface shadows "
            "itself (not modelled by the area-ratio map); raise the sun above that slope"
        )
