"""Exact triangle footprints: each refracted water cell deposited as its two triangles, with
the exact area of overlap against every pixel box.

A water cell, refracted onto the floor, becomes the quadrilateral of its four corners' hits. It
is split along its 00–11 diagonal into two triangles, `(00, 01, 11)` and `(00, 11, 10)`; each
carries the flux that enters through the matching triangle of the water cell and spreads it
uniformly over its own refracted triangle. The density on a floor triangle is therefore
old area / new area of that triangle, exact for a piecewise-linear map, and a pixel receives
`Σ flux · area(triangle ∩ pixel) / area(triangle)` over the triangles that reach it:

- the overlap of a triangle with a pixel box is computed exactly (up to rounding), by Green's
  theorem: `area(T ∩ B) = −∮_∂T 1[x ∈ column] · clip(z − row, 0, 1) dx`, one closed-form
  integral of a clipped linear function per edge, column and row (`triangle_coverage`);
- the integral is signed, so an inverted triangle (a fold) has negative overlaps and a
  negative area: their ratio, hence its deposit, is positive, and folds add up;
- flat water tiles the floor with exact triangles: the map is exactly 1 for any `N` and `R`;
- each cell writes a fixed `taps × taps` window of pixels, placed at its quadrilateral's
  bounding box; a quadrilateral wider than `taps − 1` pixels (strongly diverging light, where
  the intensity is low) is shrunk about its centroid to that width, conserving its flux;
- a triangle smaller than `MIN_AREA` pixel² (a degenerate fold) deposits its flux over a
  right triangle of that area at its centroid: finite, and its flux conserved;
- what lands past the floor's edge is lost exactly (pixels outside the map are masked).

The per-cell data that decides where a window lies (its origin, as integers, and the corner
positions relative to it) is materialised once inside a `lax.cond` (`_kernels.materialized`),
so that every copy XLA makes of the overlaps reads the same bits. The overlaps of all window
pixels then feed one scatter of whole windows (`_kernels.scatter_add_taps`).

Differentiation goes through a `custom_jvp`: the tangent of a pixel's coverage is the motion of
the triangle's boundary inside the pixel (Reynolds' transport theorem: per edge, the moments
`∫(1 − t) dt`, `∫ t dt` of the edge's part in the pixel times the normal motion of its two
ends), linear in the corner tangents, so reverse mode is a gather of the cotangent map and
elementwise products, not the transpose of the clipping arithmetic.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ._kernels import cell_corners, materialized, scatter_add_taps

MIN_AREA = 1e-4
"""Smallest triangle area deposited by its exact shape, in pixel² (a smaller one is replaced
by a right triangle of this area with the same centroid)."""



def _columns(xa, za, xb, zb, k):
    """The segment `a → b` clipped to columns `k`: `(za_k, zb_k, scale, flat_width)`, the
    heights at the clipped ends, `width / (zb_k − za_k)` and the width where that is 0."""
    dx = xb - xa
    vertical = dx == 0
    slope = jnp.where(vertical, 0.0, (zb - za) / jnp.where(vertical, 1.0, dx))
    xa_k = jnp.clip(xa, k, k + 1.0)
    xb_k = jnp.clip(xb, k, k + 1.0)
    width = xb_k - xa_k
    za_k = za + (xa_k - xa) * slope
    zb_k = zb + (xb_k - xb) * slope
    dz = zb_k - za_k
    flat = dz == 0
    scale = jnp.where(flat, 0.0, width / jnp.where(flat, 1.0, dz))
    return za_k, zb_k, scale, jnp.where(flat, width, 0.0)


def _rows(columns, l):
    """`∫ clip(z − l, 0, 1) dx` along each column's piece (`_columns`), for rows `l`."""
    za_k, zb_k, scale, flat_width = columns
    # ∫ clip(u, 0, 1) du = [clip(u)² / 2 + max(u − 1, 0)], written in absolute z so that the
    # differences are exact where both ends lie in the row (they then equal dz exactly).
    ca = jnp.clip(za_k, l, l + 1.0)
    cb = jnp.clip(zb_k, l, l + 1.0)
    ma = jnp.maximum(za_k, l + 1.0)
    mb = jnp.maximum(zb_k, l + 1.0)
    return scale * ((cb - ca) * (0.5 * (ca + cb) - l) + (mb - ma)) + flat_width * (ca - l)


