"""Box splatting of refracted water cells: each cell's flux spread over its own footprint.

A water cell, refracted onto the floor, becomes a small quadrilateral. We deposit its flux
uniformly over an axis-aligned rectangle centred on the quadrilateral's centroid, with the
quadrilateral's mean extents along x and z as sides, and integrate that rectangle exactly
against every pixel's box (separably: overlap along x × overlap along z). Then

- flat water tiles the floor with exact rectangles: the map is exactly 1 for any `N` and `R`;
- each cell's flux lands exactly (the overlaps of a rectangle with the pixels sum to its area),
  apart from the part of its rectangle past the floor's edge, which is lost, as it should be;
- nothing aliases: the map is a box-filtered sum of boxes, not of points;
- a degenerate (zero-area, folded) footprint is a rectangle of width ≥ `MIN_WIDTH` pixels:
  finite, and its flux conserved.

Rectangles are clipped to `taps − 1` pixels a side so that they always fit the `taps × taps`
window of pixels each cell writes; wider footprints (strongly diverging light, where the
intensity is low) are concentrated onto that width, conserving their flux.

`box_splat` is fast in both modes of differentiation (XLA CPU): its `custom_jvp` tangent is
linear in the tangents of the flux and of each rectangle's centre and width, with
piecewise-constant slopes (±1/width where an end of the rectangle lies in a pixel, zero where
the width is clipped), and one scatter-add per window pixel. For windows up to `UNROLL_TAPS`
a side only `(M, M)` per-axis data (window start, rectangle ends, width) is materialised in a
`lax.cond`, together with the flux, and each window pixel's weight and slopes are recomputed
from it by exact arithmetic (bitwise the same in every copy XLA makes), in unrolled code: no
loop, so no stacked loop residuals. The map itself gets each cell's `taps × taps` window in
one scatter of whole windows (`_kernels.scatter_add_windows`, 1.3–2× faster than `taps²` flat
scatter-adds at 512² → 1536², where the map outgrows the cache). Reverse mode does not take
JAX's transpose of that tangent but its closed form (`_splat_cotangent`, through
`_kernels.linear_call`, so that forward mode keeps the tangent): the cotangent map's windows
gathered in one gather, per cell the flux's cotangent and those of the rectangle's centre and width
(which need the gathered sums only at the two pixels holding its ends), materialised, then
added into the cell's four corners: about half the time of the transpose (with
`caustics`' staged pullback, `floor_caustics`' gradient is 2.2–2.8× its forward from 128 → 128
to 256 → 512, was 3.9–5.3×; side by side, load ~3). Wider windows use `lax.scan`s
(compiles once for any window) over weights and slopes materialised in the conditional, and
JAX's transpose.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ._kernels import (
    cell_corners,
    cell_corners_transpose,
    linear_call,
    materialized,
    scatter_add_windows,
)
from ._shared_scatter import scatter_add_shared

MIN_WIDTH = 1e-4
"""Smallest rectangle side, in pixels (keeps degenerate footprints finite)."""


def _axis(center, width, taps: int, resolution: int, slopes: bool = False):
    """Overlap of `[center ± width/2]` with pixels `first … first + taps − 1`, per unit width.

    **Returns:** `(first, weights)`: the first pixel index (int32, same shape as `center`) and
    `(taps, …)` fractions that sum to 1 (minus what lies outside `[−½, R − ½]`); with
    `slopes`, also `(d weights / d center, d weights / d width)`, each `(taps, …)`.
    """
    lo = center - 0.5 * width
    hi = center + 0.5 * width
    first = jnp.floor(lo + 0.5)
    k = jnp.arange(taps, dtype=center.dtype).reshape((taps,) + (1,) * center.ndim)
    left = first + k - 0.5
    # Clip the rectangle to each pixel box [left, left + 1] and to the floor [−½, R − ½].
    pix_lo = jnp.maximum(left, -0.5)
    pix_hi = jnp.minimum(left + 1.0, resolution - 0.5)
    a = jnp.clip(lo, pix_lo, pix_hi)
    b = jnp.clip(hi, pix_lo, pix_hi)
    inv = 1.0 / width
    weights = jnp.maximum(b - a, 0.0) * inv
    if not slopes:
        return first.astype(jnp.int32), weights
    # The overlap b − a moves with hi where hi ends inside the pixel, against lo where lo
    # starts inside it (one-sided at pixel boundaries: each end belongs to one pixel).
    s_lo = jnp.where((pix_lo <= lo) & (lo < pix_hi), 1.0, 0.0).astype(center.dtype)
    s_hi = jnp.where((pix_lo < hi) & (hi <= pix_hi), 1.0, 0.0).astype(center.dtype)
    d_center = (s_hi - s_lo) * inv
    d_width = (0.5 * (s_hi + s_lo) - weights) * inv
    return first.astype(jnp.int32), weights, d_center, d_width


def _rectangle(c00, c01, c10, c11, taps: int):
    """Centre, clipped width and raw (signed) width along the axis where `c01 − c00` runs."""
    center = 0.25 * (c00 + c01 + c10 + c11)
    raw = 0.5 * (c01 - c00 + c11 - c10)
    return center, jnp.clip(jnp.abs(raw), MIN_WIDTH, taps - 1.0), raw


def box_weights(px, pz, taps: int, resolution: int):
    """Pixel windows and per-axis weights of each cell's footprint rectangle.

    **Arguments:** `px, pz`, `(M+1, M+1)` floor positions of the cell corners in pixel units
    (pixel `(i, j)`'s centre is at `pz = i, px = j`); `taps`, the static window side.

    **Returns:** `(i0, az, j0, ax)`: first row and column of each cell's window, `(M, M)`
    int32, and the fractions of its rectangle in each window row and column, `(taps, M, M)`.
    """
    x00, x01, x10, x11 = cell_corners(px)
    z00, z01, z10, z11 = cell_corners(pz)
    cx, wx, _ = _rectangle(x00, x01, x10, x11, taps)
    cz, wz, _ = _rectangle(z00, z10, z01, z11, taps)  # (z runs along rows)
    j0, ax = _axis(cx, wx, taps, resolution)
    i0, az = _axis(cz, wz, taps, resolution)
    return i0, az, j0, ax


def _box_slopes(px, pz, taps: int, resolution: int):
    """`box_weights` and, per axis, the weights' slopes in the centre and in the raw width
    (the latter zero where the width is clipped)."""
    out = []
    for c in (cell_corners(px), (lambda a, b, c, d: (a, c, b, d))(*cell_corners(pz))):
        center, width, raw = _rectangle(*c, taps)
        first, w, d_center, d_width = _axis(center, width, taps, resolution, slopes=True)
        free = (jnp.abs(raw) > MIN_WIDTH) & (jnp.abs(raw) < taps - 1.0)
        d_raw = d_width * jnp.where(free, jnp.sign(raw), 0.0)
        out.append((first, w, d_center, d_raw))
    (j0, ax, cx_, rx_), (i0, az, cz_, rz_) = out
    return (i0, az, j0, ax), (cz_, rz_, cx_, rx_)


def _flat_index(i0, j0, di, dj, r: int):
    return (jnp.clip(i0 + di, 0, r - 1) * r + jnp.clip(j0 + dj, 0, r - 1)).ravel()


def deposit(i0, az, j0, ax, flux, resolution: int):
    """Add `flux` (`(M, M)`, pixel areas) into the windows of `box_weights`: `(R, R)` map.

    One scatter-add per window pixel, in a `lax.scan` (compiles once, whatever the window).
    """
    r = resolution
    taps = az.shape[0]

    def add(image, t):
        di, dj = t // taps, t % taps
        return image.at[_flat_index(i0, j0, di, dj, r)].add((flux * az[di] * ax[dj]).ravel()), None

    image = jnp.zeros((r * r,), flux.dtype)
    image, _ = jax.lax.scan(add, image, jnp.arange(taps * taps))
    return image.reshape(r, r)


def _deposit_tangent(i0, az, j0, ax, flux, dflux, slopes, dcz, drz, dcx, drx, resolution: int):
    """The tangent of `deposit` (of `box_splat`): Σ over window pixels (di, dj) of
    `d(flux·az[di]·ax[dj])` with `d az = cz·dcz + rz·drz` (`slopes = (cz, rz, cx, rx)`), the
    same along x, scatter-added at the window pixels.

    Nested scans over rows and columns: residuals enter as scanned inputs and tangents as
    loop constants, so the transpose accumulates `(M, M)` cotangents in the loop carry
    (elementwise adds) rather than reducing broadcasts over the tiny window axes.
    """
    r = resolution
    taps = az.shape[0]
    ks = jnp.arange(taps)
    cz, rz, cx, rx = slopes

    def row(image, xs):
        di, az_i, cz_i, rz_i = xs
        a_flux = az_i * flux
        term_i = az_i * dflux + flux * (cz_i * dcz + rz_i * drz)  # d(flux·az[di])

        def col(image, ys):
            dj, ax_j, cx_j, rx_j = ys
            v = term_i * ax_j + a_flux * (cx_j * dcx + rx_j * drx)
            return image.at[_flat_index(i0, j0, di, dj, r)].add(v.ravel()), None

        return jax.lax.scan(col, image, (ks, ax, cx, rx))[0], None

    image = jnp.zeros((r * r,), flux.dtype)
    image, _ = jax.lax.scan(row, image, (ks, az, cz, rz))
    return image.reshape(r, r)


UNROLL_TAPS = 6
"""Windows up to this side are splatted by unrolled code (no loop-carried residuals)."""


def _axes(px, pz, taps: int, resolution: int):
    """Per axis (z, then x): window start (int32), rectangle ends, width, the slope of the
    clipped width in the raw one and the width's reciprocal, each `(M, M)`: all a window
    pixel's weight derives from. (Reverse mode, `_moments`, multiplies by the reciprocal: with
    divides there XLA CPU made ten more fusions of the gradient at 512² → 1536², 117 against
    107, and it ran twice as long, 69–89 against 37–40 ms side by side. The forward run
    divides: the divides keep the weights out of the window fusion, which would recompute them
    per window pixel.)

    Where the map is at least `taps` wide the window start is clamped into `[0, R − taps]`:
    every window then lies on the map (no padded map to crop), and it still covers every pixel
    its rectangle overlaps (a rectangle past an edge only reaches the `taps − 1` pixels next
    to it); the pixels the shift brings in have zero overlap. A pixel's weight depends on the
    pixel alone, so the map is bitwise the same as with unclamped windows.
    """
    out = []
    top = resolution - taps if resolution >= taps else None
    for c in ((lambda a, b, c, d: (a, c, b, d))(*cell_corners(pz)), cell_corners(px)):
        center, width, raw = _rectangle(*c, taps)
        lo, hi = center - 0.5 * width, center + 0.5 * width
        free = (jnp.abs(raw) > MIN_WIDTH) & (jnp.abs(raw) < taps - 1.0)
        first = jnp.floor(lo + 0.5)
        if top is not None:  # clamp before the cast (no int32 overflow), and after (NaN)
            first = jnp.clip(jnp.clip(first, 0, top).astype(jnp.int32), 0, top)
        else:
            first = first.astype(jnp.int32)
        out.append((first, lo, hi, width, jnp.where(free, jnp.sign(raw), 0.0), 1.0 / width))
    return tuple(out)


def _pixel(axis, k: int, resolution: int, slopes: bool = False):
    """Weight of window pixel `k` along one axis (as `_axis`), and with `slopes` its slopes
    in the centre and in the raw width. Exact arithmetic on materialised inputs: every copy
    XLA makes of this computation gives the same bits."""
    first, lo, hi, width, g, _ = axis
    left = first.astype(lo.dtype) + (k - 0.5)
    pix_lo = jnp.maximum(left, -0.5)
    pix_hi = jnp.minimum(left + 1.0, resolution - 0.5)
    w = jnp.maximum(jnp.clip(hi, pix_lo, pix_hi) - jnp.clip(lo, pix_lo, pix_hi), 0.0) / width
    if not slopes:
        return w
    s_lo = jnp.where((pix_lo <= lo) & (lo < pix_hi), 1.0, 0.0).astype(lo.dtype)
    s_hi = jnp.where((pix_lo < hi) & (hi <= pix_hi), 1.0, 0.0).astype(lo.dtype)
    return w, (s_hi - s_lo) / width, (0.5 * (s_hi + s_lo) - w) * g / width


def _index(az, ax, di: int, dj: int, r: int):
    return jnp.clip(az[0] + di, 0, r - 1) * r + jnp.clip(ax[0] + dj, 0, r - 1)


def _unrolled(az, ax, flux, resolution: int, taps: int):
    r = resolution
    rows = jnp.stack([_pixel(az, k, r) for k in range(taps)])
    cols = jnp.stack([_pixel(ax, k, r) for k in range(taps)])
    windows = (flux * rows)[:, None] * cols[None, :]
    return scatter_add_windows(r, az[0], ax[0], windows)


@functools.partial(jax.custom_jvp, nondiff_argnums=(4, 5, 6))
def _box_splat(px, pz, flux, valid, resolution: int, taps: int, plain: bool = False):
    if taps <= UNROLL_TAPS:
        az, ax, flux = materialized(lambda x, z, f: (*_axes(x, z, taps, resolution), f), valid, px, pz, flux)
        return _unrolled(az, ax, flux, resolution, taps)
    weights = materialized(lambda x, z: box_weights(x, z, taps, resolution), valid, px, pz)
    return deposit(*weights, flux, resolution)


def _rect_tangents(dpx, dpz):
    """Tangents of the rectangles' centres and raw widths, `(dcz, drz, dcx, drx)`."""
    x00, x01, x10, x11 = cell_corners(dpx)
    z00, z01, z10, z11 = cell_corners(dpz)
    dcx, drx = 0.25 * (x00 + x01 + x10 + x11), 0.5 * (x01 - x00 + x11 - x10)
    dcz, drz = 0.25 * (z00 + z01 + z10 + z11), 0.5 * (z10 - z00 + z11 - z01)
    return dcz, drz, dcx, drx


