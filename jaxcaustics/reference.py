"""The exact reference: floor caustics by photon tracing through a smooth surface.

`floor_caustics(height, ...)` is the ground truth that the fast area-ratio method
(`jaxcaustics.floor_caustics`) is measured against. The quantity (DESIGN.md): irradiance on the
floor plane `y = −depth`, divided by the irradiance flat water gives a lit floor point, as an
`(R, R)` map over the floor square (row `i` along z, column `j` along x, cell centres); a
pixel's value is the mean irradiance over its square (a photon histogram is that box filter).

**Photons.** The sun beam enters only through the pool square at `y = 0`: photon `k` is the
ray of direction `light_dir` whose *line* crosses `y = 0` at `(x0, z0)` in the pool square.
Entry points are stratified-jittered, uniform per horizontal area: an `M × M` grid of strata,
`M = R·s`, `s² = photons_per_pixel`, one uniform jitter per stratum (kept `8·eps·M` away from
the stratum edges so that rounding can never move a flat-water photon into a neighbouring
pixel). Vertical light on flat water therefore puts exactly `s²` photons in every pixel: the
map is exactly 1.0.

**Each photon** (all exact, no small-slope approximation):

1. intersection of its line with `y = h(x, z)`: for vertical light `y = h(x0, z0)`; otherwise the
   first hit from above along the ray, found by a fixed-count march over the bracket
   `[−B, B]` (`B` a bound of `|h|`) followed by safeguarded Newton (bisection fallback) in
   `lax.fori_loop`s; converged to rounding for smooth surfaces;
2. exact Snell refraction (`optics.refract`) at the exact normal `(−h_x, 1, −h_z)/|…|` of the
   analytic surface or of the interpolant;
3. Fresnel weight `T/T_flat` (`optics.fresnel_transmittance` over `optics.flat_transmittance`;
   1 with `fresnel=False`);
4. exact intersection with the floor plane; photons landing outside the floor square are lost,
   and so are the (only for very steep surfaces) refracted rays that do not point down. The
   refracted ray is not re-intersected with the surface (that matters only for slopes ≳ 1).

The map is `Σ weights per pixel / s²`. Photons run in chunks of `BATCH` through `lax.scan`,
so memory is bounded whatever `R` and `s`.

**Convergence.** The pixel value is a stratified estimate of the area fraction of the pixel's
preimage: only the `O(s)` strata cut by the preimage's boundary contribute variance, so the
RMS error falls as `P^(−3/4)` in the photons per pixel `P`, against `P^(−1/2)` for independent
photons. Measured (32² map, RMS vs a 16384-photons/pixel run, P = 4 … 1024): slope −0.69 on a
fold-free bump and −0.70 on a bump past the fold; RMS 0.14, 0.052, 0.021, 0.0082, 0.0029 at
P = 4, 16, 64, 256, 1024 (intensities up to ~2). The test asserts a slope ≤ −0.6.

**Sampled heights** go through `analytic.Interpolated`: by default (`interpolant="bicubic"`) the
C² cubic B-spline *interpolant* of the samples with mirrored (half-sample symmetric) extension
about the pool edge; `"catmull-rom"` is the C¹ alternative.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ._checks import (
    as_float_array,
    check_bool,
    check_choice,
    check_grid_size,
    check_int,
    check_square_field,
    concrete,
)
from .metrics import box_downsample as box_downsample
from .metrics import caustic_error as caustic_error
from .metrics import relative_error as relative_error
from .optics import check_depth, check_ior, check_light_dir, transmit
from .scene.intersect import horizontal_plane
from .surface import check_lit_surface, normal_components
from .analytic import INTERPOLANTS, Interpolated, Surface, height_and_gradient

BATCH = 1 << 18
"""Photons traced per chunk (bounded memory: ~0.1 GB of temporaries in float64)."""

MARCH_STEPS = 8
"""Coarse march samples over `[−B, B]` that locate the first surface crossing (tilted light)."""

NEWTON_STEPS = 24
"""Safeguarded Newton iterations inside the bracket (tilted light)."""

__all__ = [
    "floor_caustics",
    "floor_point",
    "trace",
    "entry_points",
    "caustic_error",
    "relative_error",
    "box_downsample",
]


# --------------------------------------------------------------------------------------------
# One ray


def _unit_light(light_dir, dtype):
    l = jnp.asarray(light_dir, dtype)
    return l / jnp.sqrt(jnp.sum(l * l))


def _intersect(surface, x0, z0, l, march: int, newton: int):
    """Height `y` where the line through `(x0, 0, z0)` along `l` first meets the surface from
    above; also `(h_x, h_z)` there. Vertical light: `y = h(x0, z0)` directly."""
    ax, az = l[0] / l[1], l[2] / l[1]  # horizontal offset per unit of y along the line

    def vertical(_):
        h, gx, gz = height_and_gradient(surface, x0, z0)
        return h, gx, gz

    def tilted(_):
        b = surface.bound()
        b = b + 1e-6 * b + 16 * jnp.finfo(x0.dtype).eps  # strictly outside the surface
        f = lambda y: y - surface.height(x0 + y * ax, z0 + y * az)
        dy = 2 * b / march

        # March down from y = b (f > 0) to the first sample with f <= 0: bracket [lo, hi].
        def march_body(k, c):
            lo, hi, found = c
            y = b - (k + 1) * dy
            neg = f(y) <= 0
            new = neg & ~found
            return jnp.where(new, y, lo), jnp.where(new, y + dy, hi), found | neg

        zero = jnp.zeros_like(x0)
        lo, hi, _ = jax.lax.fori_loop(0, march, march_body, (zero - b, zero + b, zero > 1))
        lo = jnp.where(lo < -b, -b, lo)

        def newton_body(_, c):
            lo, hi, y = c
            h, gx, gz = height_and_gradient(surface, x0 + y * ax, z0 + y * az)
            fy = y - h
            dfy = 1.0 - (gx * ax + gz * az)
            lo = jnp.where(fy <= 0, y, lo)
            hi = jnp.where(fy > 0, y, hi)
            step = fy / jnp.where(dfy > 0, dfy, 1.0)
            yn = y - step
            ok = (dfy > 0) & (yn >= lo) & (yn <= hi)
            return lo, hi, jnp.where(ok, yn, 0.5 * (lo + hi))

        lo, hi, y = jax.lax.fori_loop(0, newton, newton_body, (lo, hi, 0.5 * (lo + hi)))
        _, gx, gz = height_and_gradient(surface, x0 + y * ax, z0 + y * az)
        return y, gx, gz

    return jax.lax.cond((ax == 0) & (az == 0), vertical, tilted, None), ax, az


def _refract_to_floor(surface, x0, z0, l, ior, depth, fresnel: bool, march: int, newton: int,
                      relative: bool = True):
    """One scalar `ior`: the surface hit of the photons entering at `(x0, z0)`, their refraction
    and Fresnel weight relative to flat water (`optics.transmit`), and their floor hit
    (`scene.intersect.horizontal_plane`): `(x_floor, z_floor, weight)`, `weight = 0` for rays
    that do not reach the floor or enter through a facet facing away from the sun."""
    (y, gx, gz), ax, az = _intersect(surface, x0, z0, l, march, newton)
    px, pz = x0 + y * ax, z0 + y * az
    t, w = transmit((l[0], l[1], l[2]), normal_components(gx, gz), ior, fresnel=fresnel,
                    light_dir=l if relative else None)
    s, hit = horizontal_plane((px, y, pz), t, -depth)
    return px + s * t[0], pz + s * t[2], jnp.where(hit, w, 0.0)


def _trace(surface, x0, z0, l, iors, depth, fresnel: bool, march: int, newton: int):
    """`_refract_to_floor` for each index in `iors` (C,): `xf, zf, w`, each `(C, …)`."""
    out = [_refract_to_floor(surface, x0, z0, l, iors[c], depth, fresnel, march, newton)
           for c in range(iors.shape[0])]
    return tuple(jnp.stack(o) for o in zip(*out))


def _as_surface(height, interpolant):
    if isinstance(height, Surface):
        return height
    return Interpolated(height, interpolant)


def _check_optics(light_dir, ior, depth, fresnel, scalar_ior=False) -> None:
    check_light_dir(light_dir)
    check_ior(ior)
    if scalar_ior and np.ndim(ior) != 0:
        raise ValueError(f"ior must be a scalar here, got shape {np.shape(ior)}")
    check_depth(depth)
    check_bool("fresnel", fresnel)


def _entry_args(x0, z0, dtype):
    try:
        x0, z0 = jnp.asarray(x0, dtype), jnp.asarray(z0, dtype)
    except (TypeError, ValueError) as e:
        raise TypeError(f"x0 and z0 must be numeric arrays, got {x0!r}, {z0!r}") from e
    try:
        return jnp.broadcast_arrays(x0, z0)
    except ValueError as e:
        raise ValueError(f"x0 and z0 must broadcast together, got shapes {x0.shape} and {z0.shape}") from e


def floor_point(surface, x0, z0, *, depth=1.0, ior=1.333, light_dir=(0.0, -1.0, 0.0), fresnel=True):
    """Exact floor hit of the ray whose line crosses `y = 0` at `(x0, z0)`, for one scalar `ior`.

    **Returns:** `(x_floor, z_floor, T)`, each shaped like `x0`: the floor point and the Fresnel
    transmittance `T` through the surface (not normalised; 1 with `fresnel=False`; 0 for a
    ray that does not reach the floor). Differentiable (`jax.jacfwd` gives the refraction
    map's Jacobian).
    """
    _check_optics(light_dir, ior, depth, fresnel, scalar_ior=True)
    surface = _as_surface(surface, "bicubic")
    dtype = surface.dtype
    x0, z0 = _entry_args(x0, z0, dtype)
    l = _unit_light(light_dir, dtype)
    return _refract_to_floor(surface, x0, z0, l, jnp.asarray(ior, dtype), jnp.asarray(depth, dtype),
                             bool(fresnel), MARCH_STEPS, NEWTON_STEPS, relative=False)


def trace(surface, x0, z0, *, depth=1.0, ior=1.333, light_dir=(0.0, -1.0, 0.0), fresnel=True):
    """The tracer's per-photon step, exposed for tests: `(x_floor, z_floor, weight)` for entry
    points `(x0, z0)`; `weight = T/T_flat` (1 without `fresnel`, 0 if lost before the floor).
    With a 3-vector `ior` the outputs gain a leading channel axis of 3."""
    _check_optics(light_dir, ior, depth, fresnel)
    surface = _as_surface(surface, "bicubic")
    dtype = surface.dtype
    x0, z0 = _entry_args(x0, z0, dtype)
    iors = jnp.atleast_1d(jnp.asarray(ior, dtype))
    out = _trace(surface, x0, z0, _unit_light(light_dir, dtype), iors, jnp.asarray(depth, dtype),
                 bool(fresnel), MARCH_STEPS, NEWTON_STEPS)
    return out if np.ndim(ior) else tuple(o[0] for o in out)


# --------------------------------------------------------------------------------------------
# Photons and the histogram


def _jitter_margin(m: int, dtype) -> float:
    return min(0.01, 8.0 * float(jnp.finfo(dtype).eps) * m)


def _batch_starts(nb: int, batch: int, m: int):
    """First stratum `(row, column)` of each of the `nb` chunks, int32 `(nb,)` each:
    `divmod(b·batch, m)`, in int64 on the host (`b·batch` reaches `m² ≥ 2³¹` for large photon
    counts, which int32 indices on the device cannot hold)."""
    first = np.arange(nb, dtype=np.int64) * batch
    return (first // m).astype(np.int32), (first % m).astype(np.int32)


def _chunks(m: int):
    """The chunks of an `m × m` stratum grid: `(batch, xs)`, the photons per chunk and the
    scanned inputs `(b, row0, col0)` of `_batch_entry_points` (int32 `(nb,)` each)."""
    nb = -(-m * m // BATCH)
    batch = min(BATCH, m * m)
    return batch, (jnp.arange(nb), *map(jnp.asarray, _batch_starts(nb, batch, m)))


def _batch_entry_points(key, b, row0, col0, batch: int, m: int, dtype):
    """Entry points of chunk `b`: photons `b·batch … b·batch + batch − 1` of the `m × m` strata
    (row-major: stratum row along z), starting at stratum `(row0, col0)` (`_batch_starts`),
    their validity mask. Indices stay below `m + batch` (int32 for any `m < 2³⁰`)."""
    i = col0 + jnp.arange(batch, dtype=jnp.int32)
    row, col = row0 + i // m, i % m
    d = _jitter_margin(m, dtype)
    u = jax.random.uniform(jax.random.fold_in(key, b), (2, batch), dtype, d, 1.0 - d)
    cell = 2.0 / m
    x0 = -1.0 + (col.astype(dtype) + u[0]) * cell
    z0 = -1.0 + (row.astype(dtype) + u[1]) * cell
    return x0, z0, row < m


def entry_points(resolution: int, photons_per_pixel: int = 64, seed: int = 0, dtype=None):
    """All photon entry points `(x0, z0)` of a `floor_caustics` call, each `(M², )`, in the
    order traced (the same photons, bit for bit). For tests; memory grows with `M²`."""
    dtype = dtype or jnp.result_type(float)
    s = _side(photons_per_pixel)
    m = int(resolution) * s
    key = jax.random.PRNGKey(seed)
    batch, chunks = _chunks(m)
    xs, zs = [], []
    for b, row0, col0 in zip(*chunks):
        x0, z0, valid = _batch_entry_points(key, b, row0, col0, batch, m, dtype)
        xs.append(x0[valid])
        zs.append(z0[valid])
    return jnp.concatenate(xs), jnp.concatenate(zs)


@functools.partial(jax.jit, static_argnames=("resolution", "side", "fresnel", "march", "newton"))
def _floor_caustics(surface, l, iors, depth, key, *, resolution, side, fresnel, march, newton):
    r = resolution
    m = r * side
    dtype = l.dtype
    c = iors.shape[0]
    batch, chunks = _chunks(m)

    def body(hist, chunk):
        x0, z0, valid = _batch_entry_points(key, *chunk, batch, m, dtype)
        xf, zf, w = _trace(surface, x0, z0, l, iors, depth, fresnel, march, newton)
        j = jnp.floor((xf + 1.0) * (0.5 * r))
        i = jnp.floor((zf + 1.0) * (0.5 * r))
        inside = (i >= 0) & (i < r) & (j >= 0) & (j < r) & valid
        cell = jnp.where(inside, i * r + j, 0).astype(jnp.int32)
        flat = cell + (jnp.arange(c, dtype=jnp.int32) * (r * r))[:, None]
        hist = hist.at[flat.ravel()].add(jnp.where(inside, w, 0.0).ravel())
        return hist, None

    hist = jax.lax.scan(body, jnp.zeros((c * r * r,), dtype), chunks)[0]
    out = hist.reshape(c, r, r) / (side * side)
    return jnp.moveaxis(out, 0, -1)


def _side(photons_per_pixel) -> int:
    p = check_int("photons_per_pixel", photons_per_pixel, minimum=1)
    s = math.isqrt(p)
    if s * s != p:
        raise ValueError(
            f"photons_per_pixel must be a perfect square (an s×s stratum grid per pixel), got {p}"
        )
    return s


def floor_caustics(
    height,
    *,
    depth=1.0,
    ior=1.333,
    light_dir=(0.0, -1.0, 0.0),
    resolution: int | None = None,
    fresnel: bool = True,
    photons_per_pixel: int = 64,
    seed: int = 0,
    interpolant: str = "bicubic",
):
    """Floor caustics by exact photon tracing (the ground truth).

    **Arguments:**

    - `height`: `(N, N)` heights on the cell-centre grid (world units; traced through the
      `interpolant`, mirrored about the pool edge), or a `analytic.Surface` (analytic heights
      and slopes).
    - `depth`: floor depth below the rest plane, world units, > 0.
    - `ior`: water's index of refraction (> 0), or a 3-vector `(r, g, b)`: then one trace per
      channel with the same photons.
    - `light_dir`: sun direction (the way light travels), pointing down; normalised here.
    - `resolution`: `R`, the map is `(R, R)` over the floor square; default `N` of the heights
      (required for a `Surface`).
    - `fresnel`: include Fresnel transmission (normalised by flat water's); else `T = 1`.
    - `photons_per_pixel`: `s²`, a perfect square: an `(R·s)²` stratified-jittered photon grid
      over the pool square. RMS error falls as `P^(−3/4)` (see the module docstring).
    - `seed`: the jitter's random seed; the result is deterministic given it.
    - `interpolant`: `"bicubic"` (cubic B-spline interpolation, C²; default) or
      `"catmull-rom"` (C¹), for sampled heights.

    **Returns:** `(R, R)` (or `(R, R, 3)` for a 3-vector `ior`) floor irradiance relative to flat
    water: exactly 1 for flat water under vertical light, 0 where no light arrives. float64 when
    x64 is enabled and the heights (or the surface's parameters) are float64, else float32.

    Run time (2 CPU cores, after jit; this machine's speed varies ~2×): a 256² map at 64
    photons/pixel (4.2 M photons), vertical sun, takes 1.0–2.0 s through the bicubic
    interpolant in float64 (1.35 s float32), 0.5 s for an analytic `GaussianBump`; compile
    2–5 s. A tilted sun costs ~35 surface evaluations per photon instead of one: ~9–11 s.
    """
    _check_optics(light_dir, ior, depth, fresnel)
    check_choice("interpolant", interpolant, INTERPOLANTS)
    if isinstance(height, Surface):
        if resolution is None:
            raise ValueError("resolution must be given when height is a Surface")
        bound = concrete(height.bound())
        if bound is not None and concrete(depth) is not None and bound >= depth:
            raise ValueError(f"the surface reaches {float(bound):.4g} below rest, at or below the "
                             f"floor y = -depth = {-float(depth):.4g}: depth must exceed its trough")
    else:
        height = as_float_array("height", height, ndim=2)
        check_square_field("height", height)
        check_lit_surface(height, depth, None)  # troughs above the floor, no overflow
        if resolution is None:
            resolution = np.shape(height)[0]
    resolution = check_grid_size("resolution", resolution)
    check_int("seed", seed)
    side = _side(photons_per_pixel)

    surface = _as_surface(height, interpolant)
    dtype = surface.dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    l = _unit_light(light_dir, dtype)
    iors = jnp.atleast_1d(jnp.asarray(ior, dtype))
    out = _floor_caustics(
        surface, l, iors, jnp.asarray(depth, dtype), jax.random.PRNGKey(seed),
        resolution=int(resolution), side=side, fresnel=bool(fresnel),
        march=MARCH_STEPS, newton=NEWTON_STEPS,
    )
    return out if np.ndim(ior) else out[..., 0]
