"""Fast tent splat of the quadrature points of bilinear cells (the kernel of `floor_caustics`).

Every water cell carries `samples²` quadrature points at its sub-cell centres, placed by
bilinear interpolation of its four corners' floor positions, each weighted by the cell's
weight times the bilinear interpolation of the corner weights, and splatted with a bilinear
tent into the `(R, R)` map (`caustics.splat` is the plain version of the same sum).

Written for XLA on CPU, where the obvious formulation is several times slower than its
scatters: XLA fuses the whole elementwise chain (corner refraction, bilinear interpolation,
tap weights) into each of the eight fusions that feed the four scatter-adds, recomputing it
per tap, and flattening `(S, S, N, N)` point arrays costs per-element index arithmetic. Here

- the points are computed one sub-cell pattern `(a, b)` at a time in a `lax.scan`: the corner
  arrays enter the loop as operands, so they are materialised once (XLA CPU drops
  `optimization_barrier`), and the per-pattern `(N, N)` point arrays are written contiguously
  into `(S², N, N)` buffers, whose flattening for the scatter is free;
- the tap indices and weights are then cheap elementwise passes over those buffers, feeding
  four flat `scatter_add`s with in-bounds indices (no wrap-around masking);
- differentiation goes through a `custom_jvp` whose tangent is linear in plain broadcasted
  bilinear interpolations and one scatter-add per tap, so reverse mode becomes four gathers of
  the cotangent and reductions over the pattern axes, not the transpose of a scan.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from ._kernels import cell_corners, scatter_add


def _fractions(samples: int, dtype):
    return (jnp.arange(samples, dtype=dtype) + 0.5) / samples


def _lerp(c, uz, ux):
    """Bilinear interpolation of `(N+1, N+1)` corner values at `(uz, ux)` in every cell."""
    c00, c01, c10, c11 = c[:-1, :-1], c[:-1, 1:], c[1:, :-1], c[1:, 1:]
    top = c00 + (c01 - c00) * ux
    bottom = c10 + (c11 - c10) * ux
    return top + (bottom - top) * uz


def _cell_corners(c):
    """`(4, N, N)`: each cell's corners 00, 01, 10, 11 of `(N+1, N+1)` corner values."""
    return jnp.stack(cell_corners(c))


def _subsample(corners, samples: int):
    """Bilinear interpolation of cells' `(4, N, N)` corner values at all `S²` sub-cell
    centres, `(S², N, N)`, as one matrix product: for tangents, where it is linear and its
    transpose is again a matrix product, not a slow reduction over broadcast axes."""
    n = corners.shape[-1]
    u = _fractions(samples, corners.dtype)
    uz, ux = (a.reshape(-1) for a in jnp.meshgrid(u, u, indexing="ij"))
    basis = jnp.stack([(1 - uz) * (1 - ux), (1 - uz) * ux, uz * (1 - ux), uz * ux], -1)
    out = jnp.dot(basis, corners.reshape(4, n * n), precision=lax.Precision.HIGHEST)
    return out.reshape(-1, n, n)


def _points(px, pz, wc, cw, samples: int):
    """Positions and weights of all quadrature points, each `(S², N, N)`, materialised."""
    u = _fractions(samples, px.dtype)
    pattern = jnp.stack(jnp.meshgrid(u, u, indexing="ij"), -1).reshape(-1, 2)

    def body(carry, uzx):
        uz, ux = uzx[0], uzx[1]
        return carry, (_lerp(px, uz, ux), _lerp(pz, uz, ux), cw * _lerp(wc, uz, ux))

    return lax.scan(body, 0, pattern)[1]


def _taps(x, z, resolution: int):
    """Tent filter of points at pixel coordinates `(x, z)`: base index, fractions, mask.

    Points outside `[-0.5, R - 0.5]²` are masked out; inside, positions are clipped to the
    pixel centres' square so that weights past the edge fold back onto the edge pixel.
    """
    r = resolution
    inside = (x >= -0.5) & (x <= r - 0.5) & (z >= -0.5) & (z <= r - 0.5)
    qx = jnp.clip(x, 0, r - 1)
    qz = jnp.clip(z, 0, r - 1)
    j0 = jnp.minimum(jnp.floor(qx), r - 2)
    i0 = jnp.minimum(jnp.floor(qz), r - 2)
    base = i0.astype(jnp.int32) * r + j0.astype(jnp.int32)
    return base, qx - j0, qz - i0, inside