@_box_splat.defjvp
def _box_splat_jvp(resolution, taps, plain, primals, tangents):
    px, pz, flux, valid = primals
    dpx, dpz, dflux, _ = tangents
    r = resolution
    if taps > UNROLL_TAPS:
        dcz, drz, dcx, drx = _rect_tangents(dpx, dpz)
        (i0, az, j0, ax), (cz, rz, cx, rx) = materialized(
            lambda x, z: _box_slopes(x, z, taps, r), valid, px, pz
        )
        image = deposit(i0, az, j0, ax, flux, r)
        slopes = (cz, rz, cx, rx)
        return image, _deposit_tangent(i0, az, j0, ax, flux, dflux, slopes, dcz, drz, dcx, drx, r)
    # (The flux passes through the conditional too: materialised, not recomputed per tap.)
    az, ax, flux = materialized(lambda x, z, f: (*_axes(x, z, taps, r), f), valid, px, pz, flux)
    image = _unrolled(az, ax, flux, r, taps)
    # Forward mode runs `_splat_tangent`; reverse mode its closed-form transpose.
    dimage = linear_call(_splat_tangent, _splat_cotangent, (r, taps), (az, ax, flux, valid), (dpx, dpz, dflux),
                         plain=plain)
    return image, dimage


def _splat_tangent(statics, residuals, tangents):
    """The tangent of the unrolled splat, `(R, R)`: `d(flux·az[di]·ax[dj])` scatter-added at
    every window pixel, from the materialised axes `(az, ax, flux, valid)` and the tangents
    `(dpx, dpz, dflux)`."""
    r, taps = statics
    az, ax, flux, _ = residuals
    dpx, dpz, dflux = tangents
    dcz, drz, dcx, drx = _rect_tangents(dpx, dpz)
    rows, cols = [], []
    for k in range(taps):
        w, sc, sw = _pixel(az, k, r, slopes=True)
        rows.append((w, sc * dcz + sw * drz))
        w, sc, sw = _pixel(ax, k, r, slopes=True)
        cols.append((w, sc * dcx + sw * drx))
    # One flat scatter-add of every window pixel's values (not a window scatter: its transpose,
    # a window gather reduced over the window, measured 2× slower before `_splat_cotangent`),
    # whose `vmap` over tangents scatters contiguous tangent vectors (`_shared_scatter`).
    index, values = [], []
    for di, (wz, dwz) in enumerate(rows):
        fz = flux * wz
        dfz = dflux * wz + flux * dwz  # d(flux · az[di])
        for dj, (wx, dwx) in enumerate(cols):
            index.append(_index(az, ax, di, dj, r))
            values.append(dfz * wx + fz * dwx)
    dimage = scatter_add_shared(jnp.zeros((r * r,), flux.dtype), jnp.stack(index), jnp.stack(values))
    return dimage.reshape(r, r)