def _edge(xa, za, xb, zb, k, l):
    """`∫ 1[x ∈ [k, k+1]] · clip(z − l, 0, 1) dx` along the segment `a → b` (signed by the
    direction in x), for columns `k` and rows `l` broadcast against the vertex arrays.

    The segment is clipped to the column first (exact where an end lies inside it), then the
    clipped linear function is integrated in closed form; horizontal pieces take the limit.
    """
    return _rows(_columns(xa, za, xb, zb, k), l)


def _grid(taps: int, ndim: int, dtype):
    """Row and column indices `l, k` shaped to broadcast as `(taps, taps, …)`."""
    r = jnp.arange(taps, dtype=dtype)
    tail = (1,) * ndim
    return r.reshape((taps, 1) + tail), r.reshape((1, taps) + tail)


def triangle_coverage(x, z, taps: int):
    """Signed area of each triangle's overlap with the pixels of a `taps × taps` window.

    **Arguments:** `x, z`, `(3, …)` vertex coordinates in window units: window pixel `(l, k)`
    (row `l`, column `k`) is the box `[k, k + 1] × [l, l + 1]`; any size, position or shape
    (slivers, triangles larger than the window or partly outside it).

    **Returns:** `(taps, taps, …)` overlap areas (window row, column first), positive for
    counter-clockwise triangles in `(x, z)` (x to the right, z up), negative for clockwise ones.
    """
    l, k = _grid(taps, jnp.ndim(x) - 1, x.dtype)
    total = 0.0
    for a, b in ((0, 1), (1, 2), (2, 0)):
        total = total + _edge(x[a], z[a], x[b], z[b], k, l)
    return -total


def _cross(ax, az, bx, bz):
    return ax * bz - az * bx


def triangle_areas(x00, x01, x10, x11, z00, z01, z10, z11):
    """Signed areas of each cell's triangles `(00, 01, 11)` and `(00, 11, 10)`, `(2, …)`
    (positive for an unfolded cell with x along columns and z along rows)."""
    a1 = 0.5 * _cross(x01 - x00, z01 - z00, x11 - x00, z11 - z00)
    a2 = 0.5 * _cross(x11 - x00, z11 - z00, x10 - x00, z10 - z00)
    return jnp.stack([a1, a2])


_SLACK = 0.05
"""Pixels kept free in each window (a replaced degenerate triangle may stick out of the cell)."""


def _shrunk(px, pz, taps: int):
    """Each cell's corners `(xs, zs)` (00, 01, 10, 11), shrunk about their centroid where
    the quadrilateral is wider than `taps − 1 − _SLACK` pixels along x or z."""
    xs, zs = cell_corners(px), cell_corners(pz)
    cx, cz = sum(xs) * 0.25, sum(zs) * 0.25
    lo_x, hi_x = functools.reduce(jnp.minimum, xs), functools.reduce(jnp.maximum, xs)
    lo_z, hi_z = functools.reduce(jnp.minimum, zs), functools.reduce(jnp.maximum, zs)
    extent = jnp.maximum(hi_x - lo_x, hi_z - lo_z)
    fit = taps - 1.0 - _SLACK
    wide = extent > fit
    shrink = fit / jnp.where(wide, extent, 1.0)
    xs = [jnp.where(wide, cx + shrink * (x - cx), x) for x in xs]
    zs = [jnp.where(wide, cz + shrink * (z - cz), z) for z in zs]
    return xs, zs


def _triangles_of(xs, zs):
    """Each cell's triangles `(00, 01, 11)` and `(00, 11, 10)` as `((x0, x1, x2), (z0, z1, z2))`;
    one with an area under `MIN_AREA` is replaced by a right triangle of area `MIN_AREA`
    (counter-clockwise, legs along x and z) with the same centroid."""
    x00, x01, x10, x11 = xs
    z00, z01, z10, z11 = zs
    leg = (2.0 * MIN_AREA) ** 0.5
    out = []
    for xv, zv in (((x00, x01, x11), (z00, z01, z11)), ((x00, x11, x10), (z00, z11, z10))):
        area = 0.5 * _cross(xv[1] - xv[0], zv[1] - zv[0], xv[2] - xv[0], zv[2] - zv[0])
        small = jnp.abs(area) < MIN_AREA
        gx, gz = sum(xv) / 3, sum(zv) / 3
        dx, dz = (-leg / 3, 2 * leg / 3, -leg / 3), (-leg / 3, -leg / 3, 2 * leg / 3)
        out.append((tuple(jnp.where(small, gx + d, x) for x, d in zip(xv, dx)),
                    tuple(jnp.where(small, gz + d, z) for z, d in zip(zv, dz))))
    return tuple(out)


