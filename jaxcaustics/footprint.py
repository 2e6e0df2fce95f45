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
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

MIN_WIDTH = 1e-4
"""Smallest rectangle side, in pixels (keeps degenerate footprints finite)."""


def _axis_weights(center, width, taps: int, resolution: int):
    """Overlap of `[center ± width/2]` with pixels `first … first + taps − 1`, per unit width.

    **Returns:** `(first, weights)`: the first pixel index (int32, same shape as `center`) and
    `(taps, …)` fractions that sum to 1 (minus what lies outside `[−½, R − ½]`).
    """
    lo = center - 0.5 * width
    hi = center + 0.5 * width
    first = jnp.floor(lo + 0.5)
    k = jnp.arange(taps, dtype=center.dtype).reshape((taps,) + (1,) * center.ndim)
    left = first + k - 0.5
    # Clip the rectangle to each pixel box [left, left + 1] and to the floor [−½, R − ½].
    a = jnp.clip(lo, jnp.maximum(left, -0.5), jnp.minimum(left + 1.0, resolution - 0.5))
    b = jnp.clip(hi, jnp.maximum(left, -0.5), jnp.minimum(left + 1.0, resolution - 0.5))
    weights = jnp.maximum(b - a, 0.0) / width
    return first.astype(jnp.int32), weights


def box_weights(px, pz, taps: int, resolution: int):
    """Pixel windows and per-axis weights of each cell's footprint rectangle.

    **Arguments:** `px, pz`, `(M+1, M+1)` floor positions of the cell corners in pixel units
    (pixel `(i, j)`'s centre is at `pz = i, px = j`); `taps`, the static window side.

    **Returns:** `(i0, az, j0, ax)`: first row and column of each cell's window, `(M, M)`
    int32, and the fractions of its rectangle in each window row and column, `(taps, M, M)`.
    """
    x00, x01, x10, x11 = px[:-1, :-1], px[:-1, 1:], px[1:, :-1], px[1:, 1:]
    z00, z01, z10, z11 = pz[:-1, :-1], pz[:-1, 1:], pz[1:, :-1], pz[1:, 1:]
    cx = 0.25 * (x00 + x01 + x10 + x11)
    cz = 0.25 * (z00 + z01 + z10 + z11)
    max_width = taps - 1.0
    wx = jnp.clip(jnp.abs(0.5 * (x01 - x00 + x11 - x10)), MIN_WIDTH, max_width)
    wz = jnp.clip(jnp.abs(0.5 * (z10 - z00 + z11 - z01)), MIN_WIDTH, max_width)
    j0, ax = _axis_weights(cx, wx, taps, resolution)
    i0, az = _axis_weights(cz, wz, taps, resolution)
    return i0, az, j0, ax


def deposit(i0, az, j0, ax, flux, resolution: int):
    """Add `flux` (`(M, M)`, pixel areas) into the windows of `box_weights`: `(R, R)` map.

    One scatter-add per window pixel, in a `lax.scan` (compiles once, whatever the window).
    """
    r = resolution
    taps = az.shape[0]

    def add(image, t):
        di, dj = t // taps, t % taps
        row = jnp.clip(i0 + di, 0, r - 1)
        col = jnp.clip(j0 + dj, 0, r - 1)
        return image.at[(row * r + col).ravel()].add((flux * az[di] * ax[dj]).ravel()), None

    image = jnp.zeros((r * r,), flux.dtype)
    image, _ = jax.lax.scan(add, image, jnp.arange(taps * taps))
    return image.reshape(r, r)


def box_splat(px, pz, flux, resolution: int, taps: int):
    """Deposit each cell's flux over the axis-aligned rectangle of its refracted footprint.

    **Arguments:**

    - `px, pz`: `(M+1, M+1)` floor positions of the cell corners in pixel units (pixel
      `(i, j)`'s centre is at `pz = i, px = j`).
    - `flux`: `(M, M)` flux of each cell, in pixel areas × relative irradiance.
    - `resolution`: R of the `(R, R)` map; `taps`: static window side (pixels per axis).

    **Returns:** `(R, R)` relative irradiance (flux per pixel area).
    """
    return deposit(*box_weights(px, pz, taps, resolution), flux, resolution)
