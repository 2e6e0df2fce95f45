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


_DN_WINDOWS = lax.ScatterDimensionNumbers(
    update_window_dims=(0, 1), inserted_window_dims=(), scatter_dims_to_operand_dims=(0, 1)
)


def scatter_add_windows(resolution: int, i0, j0, windows):
    """Add `(taps, taps)` windows into an `(R, R)` map at their top-left pixels `(i0, j0)`.

    **Arguments:** static `resolution` R; `i0, j0`, int32 window origins (any shape `S`);
    `windows`, `(taps, taps) + S` (row, column first: the cells' arrays stay contiguous, so
    that derivatives reduce over the window pixels by elementwise adds). Where `taps ≤ R` the
    origins must lie in `[0, R − taps]` (every window on the map; `footprint._axes` clamps
    them so): the windows go straight into the map. Otherwise (tiny maps) any origins are
    allowed: windows wholly off the map are dropped, and the caller must zero the window pixels
    past the map's edge.

    **Returns:** the `(R, R)` map, from one scatter of whole windows: on XLA CPU about twice as
    fast as `taps²` flat scatter-adds into a map that does not fit the cache, whose cost grows
    with the map's size at a fixed number of cells (measured at 512² → 1536²). Scattering into
    the map itself rather than into one padded by `taps` and cropped saves a pass over the map.
    """
    taps = windows.shape[0]
    r = resolution
    updates = windows.reshape(taps, taps, -1)
    if taps <= r:
        start = jnp.stack([i0, j0], -1)
        return lax.scatter_add(
            jnp.zeros((r, r), windows.dtype), start.reshape(-1, 2), updates, _DN_WINDOWS,
            indices_are_sorted=False, unique_indices=False,
            mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS,
        )
    pad = r + 2 * taps
    start = jnp.stack([jnp.clip(i0, -taps, r) + taps, jnp.clip(j0, -taps, r) + taps], -1)
    image = lax.scatter_add(
        jnp.zeros((pad, pad), windows.dtype), start.reshape(-1, 2), updates, _DN_WINDOWS,
        indices_are_sorted=False, unique_indices=False,
        mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS,
    )
    return image[taps:taps + r, taps:taps + r]


def scatter_add_taps(resolution: int, i0, j0, windows):
    """`scatter_add_windows` as `taps²` flat scatter-adds, one per window pixel, each of
    contiguous `S`-shaped values: where the windows are computed by heavy elementwise code,
    this keeps that code vectorised over the cells (XLA CPU would otherwise transpose it into
    the window scatter's cell-major layout)."""
    taps = windows.shape[0]
    r = resolution
    image = jnp.zeros((r * r,), windows.dtype)
    for di in range(taps):
        for dj in range(taps):
            index = jnp.clip(i0 + di, 0, r - 1) * r + jnp.clip(j0 + dj, 0, r - 1)
            image = scatter_add(image, index, windows[di, dj])
    return image.reshape(r, r)