def _local(px, pz, i0, j0, taps: int):
    """Each cell's two triangles in window units (`_triangles_of`)."""
    xs, zs = _shrunk(px, pz, taps)
    return _triangles_of([x - j0 + 0.5 for x in xs], [z - i0 + 0.5 for z in zs])


def _windows(px, pz, taps: int):
    """Per cell: window origin `(i0, j0)` (int32) and its triangles in window units."""
    xs, zs = _shrunk(px, pz, taps)
    j0 = jnp.floor(functools.reduce(jnp.minimum, xs) + 0.5)
    i0 = jnp.floor(functools.reduce(jnp.minimum, zs) + 0.5)
    return i0.astype(jnp.int32), j0.astype(jnp.int32), _local(px, pz, i0, j0, taps)


_SIDES = ((0, 1), (1, 2), (2, 0))


def _area(xv, zv):
    return 0.5 * _cross(xv[1] - xv[0], zv[1] - zv[0], xv[2] - xv[0], zv[2] - zv[0])


def _per_axis(local, taps: int, tangents: bool):
    """What the window pixels' values derive from, per triangle and side: the side clipped
    to each column (`_columns`, `(1, taps, M, M)`) and, for tangents, its parameter
    intervals in each column and row (`_interval`); and each triangle's area."""
    l, k = _grid(taps, local[0][0][0].ndim, local[0][0][0].dtype)
    out = []
    for xv, zv in local:
        sides = []
        for a, b in _SIDES:
            side = _columns(xv[a], zv[a], xv[b], zv[b], k)
            if tangents:
                side = side + _interval(xv[a], xv[b] - xv[a], k) + _interval(zv[a], zv[b] - zv[a], l)
            sides.append(side)
        out.append((tuple(sides), _area(xv, zv)))
    return tuple(out)


def _cell_values(axes, flux, taps: int):
    """Each cell's deposit on its window pixels, `(taps, taps, M, M)` (flux per pixel)."""
    l, _ = _grid(taps, flux.ndim - 1, flux.dtype)
    value = 0.0
    for (sides, area), f in zip(axes, flux):
        cov = -sum(_rows(side[:4], l) for side in sides)
        value = value + (f / area) * cov
    return value


def _interval(a, e, p):
    """The parameters `t` where `a + t e` lies in `[p, p + 1]`: `(lo, hi)`, empty if lo > hi."""
    zero = e == 0
    inv = 1.0 / jnp.where(zero, 1.0, e)
    ta, tb = (p - a) * inv, (p + 1.0 - a) * inv
    inside = (a >= p) & (a < p + 1.0)
    lo = jnp.where(zero, jnp.where(inside, 0.0, 2.0), jnp.minimum(ta, tb))
    hi = jnp.where(zero, jnp.where(inside, 1.0, -1.0), jnp.maximum(ta, tb))
    return lo, hi


def _moments(xlo, xhi, zlo, zhi):
    """`(∫(1 − t) dt, ∫ t dt)` over the part of a side, `t ∈ [0, 1]`, inside a window pixel
    (from its column and row intervals): how the pixel's coverage moves with the ends."""
    t0 = jnp.maximum(jnp.maximum(xlo, zlo), 0.0)
    t1 = jnp.minimum(jnp.minimum(xhi, zhi), 1.0)
    length = jnp.maximum(t1 - t0, 0.0)
    m1 = length * 0.5 * (t0 + t1)
    return length - m1, m1


