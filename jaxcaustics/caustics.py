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

Two ways to deposit a footprint's flux (the static `method`):

- `"box"` (default): each cell's footprint becomes the axis-aligned rectangle of its mean
  extents, integrated exactly against the pixel boxes (`jaxcaustics.footprint.box_splat`).
  Flat water is exactly 1.0 for any `N` and `R`, nothing aliases, and what lands outside the
  floor square is lost exactly. `samples > 1` first subdivides each cell bilinearly.
- `"points"`: `samples × samples` quadrature points per cell at the sub-cell centres, each
  splatted bilinearly (tent filter). Cheaper per point, but the point lattice aliases against
  the pixels where footprints are stretched; flat water is exactly 1.0 only when `N·samples`
  is a multiple of `R`. Splat weights past the floor's edge are folded back onto the edge pixel.
- `"triangles"`: each cell's two refracted triangles with their exact pixel-box overlaps
  (`jaxcaustics.triangles`): right where footprints shear or fold; reverse mode only.

`refine=f` first resamples the heights on the `(f·N)²` grid by their cubic B-spline interpolant
(`jaxcaustics._refine`), so that footprints follow the curvature between the samples (two
matrix products: both modes of differentiation, as the `"box"` method has).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

from . import grid
from ._kernels import cell_area, cell_corners, cell_mean, forward_only_active, linear_call, materialized
from ._refine import refine as refine_heights
from ._splat import splat_cells
from .footprint import box_splat
from .triangles import triangle_areas, triangle_splat
from ._checks import (
    as_float_array,
    check_bool,
    check_choice,
    check_grid_size,
    check_int,
    check_square_field,
)
from .optics import (
    DEFAULT_IOR,
    check_depth,
    check_ior,
    check_light_dir,
    flat_transmittance,
    refract_components,
    transmit,
    unit,
)
from .scene.intersect import horizontal_plane
from .surface import check_lit_surface, corner_slopes, normal_components

DEFAULT_LIGHT = (0.0, -1.0, 0.0)
METHODS = ("box", "points", "triangles")


MODEL_REFINE_MAX_N = 128
"""`model_refine(n)` refines water grids up to this size."""


def model_refine(n: int) -> int:
    """The cubic refinement (`floor_caustics(refine=…)`) with which the droplet fits model
    caustics (`inverse.render_drops`) and `jaxcaustics simulate --caustics` writes them: 2
    for water grids up to `MODEL_REFINE_MAX_N`², 1 above.

    At 128² water the bilinear mesh's strength bias is what fails fits to photon-traced
    targets: a drop's best-fitting strength against the exact tracer's caustic is up to 12.6 %
    high unrefined, 3.9 % refined (three 128² pools, each drop's strength scanned); the test
    suite's caustic error at 128² → 256² is 9.9 % unrefined, 4.6 % refined. At 256² the bias is
    ≤ 5 % unrefined, and refining would cost 4× the forward map."""
    return 2 if n <= MODEL_REFINE_MAX_N else 1