_WINDOW = jax.lax.GatherDimensionNumbers(offset_dims=(0, 1), collapsed_slice_dims=(), start_index_map=(0, 1))
"""Gather `(taps, taps, M, M)` windows of the `(R, R)` map at `(M, M, 2)` top-left pixels."""


def _moments(az, ax, flux, g, r: int, taps: int):
    """Per cell, the cotangents of the flux and (as the corner weights of `_rect_tangents`'
    transpose) of the rectangle's centre and raw width along each axis, from the cotangent
    map `g` gathered once per window pixel: one gather of whole `(taps, taps)` windows, window
    dimensions first so that each window pixel's `(M, M)` values are contiguous for the sums
    (XLA CPU, 128² → 128² gradient: 101 → 99 fusions and ~5 % faster than one gather per
    window row, itself 2× faster than one per pixel).

    With `G[i, j]` the window's cotangents, `wz`, `wx` the weights: `d flux = Σ_ij G·wz[i]·wx[j]`.
    A weight's slope in the centre is `±1/width` at the pixels holding the rectangle's ends
    (`_pixel`), so `d cz = flux/wz · (Gx[hi] − Gx[lo])` with `Gx[i] = Σ_j G[i, j]·wx[j]` at the
    rows holding the ends, and in the raw width `d rz = flux·g/wz · ((Gx[hi] + Gx[lo])/2 −
    d flux)`; the same along x with `Gz[j] = Σ_i wz[i]·G[i, j]`.

    **Returns:** `(d flux, x corners 0, x corners 1, z corners 0, z corners 1)`, each `(M, M)`:
    `d c / 4 ∓ d raw / 2`."""
    g = g.ravel()

    def ends(axis):  # per window pixel: weight, and whether it holds the rectangle's ends
        first, lo, hi, _, _, inv = axis
        out = []
        for k in range(taps):
            left = first.astype(lo.dtype) + (k - 0.5)
            pix_lo = jnp.maximum(left, -0.5)
            pix_hi = jnp.minimum(left + 1.0, r - 0.5)
            w = jnp.maximum(jnp.clip(hi, pix_lo, pix_hi) - jnp.clip(lo, pix_lo, pix_hi), 0.0) * inv
            out.append((w, (pix_lo <= lo) & (lo < pix_hi), (pix_lo < hi) & (hi <= pix_hi)))
        return out

    rows, cols = ends(az), ends(ax)
    gx, gz = [0.0] * taps, [0.0] * taps
    if taps <= r:  # windows on the map (`_axes`): one gather of whole windows
        start = jnp.stack([az[0], ax[0]], -1)
        window = jax.lax.gather(g.reshape(r, r), start, _WINDOW, (taps, taps),
                                mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)
    else:  # tiny maps: per pixel, clipped indices
        window = [[g.at[_index(az, ax, di, dj, r)].get(mode="promise_in_bounds") for dj in range(taps)]
                  for di in range(taps)]
    for di in range(taps):
        for dj in range(taps):
            gij = window[di][dj]
            gx[di] = gx[di] + gij * cols[dj][0]
            gz[dj] = gz[dj] + rows[di][0] * gij
    dflux = sum(rows[di][0] * gx[di] for di in range(1, taps)) + rows[0][0] * gx[0]

    def slopes(axis, sums, table):
        lo = hi = 0.0
        for (_, at_lo, at_hi), v in zip(table, sums):
            lo = lo + jnp.where(at_lo, v, 0.0)
            hi = hi + jnp.where(at_hi, v, 0.0)
        f = flux * axis[5]
        return f * (hi - lo), f * axis[4] * (0.5 * (hi + lo) - dflux)

    dcz, drz = slopes(az, gx, rows)
    dcx, drx = slopes(ax, gz, cols)
    return dflux, 0.25 * dcx - 0.5 * drx, 0.25 * dcx + 0.5 * drx, 0.25 * dcz - 0.5 * drz, 0.25 * dcz + 0.5 * drz