def _cell_tangents(local, axes, flux, dlocal, dflux, taps: int):
    """The tangent of `_cell_values`: `(taps, taps, M, M)`, linear in `dlocal` and `dflux`.

    A pixel's coverage moves with the triangle's boundary inside it (Reynolds):
    `d area(T ∩ B) = Σ_sides ∫_{side ∩ B} v · (e_z, −e_x) dt` for the side `e = b − a` and
    the velocity `v = (1 − t) da + t db` of its points.
    """
    l, _ = _grid(taps, flux.ndim - 1, flux.dtype)
    out = 0.0
    for (xv, zv), (sides, area), (dxv, dzv), f, df in zip(local, axes, dlocal, flux, dflux):
        cov, dcov = 0.0, 0.0
        for (a, b), side in zip(_SIDES, sides):
            cov = cov - _rows(side[:4], l)
            ex, ez = xv[b] - xv[a], zv[b] - zv[a]
            m0, m1 = _moments(*side[4:])
            dcov = dcov + m0 * (ez * dxv[a] - ex * dzv[a]) + m1 * (ez * dxv[b] - ex * dzv[b])
        darea = jax.jvp(_area, (xv, zv), (dxv, dzv))[1]
        inv = 1.0 / area
        out = out + (df * inv - f * inv * inv * darea) * cov + (f * inv) * dcov
    return out


def _masked(values, i0, j0, resolution: int, taps: int):
    """`values` with the window pixels past the map's edge set to zero."""
    l, k = (a.astype(jnp.int32) for a in _grid(taps, i0.ndim, jnp.float32))
    rows, cols = i0 + l, j0 + k
    inside = (rows >= 0) & (rows < resolution) & (cols >= 0) & (cols < resolution)
    return jnp.where(inside, values, 0.0)


def _prepared(px, pz, valid, taps: int, tangents: bool):
    """Windows, triangles and their per-axis data, materialised in one conditional."""

    def prepare(x, z):
        i0, j0, local = _windows(x, z, taps)
        return i0, j0, local, _per_axis(local, taps, tangents)

    return materialized(prepare, valid, px, pz)


@functools.partial(jax.custom_jvp, nondiff_argnums=(4, 5))
def _splat(px, pz, flux, valid, resolution: int, taps: int):
    i0, j0, _, axes = _prepared(px, pz, valid, taps, False)
    values = _masked(_cell_values(axes, flux, taps), i0, j0, resolution, taps)
    return scatter_add_taps(resolution, i0, j0, values)


@_splat.defjvp
def _splat_jvp(resolution, taps, primals, tangents):
    px, pz, flux, valid = primals
    dpx, dpz, dflux, _ = tangents
    i0, j0, local, axes = _prepared(px, pz, valid, taps, True)
    origin = (i0.astype(px.dtype), j0.astype(px.dtype))
    dlocal = jax.jvp(lambda x, z: _local(x, z, *origin, taps), (px, pz), (dpx, dpz))[1]
    values = _masked(_cell_values(axes, flux, taps), i0, j0, resolution, taps)
    dvalues = _masked(_cell_tangents(local, axes, flux, dlocal, dflux, taps), i0, j0, resolution, taps)
    return (scatter_add_taps(resolution, i0, j0, values),
            scatter_add_taps(resolution, i0, j0, dvalues))


def triangle_splat(px, pz, flux, resolution: int, taps: int, valid=None):
    """Deposit each cell's two refracted triangles, integrated exactly against the pixels.

    **Arguments:**

    - `px, pz`: `(M+1, M+1)` floor positions of the cell corners in pixel units (pixel
      `(i, j)`'s centre is at `pz = i, px = j`).
    - `flux`: `(2, M, M)` flux of each cell's triangles `(00, 01, 11)` and `(00, 11, 10)`,
      in pixel areas × relative irradiance.
    - `resolution`: R of the `(R, R)` map; `taps`: static window side (pixels per axis;
      quadrilaterals wider than `taps − 1` pixels are shrunk to fit).
    - `valid`: a traced boolean, true for valid input (the windows are computed inside a
      `lax.cond` on it; keep it unbatched under `vmap`). Default: `px[0, 0]` is not NaN.

    **Returns:** `(R, R)` relative irradiance (flux per pixel area), differentiable in `px`,
    `pz` and `flux`.
    """
    if valid is None:
        valid = px[0, 0] == px[0, 0]
    return _splat(px, pz, flux, jnp.asarray(valid), resolution, taps)
