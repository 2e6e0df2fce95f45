"""Floor caustics by the area-ratio method: refract every water-mesh vertex, splat the flux.

The water surface is the bilinear mesh over the `(N+1, N+1)` cell corners of the height grid
(corner heights are the mean of the four surrounding samples, reflecting edges), so its cells
tile the pool square exactly. For each corner the sun ray through it is refracted (Snell with
the corner normal, Fresnel transmittance) and intersected exactly with the floor plane
`y = -depth`. Each water cell then carries the flux that enters through it (the beam's
cross-section: the cell projected along the light onto `y = 0`, times the transmittance) and
deposits it over its own refracted footprint on the floor. Intensity is therefore
old area / new area, as in the paper, but accumulated energy-conservingly: overlapping
footprints (folds, caustic cusps) add up, degenerate footprints stay finite, and the total flux
is conserved exactly up to what leaves the floor square.

The footprint is integrated by quadrature: `samples × samples` points per cell at the sub-cell
centres, placed on the footprint by bilinear interpolation of the corners' floor hits, each
splatted bilinearly (tent filter) into the `(R, R)` map. When `N·samples` is a multiple of `R`
the points of flat water fall on a lattice that the tent filter sums exactly: flat water gives
exactly 1.0. Splat weights that fall past the floor's edge are folded back onto the edge pixel
(points inside the floor square keep all their flux); points outside the square are lost.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from . import grid
from ._checks import check_positive, check_square_field
from .optics import (
    DEFAULT_IOR,
    check_ior,
    check_light_dir,
    fresnel_transmittance,
    refract,
    unit,
)

DEFAULT_LIGHT = (0.0, -1.0, 0.0)


def default_samples(n: int, resolution: int) -> int:
    """Quadrature points per cell side: at least one per map pixel, flat water exact.

    The smallest multiple of `R / gcd(N, R)` that is `≥ ceil(R / N)` (so `N·samples` is a
    multiple of `R`), unless that exceeds `4·ceil(R / N)`; then `ceil(R / N)`.
    """
    need = -(-resolution // n)
    lattice = resolution // math.gcd(n, resolution)
    exact = lattice * -(-need // lattice)
    return exact if exact <= 4 * need else need


def water_corners(height: jnp.ndarray):
    """Corner heights and slopes of the water mesh.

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


def _refract_corners(height, depth, ior, light, fresnel: bool):
    """Floor hits, entry points and transmitted flux density of every mesh corner."""
    n = height.shape[-1]
    dtype = height.dtype
    h, gx, gz = water_corners(height)
    coords = -1.0 + jnp.arange(n + 1, dtype=dtype) * grid.spacing(n)
    z, x = jnp.meshgrid(coords, coords, indexing="ij")
    normal = jnp.stack([-gx, jnp.ones_like(gx), -gz], -1) / jnp.sqrt(1 + gx * gx + gz * gz)[..., None]
    t, cos_i, cos_t = refract(light, normal, ior)
    # Rays leaving the surface level or upward never reach the floor: they are lost.
    down = t[..., 1] < 0
    ty = jnp.where(down, t[..., 1], -1.0)
    s = (-depth - h) / ty
    hits = down & (s > 0)
    floor_x = x + s * t[..., 0]
    floor_z = z + s * t[..., 2]
    # Where the ray through the corner crossed y = 0 (the beam's entry plane).
    entry_x = x - h / light[1] * light[0]
    entry_z = z - h / light[1] * light[2]
    if fresnel:
        _, cos_i0, cos_t0 = refract(light, jnp.array([0.0, 1.0, 0.0], dtype), ior)
        trans = fresnel_transmittance(cos_i, cos_t, ior) / fresnel_transmittance(cos_i0, cos_t0, ior)
    else:
        trans = jnp.ones_like(h)
    return (floor_x, floor_z), (entry_x, entry_z), trans, hits