def _splat_cotangent(statics, residuals, cotangent, needed):
    """The transpose of `_splat_tangent`: `(d px, d pz, d flux)` from the `(R, R)` cotangent.

    The per-cell moments are materialised (a conditional XLA does not fuse across) before the
    transpose of the corner reads adds each cell's into its four corners: otherwise XLA
    recomputes the whole chain of gathers and weights for every corner of every cell."""
    r, taps = statics
    az, ax, flux, valid = residuals
    dflux, x0, x1, z0, z1 = materialized(
        lambda *a: _moments(*a, r, taps), valid, az, ax, flux, cotangent.astype(flux.dtype)
    )
    return cell_corners_transpose(x0, x1, x0, x1), cell_corners_transpose(z0, z0, z1, z1), dflux


def box_splat(px, pz, flux, resolution: int, taps: int, valid=None, plain_tangents: bool = False):
    """Deposit each cell's flux over the axis-aligned rectangle of its refracted footprint.

    **Arguments:**

    - `px, pz`: `(M+1, M+1)` floor positions of the cell corners in pixel units (pixel
      `(i, j)`'s centre is at `pz = i, px = j`).
    - `flux`: `(M, M)` flux of each cell, in pixel areas × relative irradiance.
    - `resolution`: R of the `(R, R)` map; `taps`: static window side (pixels per axis).
    - `valid`: a traced boolean, true for valid input (the weights are computed inside a
      `lax.cond` on it; keep it unbatched under `vmap`, or the conditional becomes a select
      that XLA fuses through). Default: `px[0, 0]` is not NaN.

    **Returns:** `(R, R)` relative irradiance (flux per pixel area), differentiable in `px`,
    `pz` and `flux` (custom JVP; see the module docstring).
    """
    if valid is None:
        valid = px[0, 0] == px[0, 0]
    return _box_splat(px, pz, flux, jnp.asarray(valid), resolution, taps, plain_tangents)
