"""Rays against the water heightfield: per-pixel first hits with the surface, without triangles.

The water surface is the bilinear interpolant of the heights `(N, N)` at the pool's cell centres
(the surface the `grid_mesh` triangles approximate), over the square of the cell centres
`|x|, |z| ≤ 1 − 1/N`. A ray's hit lies in the slab between the lowest and the highest water;
`f(t) = y(t) − h(x(t), z(t))` is evaluated at the slab's two ends, then `refine` Illinois
(regula falsi) steps close in on the root inside that bracket (the surface is nearly linear
across the thin slab, so a few steps reach float precision; where a ray crosses several crests
inside the slab, it finds one of the crossings). Normals come from the bilinear interpolant of
the heights' central-difference slopes (`jaxcaustics.surface.height_gradient`), smooth like the
rasterised mesh's interpolated vertex normals.

Speed on XLA CPU: each evaluation is one gather of a cell's four corners, packed as a row of an
`(N·N, 4)` table (a row gather of four floats costs about what one scalar gather does, four
scalar gathers four times that), with its cell computed once (`render._once`: XLA would fuse
it into each gathered value), inside a `lax.fori_loop` (unrolled steps are fused and
recomputed into one another by XLA). The cost grows with the pixels, not the triangles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxcaustics.surface import height_gradient

from ._once import once

REFINE = 3
"""Default regula falsi refinements after the bracket's two end points."""


def cell_table(field):
    """Each cell's four corner samples `(00, 01, 10, 11)` (z, x) of `field` `(N, N[, C])`, as rows
    of an `(N·N, 4[·C])` table (the last row and column repeat: they are never a cell's origin)."""
    n = field.shape[0]
    p = jnp.pad(field, [(0, 1), (0, 1)] + [(0, 0)] * (field.ndim - 2), mode="edge")
    corners = [p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]]
    return jnp.concatenate([c.reshape(n * n, -1) for c in corners], axis=-1)


def _cell(n: int, x, z):
    """Flat index of the cell below world `(x, z)` and the fractions `(a, b)` within it."""
    fx = jnp.clip((x + 1.0) * (n / 2.0) - 0.5, 0.0, n - 1.0)
    fz = jnp.clip((z + 1.0) * (n / 2.0) - 0.5, 0.0, n - 1.0)
    j = jnp.clip(jnp.floor(fx), 0, n - 2).astype(jnp.int32)
    i = jnp.clip(jnp.floor(fz), 0, n - 2).astype(jnp.int32)
    return i * n + j, fx - j, fz - i


def _lerp4(row, a, b, offset=0):
    """Bilinear blend of the corners `row[..., offset:offset + 4]` at fractions `(a, b)`."""
    f00, f01, f10, f11 = (row[..., offset + c] for c in range(4))
    top = f00 + a * (f01 - f00)
    bottom = f10 + a * (f11 - f10)
    return top + b * (bottom - top)


def surface_height(height, x, z):
    """The water surface's height at world `(x, z)` (`(…)` each): bilinear in the samples
    `height` `(N, N)`, clamped at the edges. **Returns:** `(…)`."""
    n = height.shape[0]
    k, a, b = _cell(n, x, z)
    return _lerp4(cell_table(height)[k], a, b)


def _span(o, d, lo, hi):
    """Ray parameters where `o + t·d` enters and leaves `[lo, hi]` (±inf for d = 0)."""
    safe = jnp.where(d == 0, 1.0, d)
    t0, t1 = (lo - o) / safe, (hi - o) / safe
    inside = (o >= lo) & (o <= hi)
    near = jnp.where(d == 0, jnp.where(inside, -jnp.inf, jnp.inf), jnp.minimum(t0, t1))
    far = jnp.where(d == 0, jnp.where(inside, jnp.inf, -jnp.inf), jnp.maximum(t0, t1))
    return near, far


def slab_span(origin, direction, lo, hi):
    """Where rays `(…, 3)` enter and leave the slab `lo ≤ y ≤ hi`: `(t_in, t_out)` `(…)`."""
    return _span(origin[..., 1], direction[..., 1], lo, hi)


def square_span(n: int, origin, direction):
    """Where rays `(…, 3)` enter and leave the prism over the square `|x|, |z| ≤ 1 − 1/N` of an
    `(n, n)` grid's cell centres: `(t_in, t_out)` `(…)`, `t_in ≥ 0` (`t_out ≤ t_in`: missed).
    It depends on the rays alone: a fixed camera computes it once (`intersect(..., span=)`)."""
    edge = 1.0 - 1.0 / n
    nx, fx = _span(origin[..., 0], direction[..., 0], -edge, edge)
    nz, fz = _span(origin[..., 2], direction[..., 2], -edge, edge)
    return jnp.maximum(jnp.maximum(nx, nz), 0.0), jnp.minimum(fx, fz)


