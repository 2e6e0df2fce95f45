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

The per-cell data that decides where a window lies (its origin, as integers, clamped onto the
map, and the triangles' sides relative to it) is materialised once inside a `lax.cond`
(`_kernels.materialized`), so that every copy XLA makes of the overlaps reads the same bits.
Each window pixel's overlaps then feed one flat scatter-add of per-cell values: unrolled for
windows up to `UNROLL_TAPS` a side, in a `lax.scan` over the window pixels for wider ones
(compiled once whatever the window; the backward pass likewise).

Differentiation goes through a `custom_vjp` (reverse mode only; `jax.jvp` / `jacfwd` through
the triangles are refused by JAX): the derivative of a pixel's coverage is the motion of the
triangle's boundary inside the pixel (Reynolds' transport theorem: per side, the moments
`∫(1 − t) dt`, `∫ t dt` of the side's part in the pixel times the normal motion of its two
ends), so the backward pass gathers the cotangent map once per window pixel, forms three
cotangent-weighted window sums per side in closed form, and chains them through the
per-cell geometry (elementwise). It costs about two forward passes (the transpose of the
former tangent rule, XLA's, cost 12–14×: its fused chain was evaluated once per corner use).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ._kernels import cell_corners, materialized, scatter_add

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


def _shrunk(xs, zs, taps: int):
    """Each cell's corners `(xs, zs)` (00, 01, 10, 11; `cell_corners`), shrunk about their
    centroid where the quadrilateral is wider than `taps − 1 − _SLACK` pixels along x or z."""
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


_SIDES = ((0, 1), (1, 2), (2, 0))


def _area(xv, zv):
    return 0.5 * _cross(xv[1] - xv[0], zv[1] - zv[0], xv[2] - xv[0], zv[2] - zv[0])


def _local(xs, zs, i0, j0, taps: int):
    """Each cell's two triangles in window units (`_triangles_of`) from its corners
    (`cell_corners`), for window origins `(i0, j0)` (floats)."""
    xs, zs = _shrunk(xs, zs, taps)
    return _triangles_of([x - j0 + 0.5 for x in xs], [z - i0 + 0.5 for z in zs])


def _origins(xs, zs, taps: int, resolution: int):
    """Per cell, the window origin `(i0, j0)` (int32): the pixel of the shrunk quadrilateral's
    lowest corner.

    Where the map is at least `taps` wide it is clamped into `[0, R − taps]`: every window then
    lies on the map and still holds every map pixel the quadrilateral reaches (it is at most
    `taps − 1` pixels wide, so past an edge it only reaches the `taps − 1` pixels next to that
    edge); the pixels the shift brings in have zero overlap.
    """
    xs, zs = _shrunk(xs, zs, taps)
    out = []
    for c in (zs, xs):
        first = jnp.floor(functools.reduce(jnp.minimum, c) + 0.5)
        if resolution >= taps:  # clamp before the cast (no int32 overflow) and after (NaN)
            first = jnp.clip(jnp.clip(first, 0, resolution - taps).astype(jnp.int32), 0, resolution - taps)
        else:
            first = first.astype(jnp.int32)
        out.append(first)
    return tuple(out)


def _geometry(xs, zs, flux, i0, j0, taps: int):
    """The six sides of each cell's two triangles (`_SIDES` of `(00, 01, 11)`, then of
    `(00, 11, 10)`) in window units, six `(xa, za, xb, zb)` of `(M, M)` arrays, and each
    triangle's density `flux / area`, two `(M, M)`, from the cells' corners `xs, zs`
    (`cell_corners`) and origins `(i0, j0)` as floats. Smooth in the corners and `flux` (apart
    from the shrinking and the replacement of degenerate triangles)."""
    local = _local(xs, zs, i0, j0, taps)
    sides = tuple((xv[a], zv[a], xv[b], zv[b]) for xv, zv in local for a, b in _SIDES)
    return sides, tuple(f / _area(xv, zv) for (xv, zv), f in zip(local, flux))


def _windows(px, pz, flux, valid, taps: int, resolution: int):
    """Origins and `_geometry`, materialised in one conditional (every later copy XLA makes
    of the overlaps reads the same bits)."""

    def prepare(x, z, f):
        xs, zs = cell_corners(x), cell_corners(z)
        i0, j0 = _origins(xs, zs, taps, resolution)
        return (i0, j0) + _geometry(xs, zs, f, i0.astype(x.dtype), j0.astype(x.dtype), taps)

    return materialized(prepare, valid, px, pz, flux)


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


def _window_pixels(taps: int):
    return [(l, k) for l in range(taps) for k in range(taps)]


def _index(i0, j0, l: int, k: int, resolution: int):
    r = resolution
    return jnp.clip(i0 + l, 0, r - 1) * r + jnp.clip(j0 + k, 0, r - 1)


def _inside(i0, j0, l: int, k: int, resolution: int, taps: int):
    """Where window pixel `(l, k)` lies on the map (`None`: everywhere, unless `taps > R`)."""
    if resolution >= taps:
        return None
    rows, cols = i0 + l, j0 + k
    return (rows >= 0) & (rows < resolution) & (cols >= 0) & (cols < resolution)


UNROLL_TAPS = 6
"""Windows up to this side are splatted by unrolled code; wider ones by `lax.scan`s over the
window pixels (one compiled body whatever the window: the unrolled code's compile time grows
with `taps²`, ~50 s at 10 taps)."""


def _as_float(l, k, dtype):
    """Window row and column as floats: Python floats when unrolled, else traced."""
    if isinstance(l, int):
        return float(l), float(k)
    return l.astype(dtype), k.astype(dtype)


def _pixel_value(sides, weights, l, k):
    """Every cell's deposit on its window pixel `(l, k)` (row, column; floats)."""
    value = 0.0
    for s, side in enumerate(sides):
        value = value - weights[s // 3] * _rows(_columns(*side, k), l)
    return value


def _forward(px, pz, flux, valid, resolution: int, taps: int):
    i0, j0, sides, weights = _windows(px, pz, flux, valid, taps, resolution)
    r = resolution
    dtype = px.dtype

    # One flat scatter-add per window pixel, of contiguous per-cell values: the heavy
    # elementwise code that computes them stays vectorised over the cells.
    def add(image, l, k):
        value = _pixel_value(sides, weights, *_as_float(l, k, dtype))
        inside = _inside(i0, j0, l, k, r, taps)
        if inside is not None:
            value = jnp.where(inside, value, 0.0)
        return scatter_add(image, _index(i0, j0, l, k, r), value)

    image = jnp.zeros((r * r,), dtype)
    if taps <= UNROLL_TAPS:
        for l, k in _window_pixels(taps):
            image = add(image, l, k)
    else:
        image = jax.lax.scan(lambda im, t: (add(im, t // taps, t % taps), None), image,
                             jnp.arange(taps * taps))[0]
    return image.reshape(r, r), (px, pz, flux, valid, i0, j0, sides, weights)


def _side_sums(g, side, l, k):
    """One window pixel's terms `(g·edge, g·∫(1 − t) dt, g·∫ t dt)` of a side (`_backward_sums`)."""
    xa, za, xb, zb = side
    a, b = _moments(*_interval(xa, xb - xa, k), *_interval(za, zb - za, l))
    return g * _rows(_columns(xa, za, xb, zb, k), l), g * a, g * b


def _backward_sums(gs, sides, taps: int):
    """Per side, over its cell's window pixels (`gs`: the cotangent there, `{(l, k): (M, M)}`),
    `(Σ g·edge, Σ g·∫(1 − t) dt, Σ g·∫ t dt)` of the side's part in each pixel."""
    out = []
    for side in sides:
        edge = m0 = m1 = 0.0
        for (l, k), g in gs.items():
            e, a, b = _side_sums(g, side, float(l), float(k))
            edge, m0, m1 = edge + e, m0 + a, m1 + b
        out.append((edge, m0, m1))
    return tuple(out)


def _backward_sums_scan(g, i0, j0, sides, resolution: int, taps: int):
    """`_backward_sums` for wide windows: one `lax.scan` over the window pixels, the cotangent
    gathered in its body, the sums in its carry."""
    r = resolution
    dtype = sides[0][0].dtype

    def body(carry, t):
        l, k = t // taps, t % taps
        gp = g[_index(i0, j0, l, k, r)]
        inside = _inside(i0, j0, l, k, r, taps)
        gp = gp if inside is None else jnp.where(inside, gp, 0.0)
        lf, kf = _as_float(l, k, dtype)
        return tuple(tuple(c + d for c, d in zip(acc, _side_sums(gp, side, lf, kf)))
                     for acc, side in zip(carry, sides)), None

    zero = jnp.zeros(i0.shape, dtype)
    init = tuple((zero, zero, zero) for _ in sides)
    return jax.lax.scan(body, init, jnp.arange(taps * taps))[0]


@functools.partial(jax.custom_vjp, nondiff_argnums=(4, 5))
def _splat(px, pz, flux, valid, resolution: int, taps: int):
    return _forward(px, pz, flux, valid, resolution, taps)[0]


def _splat_fwd(px, pz, flux, valid, resolution, taps):
    return _forward(px, pz, flux, valid, resolution, taps)


def _splat_bwd(resolution, taps, residuals, g):
    """Reverse mode in closed form. A pixel's value is `Σ_t (flux_t / area_t) · cov_t` with
    `cov_t = −Σ_{sides of t} edge`; the coverage moves with the triangle's boundary inside the
    pixel (Reynolds): `d cov_t = Σ_sides ∫_{side ∩ pixel} v · (e_z, −e_x) dt` for the side
    `e = b − a` and the velocity `v = (1 − t) da + t db` of its points. So the cotangent of a
    side's ends is `(e_z, −e_x) · density ·` the cotangent-weighted moments `Σ g·∫(1 − t)`,
    `Σ g·∫ t` over the cell's window, and that of a density is `−Σ g·edge` over its sides:
    three window sums per side (`_backward_sums`: the cotangent gathered once per window
    pixel, the sums materialised), then the chain rule through `_geometry` (elementwise).
    """
    px, pz, flux, valid, i0, j0, sides, weights = residuals
    r = resolution
    g = g.reshape(-1)
    if taps > UNROLL_TAPS:
        sums = _backward_sums_scan(g, i0, j0, sides, r, taps)
    else:
        gs = {}
        for l, k in _window_pixels(taps):
            gp = g[_index(i0, j0, l, k, r)]
            inside = _inside(i0, j0, l, k, r, taps)
            gs[(l, k)] = gp if inside is None else jnp.where(inside, gp, 0.0)
        sums = materialized(lambda gs_, s: _backward_sums(gs_, s, taps), valid, gs, sides)
    ct_sides, ct_weights = [], [0.0, 0.0]
    for s, ((xa, za, xb, zb), (edge, m0, m1)) in enumerate(zip(sides, sums)):
        w = weights[s // 3]
        nx, nz = (zb - za) * w, -(xb - xa) * w
        ct_sides.append((nx * m0, nz * m0, nx * m1, nz * m1))
        ct_weights[s // 3] = ct_weights[s // 3] - edge
    origin = (i0.astype(px.dtype), j0.astype(px.dtype))

    def chain(xs, zs, f, cts):  # per cell: cotangents of its corners and of its fluxes
        return jax.vjp(lambda x, z, f_: _geometry(x, z, f_, *origin, taps), xs, zs, f)[1](cts)

    # Materialised per cell before the corners' cotangents are summed onto the lattice
    # (fused into that sum, XLA CPU evaluated the whole chain once per corner and use).
    ct_xs, ct_zs, ct_flux = materialized(
        chain, valid, cell_corners(px), cell_corners(pz), flux, (tuple(ct_sides), tuple(ct_weights)))
    lattice = jax.vjp(cell_corners, px)[1]
    return lattice(tuple(ct_xs))[0], lattice(tuple(ct_zs))[0], ct_flux, None


_splat.defvjp(_splat_fwd, _splat_bwd)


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
