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
  square of side `FALLBACK_SIDE` pixels at its centroid: finite, and its flux conserved;
- what lands past the floor's edge is lost exactly (pixels outside the map are masked).

The per-cell data that decides where a window lies (its origin, as integers, and the corner
positions relative to it) is materialised once inside a `lax.cond` (`_kernels.materialized`),
so that every copy XLA makes of the overlaps reads the same bits. The overlaps of all window
pixels then feed one flat scatter-add. Differentiable by plain autodiff: reverse mode is a
gather of the cotangent map and elementwise products.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ._kernels import cell_corners, materialized, scatter_add

MIN_AREA = 1e-4
"""Smallest triangle area deposited by its exact shape, in pixel² (smaller: a small square)."""

FALLBACK_SIDE = 1e-2
"""Side, in pixels, of the square that carries a triangle smaller than `MIN_AREA`."""


def _edge(xa, za, xb, zb, k, l):
    """`∫ 1[x ∈ [k, k+1]] · clip(z − l, 0, 1) dx` along the segment `a → b` (signed by the
    direction in x), for columns `k` and rows `l` broadcast against the vertex arrays.

    The segment is clipped to the column first (exact where an end lies inside it), then the
    clipped linear function is integrated in closed form; horizontal pieces take the limit.
    """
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
    flat_width = jnp.where(flat, width, 0.0)
    # ∫ clip(u, 0, 1) du = [clip(u)² / 2 + max(u − 1, 0)], written in absolute z so that the
    # differences are exact where both ends lie in the row (they then equal dz exactly).
    ca = jnp.clip(za_k, l, l + 1.0)
    cb = jnp.clip(zb_k, l, l + 1.0)
    ma = jnp.maximum(za_k, l + 1.0)
    mb = jnp.maximum(zb_k, l + 1.0)
    return scale * ((cb - ca) * (0.5 * (ca + cb) - l) + (mb - ma)) + flat_width * (ca - l)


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

    **Returns:** `(taps, taps, …)` overlap areas, positive for counter-clockwise triangles in
    `(x, z)` (x to the right, z up), negative for clockwise ones.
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


def _windows(px, pz, taps: int):
    """Per cell: window origin `(i0, j0)` (int32) and its corners in window units (shrunk
    about the centroid to fit `taps − 1` pixels), `(x00, x01, x10, x11, z00, z01, z10, z11)`."""
    xs, zs = cell_corners(px), cell_corners(pz)
    cx, cz = sum(xs) * 0.25, sum(zs) * 0.25
    lo_x, hi_x = functools.reduce(jnp.minimum, xs), functools.reduce(jnp.maximum, xs)
    lo_z, hi_z = functools.reduce(jnp.minimum, zs), functools.reduce(jnp.maximum, zs)
    extent = jnp.maximum(hi_x - lo_x, hi_z - lo_z)
    fit = taps - 1.0
    shrink = jnp.where(extent > fit, fit / jnp.where(extent > fit, extent, 1.0), 1.0)
    xs = [cx + shrink * (x - cx) for x in xs]
    zs = [cz + shrink * (z - cz) for z in zs]
    j0 = jnp.floor(functools.reduce(jnp.minimum, xs) + 0.5)
    i0 = jnp.floor(functools.reduce(jnp.minimum, zs) + 0.5)
    local = [x - j0 + 0.5 for x in xs] + [z - i0 + 0.5 for z in zs]
    return i0.astype(jnp.int32), j0.astype(jnp.int32), tuple(local)


def _fallback(gx, gz, k, l):
    """Fraction of a `FALLBACK_SIDE` square centred at `(gx, gz)` in window pixel `(l, k)`."""
    h = 0.5 * FALLBACK_SIDE

    def frac(c, p):
        return (jnp.clip(c + h, p, p + 1.0) - jnp.clip(c - h, p, p + 1.0)) / FALLBACK_SIDE

    return frac(gz, l) * frac(gx, k)


def _cell_values(local, flux, taps: int):
    """Each cell's deposit on its window pixels, `(taps, taps, M, M)` (flux per pixel)."""
    x00, x01, x10, x11, z00, z01, z10, z11 = local
    l, k = _grid(taps, x00.ndim, x00.dtype)
    e1 = _edge(x00, z00, x01, z01, k, l)
    e2 = _edge(x01, z01, x11, z11, k, l)
    diag = _edge(x00, z00, x11, z11, k, l)
    e3 = _edge(x11, z11, x10, z10, k, l)
    e4 = _edge(x10, z10, x00, z00, k, l)
    covs = (diag - e1 - e2, -(diag + e3 + e4))
    areas = triangle_areas(*local)
    centroids = (((x00 + x01 + x11) / 3, (z00 + z01 + z11) / 3),
                 ((x00 + x11 + x10) / 3, (z00 + z11 + z10) / 3))
    value = 0.0
    for cov, area, f, (gx, gz) in zip(covs, areas, flux, centroids):
        ok = jnp.abs(area) >= MIN_AREA
        density = f / jnp.where(ok, area, 1.0)
        value = value + jnp.where(ok, density * cov, f * _fallback(gx, gz, k, l))
    return value


def _splat(px, pz, flux, valid, resolution: int, taps: int):
    r = resolution
    i0, j0, local = materialized(lambda x, z: _windows(x, z, taps), valid, px, pz)
    values = _cell_values(local, flux, taps)
    l, k = (a.astype(jnp.int32) for a in _grid(taps, i0.ndim, jnp.float32))
    rows, cols = i0 + l, j0 + k
    inside = (rows >= 0) & (rows < r) & (cols >= 0) & (cols < r)
    index = jnp.clip(rows, 0, r - 1) * r + jnp.clip(cols, 0, r - 1)
    image = jnp.zeros((r * r,), flux.dtype)
    image = scatter_add(image, index, jnp.where(inside, values, 0.0))
    return image.reshape(r, r)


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