def _tap_weights(w, fx, fz):
    top, bottom = w * (1 - fz), w * fz
    return top * (1 - fx), top * fx, bottom * (1 - fx), bottom * fx


def _offsets(r):
    return (0, 1, r, r + 1)


def _splat_points(x, z, w, resolution: int):
    r = resolution
    base, fx, fz, inside = _taps(x, z, r)
    w = jnp.where(inside, w, 0.0)
    flux = jnp.zeros((r * r,), w.dtype)
    for off, v in zip(_offsets(r), _tap_weights(w, fx, fz)):
        flux = scatter_add(flux, base + off, v)
    return flux.reshape(r, r)


@functools.partial(jax.custom_jvp, nondiff_argnums=(4, 5))
def splat_cells(px, pz, wc, cw, samples: int, resolution: int):
    """Tent splat of every cell's `samples²` bilinear quadrature points into `(R, R)`.

    **Arguments:** `px, pz`, `(N+1, N+1)` corner positions in pixel units (pixel `(i, j)`'s
    centre at `pz = i, px = j`); `wc`, `(N+1, N+1)` corner weights; `cw`, `(N, N)` cell
    weights: a point's flux is `cw` times the bilinear interpolation of `wc`, in pixel areas;
    static `samples` and `resolution` R.

    **Returns:** `(R, R)` flux per pixel: the same sum as `caustics.splat` of the points.
    """
    x, z, w = _points(px, pz, wc, cw, samples)
    return _splat_points(x, z, w, resolution)


def _clip_slope(x, hi):
    """Derivative of `clip(x, 0, hi)` as JAX differentiates it (½ at the ties)."""
    one = jnp.ones_like(x)
    return jnp.where((x > 0) & (x < hi), one, jnp.where((x == 0) | (x == hi), 0.5 * one, 0 * one))


@splat_cells.defjvp
def _splat_cells_jvp(samples, resolution, primals, tangents):
    px, pz, wc, cw = primals
    dpx, dpz, dwc, dcw = tangents
    r = resolution
    x, z, w = _points(px, pz, wc, cw, samples)
    base, fx, fz, inside = _taps(x, z, r)
    wm = jnp.where(inside, w, 0.0)
    flux = jnp.zeros((r * r,), w.dtype)
    for off, v in zip(_offsets(r), _tap_weights(wm, fx, fz)):
        flux = scatter_add(flux, base + off, v)
    # Tangents of the points: linear in the corner tangents (broadcast, no loop: transposes
    # into reductions over the pattern axes).
    dx = _subsample(_cell_corners(dpx), samples)
    dz = _subsample(_cell_corners(dpz), samples)
    # w = cw · lerp(wc) = lerp(cw · wc corners): its tangent interpolates cell-corner tangents.
    # (Built corner by corner: a broadcast here would transpose into a slow reduction.)
    dw = _subsample(
        jnp.stack([cw * d + dcw * c for d, c in zip(cell_corners(dwc), cell_corners(wc))]),
        samples,
    )
    dw = jnp.where(inside, dw, 0.0)
    dfx = _clip_slope(x, r - 1) * dx
    dfz = _clip_slope(z, r - 1) * dz
    # d(tap weights) = d(w (1±fz)(1±fx)), linear in (dw, dfx, dfz).
    dtop, dbottom = dw * (1 - fz) - wm * dfz, dw * fz + wm * dfz
    top, bottom = wm * (1 - fz), wm * fz
    dtaps = (
        dtop * (1 - fx) - top * dfx,
        dtop * fx + top * dfx,
        dbottom * (1 - fx) - bottom * dfx,
        dbottom * fx + bottom * dfx,
    )
    dflux = jnp.zeros((r * r,), w.dtype)
    for off, v in zip(_offsets(r), dtaps):
        dflux = scatter_add(dflux, base + off, v)
    return flux.reshape(r, r), dflux.reshape(r, r)