def default_samples(n: int, resolution: int, method: str = "points") -> int:
    """Subdivisions per cell side: 1 for `"box"` and `"triangles"` (their windows grow with
    `R/N` instead); for
    `"points"` at least one point per map pixel, with flat water exact where possible:

    The smallest multiple of `R / gcd(N, R)` that is `≥ ceil(R / N)` (so `N·samples` is a
    multiple of `R`), unless that exceeds `4·ceil(R / N)`; then `ceil(R / N)`.
    """
    if method in ("box", "triangles"):
        return 1
    need = -(-resolution // n)
    lattice = resolution // math.gcd(n, resolution)
    exact = lattice * -(-need // lattice)
    return exact if exact <= 4 * need else need


def _refract_corners(height, depth, ior, light, fresnel: bool):
    """Floor hits, entry points and transmitted flux density of every mesh corner.

    The pipeline's stages, each a shared primitive: corner slopes and normals
    (`surface`), refraction and Fresnel weight (`optics.transmit`), the floor hit
    (`scene.intersect.horizontal_plane`).
    """
    return _refract_slopes(*corner_slopes(height), depth, ior, light, fresnel)


def _refract_slopes(h, gx, gz, depth, ior, light, fresnel: bool):
    """`_refract_corners` from the corner heights and slopes `(h, gx, gz)`, `(N+1, N+1)` each
    (`surface.corner_slopes`): elementwise per corner."""
    n = h.shape[-1] - 1
    coords = -1.0 + jnp.arange(n + 1, dtype=h.dtype) * grid.spacing(n)
    z, x = coords[:, None], coords[None, :]
    l = (light[0], light[1], light[2])
    t, trans = transmit(l, normal_components(gx, gz), ior, fresnel=fresnel, light_dir=light)
    s, hits = horizontal_plane((x, h, z), t, -depth)
    floor_x = x + s * t[0]
    floor_z = z + s * t[2]
    return (floor_x, floor_z), _entry_points(h, light), trans, hits


def _entry_points(h, light):
    """Where the ray through each corner (heights `h`, `(N+1, N+1)`) crossed y = 0 (the
    beam's entry plane): `(x, z)`, world units."""
    n = h.shape[-1] - 1
    coords = -1.0 + jnp.arange(n + 1, dtype=h.dtype) * grid.spacing(n)
    z, x = coords[:, None], coords[None, :]
    return x - h / light[1] * light[0], z - h / light[1] * light[2]


def _subdivide(corner_values, samples: int):
    """Bilinear refinement of an `(N+1, N+1)` corner lattice to `(N·samples+1, N·samples+1)`."""
    if samples == 1:
        return corner_values
    n = corner_values.shape[0] - 1
    u = jnp.arange(n * samples + 1) / samples
    i = jnp.minimum(jnp.floor(u).astype(jnp.int32), n - 1)
    f = (u - i).astype(corner_values.dtype)
    rows = corner_values[i] * (1 - f)[:, None] + corner_values[i + 1] * f[:, None]
    return rows[:, i] * (1 - f)[None, :] + rows[:, i + 1] * f[None, :]


def _corner_fields(height, depth, ior, light, resolution: int, fresnel: bool):
    """Per corner: floor hits in pixel units, transmittance, landing weight; per cell: entry area."""
    *rays, ex, ez = _corner_rays(*corner_slopes(height), depth, ior, light, resolution, fresnel)
    return (*rays, _entry_area(ex, ez, resolution))


def _corner_rays(h, gx, gz, depth, ior, light, resolution: int, fresnel: bool):
    """Per corner, from its height and slopes: floor hits in pixel units, transmittance,
    landing weight, entry point (world units). Elementwise."""
    (fx, fz), (ex, ez), trans, hits = _refract_slopes(h, gx, gz, depth, ior, light, fresnel)
    pixel = grid.spacing(resolution)
    px = (fx + 1.0) / pixel - 0.5
    pz = (fz + 1.0) / pixel - 0.5
    return px, pz, trans, jnp.where(hits, trans, 0.0), ex, ez


def _tie(x):
    """The weight JAX's `maximum(x, 0)` gives `x`'s cotangent: 1 above 0, ½ at 0, 0 below."""
    return jnp.where(x > 0, 1.0, jnp.where(x == 0, 0.5, 0.0)).astype(x.dtype)


def _rays_cotangent(h, gx, gz, depth, ior, light, resolution: int, fresnel: bool, cts):
    """The pullback of `_corner_rays` to the corner heights and slopes `(d h, d gx, d gz)`,
    the optics `(depth, ior, light)` held fixed, in closed form, from the cotangents of
    `(px, pz, trans, landing, ex, ez)`; elementwise per corner, every factor as JAX's own
    pullback has it (the clamps' ½ at ties included).

    JAX's pullback of the refraction chain (normal, Snell, Fresnel, floor hit) is correct
    but XLA CPU splits it into ~30 loops over the corners, one per expensive (divide, square
    root) value with several users; this has a handful, in the order of the chain:
    floor hit → Fresnel weight → refracted direction → Snell's cosines → normal → slopes.
    """
    c_px, c_pz, c_trans, c_landing, c_ex, c_ez = cts
    lx, ly, lz = light[0], light[1], light[2]
    q = 1.0 + gx * gx + gz * gz
    inv = 1.0 / jnp.sqrt(q)  # as `surface.normal_components`
    nx, ny, nz = -gx * inv, inv, -gz * inv
    (tx, ty, tz), cos_i, cos_t = refract_components((lx, ly, lz), (nx, ny, nz), ior)
    # The floor hit (`scene.intersect.horizontal_plane` from (x, h, z) along t to y = -depth).
    towards = jnp.where(h > -depth, ty < 0, ty > 0)
    den = jnp.where(towards, ty, -1.0)
    s = (-depth - h) / den
    hits = towards & (s > 0)
    pixel = grid.spacing(resolution)
    c_fx, c_fz = c_px / pixel, c_pz / pixel
    c_s = c_fx * tx + c_fz * tz
    c_tx, c_tz = c_fx * s, c_fz * s
    c_ty = jnp.where(towards, -c_s * s / den, 0.0)
    c_h = -c_s / den - (c_ex * lx + c_ez * lz) / ly
    # The transmitted weight (`optics.transmit`): `trans`, and `landing` where the ray lands.
    c_cos_i = c_cos_t = 0.0
    if fresnel:
        a = cos_i + ior * cos_t
        b = ior * cos_i + cos_t
        rs = (cos_i - ior * cos_t) / a
        rp = (ior * cos_i - cos_t) / b
        flat = flat_transmittance(light, ior)
        weight = (1.0 - 0.5 * (rs * rs + rp * rp)) / flat
        c_weight = jnp.where(cos_i > 0, (c_trans + jnp.where(hits, c_landing, 0.0)) * _tie(weight), 0.0)
        # T = 1 − (rs² + rp²)/2: ∂rs/∂cos_i = 2η cos_t / a², ∂rs/∂cos_t = −2η cos_i / a², rp alike.
        w = (-2.0 * ior / flat) * c_weight * (rs / (a * a) + rp / (b * b))
        c_cos_i, c_cos_t = cos_t * w, -cos_i * w
    # t = η l + k n with k = η cos_i − cos_t (`optics.refract_components`).
    eta = 1.0 / ior
    k = eta * cos_i - cos_t
    c_k = c_tx * nx + c_ty * ny + c_tz * nz
    c_cos_i = c_cos_i + eta * c_k
    c_cos_t = c_cos_t - c_k
    # cos_t = √(1 − η²·max(0, 1 − cos_i²)) where no total internal reflection, else 0.
    sin_t2 = eta * eta * jnp.maximum(0.0, 1.0 - cos_i * cos_i)
    inside = sin_t2 < 1.0
    c_sin_t2 = jnp.where(inside, -0.5 * c_cos_t / jnp.where(inside, cos_t, 1.0), 0.0)
    c_cos_i = c_cos_i - 2.0 * eta * eta * cos_i * _tie(1.0 - cos_i * cos_i) * c_sin_t2
    # cos_i = −l·n; n = (−gx, 1, −gz)/√q.
    c_nx = k * c_tx - lx * c_cos_i
    c_ny = k * c_ty - ly * c_cos_i
    c_nz = k * c_tz - lz * c_cos_i
    c_inv = -gx * c_nx + c_ny - gz * c_nz
    c_q = -0.5 * inv / q * c_inv
    return c_h, -inv * c_nx + 2.0 * gx * c_q, -inv * c_nz + 2.0 * gz * c_q


def _entry_area(ex, ez, resolution: int):
    """Beam cross-section of each cell in pixel areas; back-facing (self-shadowed) cells: none."""
    pixel = grid.spacing(resolution)
    return jnp.maximum(cell_area(ex, ez), 0.0) / (pixel * pixel)


@functools.partial(jax.custom_jvp, nondiff_argnums=(5, 6, 7))
def _fields(height, depth, ior, light, valid, resolution: int, fresnel: bool, plain: bool):
    """`_corner_fields`, materialised (`valid` as for `_kernels.materialized`).

    Differentiated stage by stage (`_fields_cotangent`): JAX's own transpose of the whole
    stores ~45 corner arrays and XLA recomputes elementwise chains in every stencil
    neighbour; forward mode is JAX's JVP of `_corner_fields`."""
    fields = functools.partial(_corner_fields, resolution=resolution, fresnel=fresnel)
    return materialized(fields, valid, height, depth, ior, light)


@_fields.defjvp
def _fields_jvp(resolution, fresnel, plain, primals, tangents):
    height, depth, ior, light, valid = primals

    def fields(height, depth, ior, light):  # `_corner_fields`, and the slopes for reverse mode
        slopes = corner_slopes(height)
        *rays, ex, ez = _corner_rays(*slopes, depth, ior, light, resolution, fresnel)
        return (*rays, _entry_area(ex, ez, resolution)), slopes

    out, slopes = materialized(fields, valid, height, depth, ior, light)
    t_out = linear_call(_fields_tangent, _fields_cotangent, (resolution, fresnel), (*primals, slopes),
                        tangents[:4], plain=plain)
    return out, t_out


def _fields_tangent(statics, residuals, tangents):
    resolution, fresnel = statics
    *args, valid, _ = residuals
    fields = functools.partial(_corner_fields, resolution=resolution, fresnel=fresnel)
    return materialized(lambda a, t: jax.jvp(fields, a, t)[1], valid, tuple(args), tuple(tangents))


def _fields_cotangent(statics, residuals, cts, needed):
    """The transpose of `_fields_tangent`: `(d height, d depth, d ior, d light)` from the
    cotangents of `(px, pz, trans, landing, entry)`, in materialised stages (each stencil's
    transpose reads materialised arrays, so XLA recomputes nothing per neighbour): the entry
    points and the entry area's pullback per cell; the entry area's pullback to the corners;
    the pullback of the elementwise per-corner refraction (recomputed inside, fused) from the
    corner slopes of the forward run, in closed form (`_rays_cotangent`) unless an optics
    cotangent is needed too; the slopes' stencil."""
    resolution, fresnel = statics
    height, depth, ior, light, valid, slopes = residuals
    ct_px, ct_pz, ct_trans, ct_landing, ct_entry = cts
    pixel = grid.spacing(resolution)

    def entry_ct(h, light, ct):
        ex, ez = _entry_points(h, light)
        clipped = lambda a: jnp.maximum(a, 0.0) / (pixel * pixel)  # noqa: E731  (`_entry_area`)
        return ex, ez, jax.vjp(clipped, cell_area(ex, ez))[1](ct)[0]

    ex, ez, ct_area = materialized(entry_ct, valid, slopes[0], light, ct_entry)
    ct_ex, ct_ez = jax.vjp(cell_area, ex, ez)[1](ct_area)

    # Only the wanted optics cotangents (each is a reduction over the corners).
    want = tuple(needed[1:])

    def rays_ct(slopes, optics, ct):
        if not any(want):  # (the usual case: gradients in the heights alone)
            # One stacked output: XLA CPU then makes 8 fewer loops over the corners of the
            # closed form's shared chain than for three separate outputs (99 → 91 fusions).
            return (jnp.stack(_rays_cotangent(*slopes, *optics, resolution, fresnel, ct)),)

        def rays(s, *wanted):
            it = iter(wanted)
            d, i, l = (next(it) if w else o for w, o in zip(want, optics))
            return _corner_rays(*s, d, i, l, resolution, fresnel)

        return jax.vjp(rays, slopes, *(o for w, o in zip(want, optics) if w))[1](ct)

    ct_slopes, *wanted = materialized(
        rays_ct, valid, slopes, (depth, ior, light), (ct_px, ct_pz, ct_trans, ct_landing, ct_ex, ct_ez)
    )
    if not any(want):
        ct_slopes = tuple(ct_slopes)
    it = iter(wanted)
    ct_depth, ct_ior, ct_light = (next(it) if w else jnp.zeros_like(o) for w, o in zip(want, (depth, ior, light)))
    ct_height = jax.vjp(corner_slopes, height)[1](ct_slopes)[0]
    return ct_height, ct_depth, ct_ior, ct_light


def _triangle_fields(height, depth, ior, light, resolution: int, fresnel: bool):
    """Per corner: floor hits and entry points in pixel units, transmittance, landing weight."""
    (fx, fz), (ex, ez), trans, hits = _refract_corners(height, depth, ior, light, fresnel)
    pixel = grid.spacing(resolution)
    to_pixels = lambda a: (a + 1.0) / pixel - 0.5  # noqa: E731
    return tuple(map(to_pixels, (fx, fz, ex, ez))) + (trans, jnp.where(hits, trans, 0.0))


def _triangle_map(height, depth, ior, light, valid, resolution: int, samples: int, fresnel: bool):
    """`"triangles"`: each (sub)cell's two triangles carry the flux entering through their
    water triangles (entry area × mean transmittance of their corners) onto their exact floor
    triangles. Returns the map and the transmitted flux in pixel areas."""
    fields = lambda h, d, i, l: _triangle_fields(h, d, i, l, resolution, fresnel)  # noqa: E731
    px, pz, ex, ez, trans, landing = (
        _subdivide(a, samples) for a in materialized(fields, valid, height, depth, ior, light)
    )
    # Back-facing (self-shadowed) entry triangles carry nothing.
    entry = jnp.maximum(triangle_areas(*cell_corners(ex), *cell_corners(ez)), 0.0)

    def per_triangle(c):
        c00, c01, c10, c11 = cell_corners(c)
        return jnp.stack([c00 + c01 + c11, c00 + c11 + c10]) / 3.0

    image = triangle_splat(px, pz, entry * per_triangle(landing), resolution,
                           -(-resolution // (height.shape[-1] * samples)) + 2, valid=valid)
    return image, jnp.sum(entry * per_triangle(trans))


def _floor_map(height, depth, ior, light_dir, resolution: int, samples: int, fresnel: bool, method: str,
               plain: bool = False):
    """Traced core for one scalar `ior`: `(map (R, R), transmitted flux, landed flux)`;
    static `plain`: the custom rules' tangents as plain JAX code (`_kernels.forward_only`).

    Fluxes are world areas of flat-water-equivalent irradiance.
    """
    light = unit(jnp.asarray(light_dir, height.dtype))
    # True for valid input, and never a constant XLA could fold (not even under an outer jit).
    valid = (depth > 0) & (height[0, 0] == height[0, 0])
    pixel_area = grid.spacing(resolution) ** 2
    if method == "triangles":
        image, transmitted = _triangle_map(height, depth, ior, light, valid, resolution, samples, fresnel)
        return image, transmitted * pixel_area, jnp.sum(image) * pixel_area
    px, pz, trans, landing, entry = _fields(height, depth, ior, light, valid, resolution, fresnel, plain)
    if method == "box":
        flux = jnp.repeat(jnp.repeat(entry * cell_mean(landing), samples, 0), samples, 1)
        taps = -(-resolution // (height.shape[-1] * samples)) + 2
        # Weights materialised inside `box_splat` (custom JVP: reverse mode is gathers).
        image = box_splat(
            _subdivide(px, samples), _subdivide(pz, samples), flux / samples**2, resolution, taps,
            valid=valid, plain_tangents=plain,
        )
        transmitted = jnp.sum(entry * cell_mean(trans))
    else:
        # Tent-splatted sub-cell points (`_splat.splat_cells`: materialised per sub-cell
        # pattern in a scan, custom JVP).
        image = splat_cells(px, pz, landing, entry / samples**2, samples, resolution)
        # The sub-cell centres are symmetric: their bilinear weights sum to S²/4 per corner.
        transmitted = jnp.sum(entry * cell_mean(trans))
    return image, transmitted * pixel_area, jnp.sum(image) * pixel_area


def _floor_caustics(height, depth, ior, light_dir, resolution, samples, fresnel, method="box", refine=1,
                    plain=False):
    height = refine_heights(height, refine)
    core = lambda i: _floor_map(height, depth, i, light_dir, resolution, samples, fresnel, method, plain)  # noqa: E731
    if jnp.ndim(ior) == 0:
        return core(ior)
    image, entering, landed = jax.vmap(core)(ior)
    return jnp.moveaxis(image, 0, -1), entering, landed


_floor_caustics_jit = jax.jit(
    _floor_caustics, static_argnames=("resolution", "samples", "fresnel", "method", "refine", "plain")
)


def _prepare(height, depth, ior, light_dir, resolution, samples, method, fresnel, refine=1):
    """Check arguments before any work; return arrays in a common float dtype and statics."""
    height = as_float_array("height", height, ndim=2)
    check_square_field("height", height)
    check_depth(depth)
    check_ior(ior)
    check_light_dir(light_dir)
    check_lit_surface(height, depth, light_dir)
    check_bool("fresnel", fresnel)
    check_choice("method", method, METHODS)
    refine = check_int("refine", refine, minimum=1)
    n = height.shape[0]
    resolution = check_grid_size("resolution", n if resolution is None else resolution)
    samples = check_int("samples", default_samples(n * refine, resolution, method) if samples is None else samples,
                        minimum=1)
    dtype = height.dtype
    return (
        height,
        jnp.asarray(depth, dtype),
        jnp.asarray(ior, dtype),
        jnp.asarray(light_dir, dtype),
        resolution,
        samples,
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
    method: str = "box",
    refine: int = 1,
):
    """Caustics that the water throws on a flat pool floor (the paper's area-ratio method).

    **Arguments:**

    - `height`: `(N, N)` water heights at cell centres, world units (row `i` along z).
    - `depth`: scalar > 0, the floor is the plane `y = -depth` (world units).
    - `ior`: water's index of refraction, scalar, or a 3-vector `(r, g, b)` for dispersion.
    - `light_dir`: `(3,)` sun direction (the way light travels, pointing down), any length.
    - `resolution`: static R of the `(R, R)` floor map over `x, z ∈ [-1, 1]`; default N.
    - `fresnel`: static; include Fresnel transmittance (relative to flat water's).
    - `samples`: static subdivisions per water-cell side; default `default_samples(N, R,
      method)` (more: finer footprints, slower).
    - `method`: static, `"box"` (default; exact-area rectangles), `"triangles"` (each cell's two
      refracted triangles, exact overlaps; reverse-mode differentiable only) or `"points"`
      (tent-splatted quadrature points); see the module docstring.
    - `refine`: static integer ≥ 1; first resample the heights on the `(refine·N)²` grid by
      their cubic B-spline interpolant (mirrored at the pool edge: the smooth surface the
      samples stand for, `jaxcaustics._refine`), so that footprints follow the curvature
      between samples. Costs about what `refine·N` water costs.

    **Returns:** `(R, R)` floor irradiance relative to what flat water gives a lit point
    (flat water → exactly 1.0, 0 where no light arrives), or `(R, R, 3)` for a 3-vector `ior`.
    Differentiable in `height`, `depth`, `ior` and `light_dir`; vmap-able over heights.
    """
    args = _prepare(height, depth, ior, light_dir, resolution, samples, method, fresnel, refine)
    return _floor_caustics_jit(
        *args[:4], resolution=args[4], samples=args[5], fresnel=fresnel, method=method, refine=refine,
        plain=forward_only_active(),
    )[0]


def floor_flux(
    height,
    *,
    depth=1.0,
    ior=DEFAULT_IOR,
    light_dir=DEFAULT_LIGHT,
    resolution: int | None = None,
    fresnel: bool = True,
    samples: int | None = None,
    method: str = "box",
    refine: int = 1,
):
    """The flux budget of `floor_caustics` (same arguments).

    **Returns:** `(entering, landed)`, world areas of flat-water-equivalent flux: what enters
    through the pool square (transmitted, relative to flat water; `4.0` for any water under
    vertical light without Fresnel), and what lands on the floor square. `entering − landed`
    left the floor square or never reached the floor. Per channel for a 3-vector `ior`.
    """
    args = _prepare(height, depth, ior, light_dir, resolution, samples, method, fresnel, refine)
    _, entering, landed = _floor_caustics_jit(
        *args[:4], resolution=args[4], samples=args[5], fresnel=fresnel, method=method, refine=refine,
        plain=forward_only_active(),
    )
    return entering, landed