def intersect(height, origin, direction, *, refine: int = REFINE, span=None):
    """First hit of rays with the water surface `height` `(N, N)` over the pool square.

    **Arguments:** `origin`, `direction` `(…, 3)` world rays (`t` is in the direction's
    units); `refine` (static): regula falsi steps after the bracket's end points; `span`: the
    rays' `square_span` if precomputed.

    **Returns:** `(t, hit)`: `(…)` ray parameter of the hit and `(…)` bool, true where the ray
    crosses the surface in front of its origin inside the square `|x|, |z| ≤ 1 − 1/N`.
    Differentiable in `height` and the rays through the refinement steps.
    """
    n = height.shape[0]
    table = cell_table(height)
    ox, oy, oz = origin[..., 0], origin[..., 1], origin[..., 2]
    dx, dy, dz = direction[..., 0], direction[..., 1], direction[..., 2]
    lo, hi = jnp.min(height), jnp.max(height)
    pad = 1e-6 + 1e-6 * (hi - lo)
    s_in, s_out = square_span(n, origin, direction) if span is None else span
    ny, fy = _span(oy, dy, lo - pad, hi + pad)
    t_in, t_out = once(lambda a, b, c, d: (jnp.maximum(a, c), jnp.minimum(b, d)), s_in, s_out, ny, fy)
    valid = t_out > t_in
    t_out = jnp.where(valid, t_out, t_in)

    def f(t):  # the cell materialised first: XLA would recompute it into every gathered value
        k, a, b = once(lambda x, z: _cell(n, x, z), ox + t * dx, oz + t * dz)
        return oy + t * dy - _lerp4(table[k], a, b)

    ends = f(jnp.stack([t_in, t_out]))
    a_f, b_f = ends[0], ends[1]
    crosses = valid & ((a_f > 0) != (b_f > 0))

    def falsi(a_t, a_f, b_t, b_f):
        denom = a_f - b_f
        t = a_t + (b_t - a_t) * a_f / jnp.where(denom != 0, denom, 1.0)
        return jnp.clip(jnp.where(denom != 0, t, a_t), jnp.minimum(a_t, b_t), jnp.maximum(a_t, b_t))

    def step(_, c):  # Illinois: halve the value kept at an end point that stays twice
        a_t, a_f, b_t, b_f, side = c
        t = falsi(a_t, a_f, b_t, b_f)
        ft = f(t)
        same_b = (ft > 0) == (b_f > 0)
        a_half = jnp.where(same_b & (side == -1), 0.5 * a_f, a_f)
        b_half = jnp.where(~same_b & (side == 1), 0.5 * b_f, b_f)
        return (jnp.where(same_b, a_t, t), jnp.where(same_b, a_half, ft),
                jnp.where(same_b, t, b_t), jnp.where(same_b, ft, b_half), jnp.where(same_b, jnp.int32(-1), jnp.int32(1)))

    side = jnp.zeros(t_in.shape, jnp.int32)  # −1: b was replaced last, +1: a
    a_t, a_f, b_t, b_f, _ = jax.lax.fori_loop(0, refine, step, (t_in, a_f, t_out, b_f, side))
    return falsi(a_t, a_f, b_t, b_f), crosses


def slope_table(height):
    """The cell table (`cell_table`) of the heights' central-difference slopes: `(N·N, 8)`,
    the four corners' `∂h/∂x` then their `∂h/∂z`."""
    gx, gz = height_gradient(height)
    return jnp.concatenate([cell_table(gx), cell_table(gz)], axis=-1)


def surface_normal(slopes, n: int, x, z):
    """Unit normals `(…, 3)` (y up) at world `(x, z)` from `slope_table` rows of an `(n, n)`
    grid: the bilinear interpolant of the samples' slopes, `(−∂h/∂x, 1, −∂h/∂z)` normalised."""
    k, a, b = once(lambda x, z: _cell(n, x, z), x, z)
    row = slopes[k]
    gx, gz = _lerp4(row, a, b, 0), _lerp4(row, a, b, 4)
    inv = jax.lax.rsqrt(1.0 + gx * gx + gz * gz)
    return jnp.stack([-gx * inv, inv, -gz * inv], axis=-1)