def _cell_area(x, z):
    """Signed area of each mesh cell's quad (corners 00, 01, 11, 10), `(N, N)` (shoelace)."""
    x00, x01, x10, x11 = x[:-1, :-1], x[:-1, 1:], x[1:, :-1], x[1:, 1:]
    z00, z01, z10, z11 = z[:-1, :-1], z[:-1, 1:], z[1:, :-1], z[1:, 1:]
    # Half the cross product of the diagonals; positive for the rest grid.
    return 0.5 * ((x11 - x00) * (z10 - z01) - (x10 - x01) * (z11 - z00))


def _subsample(corner_values, samples: int):
    """Bilinear interpolation of `(N+1, N+1)` corner values at `samples²` sub-cell centres.

    **Returns:** `(samples, samples, N, N)`: sub-cell `(z, x)` of cell `(a, b)`.
    """
    u = (jnp.arange(samples, dtype=corner_values.dtype) + 0.5) / samples
    wz, wx = u[:, None, None, None], u[None, :, None, None]
    c00, c01 = corner_values[:-1, :-1], corner_values[:-1, 1:]
    c10, c11 = corner_values[1:, :-1], corner_values[1:, 1:]
    top = c00 + (c01 - c00) * wx
    bottom = c10 + (c11 - c10) * wx
    return top + (bottom - top) * wz


def splat(px, pz, weight, resolution: int):
    """Bilinear (tent) splat of point fluxes into an `(R, R)` map.

    **Arguments:** `px, pz`, positions in pixel units (pixel `(i, j)`'s centre is at
    `pz = i, px = j`; any equal shapes); `weight`, their flux in pixel areas; `resolution` R.

    **Returns:** `(R, R)` flux per pixel. Points outside the map square
    `[-0.5, R - 0.5]²` are dropped; weights past the edge pixels are folded back onto them,
    so a point inside the square keeps all its flux.
    """
    r = resolution
    px, pz, w = px.ravel(), pz.ravel(), weight.ravel()
    inside = (px >= -0.5) & (px <= r - 0.5) & (pz >= -0.5) & (pz <= r - 0.5)
    w = jnp.where(inside, w, 0.0)
    px = jnp.clip(px, 0, r - 1)
    pz = jnp.clip(pz, 0, r - 1)
    j0 = jnp.minimum(jnp.floor(px), r - 2)
    i0 = jnp.minimum(jnp.floor(pz), r - 2)
    fx, fz = px - j0, pz - i0
    base = i0.astype(jnp.int32) * r + j0.astype(jnp.int32)
    w_top, w_bottom = w * (1 - fz), w * fz
    flux = jnp.zeros((r * r,), w.dtype)
    flux = flux.at[base].add(w_top * (1 - fx))
    flux = flux.at[base + 1].add(w_top * fx)
    flux = flux.at[base + r].add(w_bottom * (1 - fx))
    flux = flux.at[base + r + 1].add(w_bottom * fx)
    return flux.reshape(r, r)


def _floor_map(height, depth, ior, light_dir, resolution: int, samples: int, fresnel: bool):
    """Traced core for one scalar `ior`: `(map (R, R), transmitted flux, landed flux)`.

    Fluxes are world areas of flat-water-equivalent irradiance.
    """
    light = unit(jnp.asarray(light_dir, height.dtype))
    (fx, fz), (ex, ez), trans, hits = _refract_corners(height, depth, ior, light, fresnel)
    # Beam cross-section of each cell; back-facing (self-shadowed) cells receive nothing.
    entry_area = jnp.maximum(_cell_area(ex, ez), 0.0)
    pixel = grid.spacing(resolution)
    # Pixel coordinates at the corners (bilinear interpolation commutes with this affine map).
    px = (fx + 1.0) / pixel - 0.5
    pz = (fz + 1.0) / pixel - 0.5
    cell_weight = entry_area / (samples * samples * pixel * pixel)
    weight = cell_weight * _subsample(jnp.where(hits, trans, 0.0), samples)
    image = splat(_subsample(px, samples), _subsample(pz, samples), weight, resolution)
    transmitted = jnp.sum(cell_weight * _subsample(trans, samples)) * pixel * pixel
    landed = jnp.sum(image) * pixel * pixel
    return image, transmitted, landed


def _floor_caustics(height, depth, ior, light_dir, resolution, samples, fresnel):
    core = lambda i: _floor_map(height, depth, i, light_dir, resolution, samples, fresnel)  # noqa: E731
    if jnp.ndim(ior) == 0:
        return core(ior)
    image, entering, landed = jax.vmap(core)(ior)
    return jnp.moveaxis(image, 0, -1), entering, landed


_floor_caustics_jit = jax.jit(_floor_caustics, static_argnames=("resolution", "samples", "fresnel"))


def _prepare(height, depth, ior, light_dir, resolution, samples):
    """Check arguments before any work; return arrays in a common float dtype and statics."""
    if np.ndim(height) != 2:
        raise ValueError(f"height must be a 2-D (N, N) array, got shape {np.shape(height)}")
    check_square_field("height", height)
    check_positive("depth", depth)
    if np.ndim(depth) != 0:
        raise ValueError(f"depth must be a scalar, got shape {np.shape(depth)}")
    check_ior(ior)
    check_light_dir(light_dir)
    n = np.shape(height)[0]
    resolution = n if resolution is None else resolution
    if isinstance(resolution, bool) or int(resolution) != resolution or resolution < 2:
        raise ValueError(f"resolution must be an integer >= 2, got {resolution!r}")
    resolution = int(resolution)
    samples = default_samples(n, resolution) if samples is None else samples
    if isinstance(samples, bool) or int(samples) != samples or samples < 1:
        raise ValueError(f"samples must be an integer >= 1, got {samples!r}")
    height = jnp.asarray(height)
    if not jnp.issubdtype(height.dtype, jnp.floating):
        height = height.astype(jnp.result_type(float))
    dtype = height.dtype
    return (
        height,
        jnp.asarray(depth, dtype),
        jnp.asarray(ior, dtype),
        jnp.asarray(light_dir, dtype),
        resolution,
        int(samples),
    )


def floor_caustics(
    height,
    *,
    depth=1.0,
    ior=DEFAULT_IOR,
    light_dir=DEFAULT_LIGHT,
    resolution: int | None = None,
    fresnel: bool = True,
    samples: int | None = None,
):
    """Caustics that the water throws on a flat pool floor (the paper's area-ratio method).

    **Arguments:**

    - `height`: `(N, N)` water heights at cell centres, world units (row `i` along z).
    - `depth`: scalar > 0, the floor is the plane `y = -depth` (world units).
    - `ior`: water's index of refraction, scalar, or a 3-vector `(r, g, b)` for dispersion.
    - `light_dir`: `(3,)` sun direction (the way light travels, pointing down), any length.
    - `resolution`: static R of the `(R, R)` floor map over `x, z ∈ [-1, 1]`; default N.
    - `fresnel`: static; include Fresnel transmittance (relative to flat water's).
    - `samples`: static quadrature points per water-cell side; default `default_samples(N, R)`
      (more points: less aliasing where footprints grow, slower).

    **Returns:** `(R, R)` floor irradiance relative to what flat water gives a lit point
    (flat water → exactly 1.0, 0 where no light arrives), or `(R, R, 3)` for a 3-vector `ior`.
    Differentiable in `height`, `depth`, `ior` and `light_dir`; vmap-able over heights.
    """
    args = _prepare(height, depth, ior, light_dir, resolution, samples)
    return _floor_caustics_jit(*args[:4], resolution=args[4], samples=args[5], fresnel=fresnel)[0]


def floor_flux(
    height,
    *,
    depth=1.0,
    ior=DEFAULT_IOR,
    light_dir=DEFAULT_LIGHT,
    resolution: int | None = None,
    fresnel: bool = True,
    samples: int | None = None,
):
    """The flux budget of `floor_caustics` (same arguments).

    **Returns:** `(entering, landed)`, world areas of flat-water-equivalent flux: what enters
    through the pool square (transmitted, relative to flat water; `4.0` for any water under
    vertical light without Fresnel), and what lands on the floor square. `entering − landed`
    left the floor square or never reached the floor. Per channel for a 3-vector `ior`.
    """
    args = _prepare(height, depth, ior, light_dir, resolution, samples)
    _, entering, landed = _floor_caustics_jit(
        *args[:4], resolution=args[4], samples=args[5], fresnel=fresnel
    )
    return entering, landed
