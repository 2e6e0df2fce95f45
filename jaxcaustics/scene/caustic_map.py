"""Caustic maps of a whole scene: every receiver's light-space irradiance, shadows included.

The floor caustics' area-ratio method (`jaxcaustics.caustics`), generalised. For each corner
of the water mesh (`surface.corner_slopes`):

1. *Above the water*: the sun line into the corner is cast from high above against the
   spheres and meshes. If an object blocks it, the corner's light lands there, directly
   (weight `1/T_flat` with Fresnel: the unrefracted sun relative to what flat water
   transmits), at the corner's own entry point `(u, v)` (the blocked sun line's chart).
2. *Under the water*: otherwise the ray is refracted (`optics.transmit`, Fresnel relative to
   flat water) and its first hit in the scene found, exactly (`method="exact"`,
   `scene.intersect`) or by marching against the environment map (`method="march"`,
   `scene.march`); the hit's light-space chart gives the corner's `(u, v)`.

Each water cell carries the flux entering through it (its beam cross-section: the cell
projected along the sun onto `y = 0`) and deposits it over its footprint, the rectangle of
its four corners' `(u, v)`, with `footprint.box_splat`. The pool's floor and four walls are
splatted together into one map and then split by their light-space domains
(`light.pool_domains`): every light line meets the convex pool box once, so the domains tile
the chart, and a footprint across the floor–wall edge is divided by area, exactly as
`floor_caustics` clips at the floor's edge. **A cell whose corners hit different objects (or
the pool and an object) is split by corners**: each corner's quarter of the cell's flux
(times that corner's weight) goes to what that corner hit, over the cell's one footprint (the
chart is continuous across receivers). One `box_splat` for the pool and one per object.
Flux is conserved exactly; silhouettes are resolved to a quarter cell, antialiased. Since
every receiver shares the light-space chart, flat water with no occluder gives exactly 1 in
every lit texel of every receiver and 0 behind an occluder, and waves bend the light around
it: the shadows move with the waves.

Maps are `(K, R, R)` (K receivers, `Scene.receiver_names()`), each texel the flux reaching
that receiver in that texel divided by what the flat-water beam delivers per texel.
A renderer reads a fragment's value at its light-space `(u, v)` (`LightFrame.below`/`above`),
after the shadow-map depth test against the `EnvironmentMap` (a receiver's back side shares
the texel of its lit front).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .. import grid
from .._checks import check_choice, check_square_field, concrete
from .._kernels import cell_area, cell_mean, materialized
from ..footprint import box_splat
from ..optics import DEFAULT_IOR, check_ior, check_light_dir, flat_transmittance, transmit
from ..surface import check_lit_surface, corner_slopes, normal_components
from .environment import EnvironmentMap, _environment, above_water, sky_distance
from .intersect import intersect
from .light import light_frame, pool_domains, ray_chart, to_pixels
from .march import march

METHODS = ("exact", "march")


def _corner_rays(height, frame, ior, fresnel: bool):
    """Water-mesh corners `(x, h, z)`, their refracted directions and transmitted weights
    (relative to flat water), and their entry points `(ex, ez)` on `y = 0` along the sun."""
    n = height.shape[-1]
    coords = -1.0 + jnp.arange(n + 1, dtype=height.dtype) * grid.spacing(n)
    z, x = coords[:, None] + 0 * coords[None, :], coords[None, :] + 0 * coords[:, None]
    h, gx, gz = corner_slopes(height)
    l = frame.l
    light = jnp.stack(l)
    t, trans = transmit(l, normal_components(gx, gz), ior, fresnel=fresnel, light_dir=light)
    ex = x - h / l[1] * l[0]
    ez = z - h / l[1] * l[2]
    return (x, h, z), t, trans, (ex, ez)


def _group_flux(receiver, weight, entry, scene):
    """Each cell's flux per splat group, `(G, N, N)`: the cell's entry area times the mean of
    its four corners' weights, each corner's quarter credited to the group of the receiver it
    hit. Groups: the pool (floor and walls together: their light-space domains are disjoint,
    `light.pool_domains` splits them) if present, then each object."""
    offset = scene.object_offset
    group = jnp.where(receiver < offset, jnp.where(receiver >= 0, 0, -1), receiver - offset + (1 if scene.pool else 0))
    count = (1 if scene.pool else 0) + scene.n_receivers - offset
    return jnp.stack([entry * cell_mean(jnp.where(group == g, weight, 0.0)) for g in range(count)])


def _corner_hits(height, scene, light, ior, env, fresnel: bool, method: str, steps, refine, valid):
    """Per corner: light-space `(u, v)`, receiver id and weight; per cell: entry area (world).

    The ray casts are materialised (`valid`: see `_kernels.materialized`): XLA would otherwise
    repeat them in every consumer (measured: 0.5 ms of 2 at N = 256 on the default scene)."""
    frame = light_frame(light, ior) if env is None else env.frame
    corner, t, trans, (ex, ez) = _corner_rays(height, frame, ior, fresnel)
    if method == "exact":
        def casts(corner, t, scene):
            blocked_by, _ = above_water(scene, corner, frame, sky_distance(scene, frame.l[1]))
            hit = intersect(scene, corner, t)
            return blocked_by, hit.s, hit.receiver, hit.hit

        blocked_by, s, receiver, lands = materialized(casts, valid, corner, t, scene)
        u, v, _ = ray_chart(corner, t, s, frame.t0)
    else:
        def casts(corner, t, ex, ez, env, scene):
            return march(env, scene, corner, t, (ex, ez), steps, refine)

        blocked_by, u, v, receiver, lands = materialized(casts, valid, corner, t, ex, ez, env, scene)
    direct = (1.0 / flat_transmittance(jnp.stack(frame.l), ior)) if fresnel else 1.0
    blocked = blocked_by >= 0
    u = jnp.where(blocked, ex, u)
    v = jnp.where(blocked, ez, v)
    receiver = jnp.where(blocked, blocked_by, jnp.where(lands, receiver, -1))
    weight = jnp.where(blocked, direct, jnp.where(lands, trans, 0.0))
    entry = jnp.maximum(cell_area(ex, ez), 0.0)
    return u, v, receiver, weight, entry


def _scene_map(height, scene, light, ior, env, resolution: int, fresnel: bool, method: str, steps: int,
               refine: int):
    """Traced core for one scalar `ior`: `(maps (K, R, R), entering flux, landed flux (K,))`,
    fluxes in world areas of flat-water-equivalent irradiance."""
    r = resolution
    valid = (scene.depth > 0) & (height[0, 0] == height[0, 0])

    def hits(h, s, l, i, e):
        return _corner_hits(h, s, l, i, e, fresnel, method, steps, refine, valid)

    def fields(h, s, l, i, e):
        # Materialised once: XLA would otherwise recompute the ray casts in every consumer.
        u, v, receiver, weight, entry = materialized(hits, valid, h, s, l, i, e)
        px, pz = to_pixels(u, v, r)
        return px, pz, _group_flux(receiver, weight, entry, s) / grid.spacing(r) ** 2

    px, pz, flux = materialized(fields, valid, height, scene, light, ior, env)
    taps = -(-r // height.shape[-1]) + 2
    maps = jax.vmap(lambda f: box_splat(px, pz, f, r, taps, valid=valid))(flux)
    if scene.pool:
        frame = light_frame(light, ior) if env is None else env.frame
        # Materialised: fused into the product and the concatenation, XLA recomputes the
        # domains per output element (measured 1.8 ms of 6 at R = 256; 0.4 ms computed once).
        domains = materialized(lambda f, d: pool_domains(f, d, r), valid, frame, scene.depth)
        maps = jnp.concatenate([maps[0][None] * domains, maps[1:]])
    pixel_area = grid.spacing(r) ** 2
    return maps, jnp.sum(flux) * pixel_area, jnp.sum(maps, axis=(1, 2)) * pixel_area


def _caustic_map(height, scene, light, ior, env, resolution, fresnel, method, steps, refine):
    if method == "march" and env is None:
        env = _environment(scene, light, ior, resolution) if ior.ndim == 0 else jax.vmap(
            lambda i: _environment(scene, light, i, resolution))(ior)

    def core(i, e):
        return _scene_map(height, scene, light, i, e, resolution, fresnel, method, steps, refine)

    if ior.ndim == 0:
        return core(ior, env)
    maps, entering, landed = jax.vmap(core)(ior, env)
    return jnp.moveaxis(maps, 0, -1), entering, jnp.moveaxis(landed, 0, -1)


_caustic_map_jit = jax.jit(_caustic_map, static_argnames=("resolution", "fresnel", "method", "steps", "refine"))


def _prepare(height, scene, light_dir, ior, resolution, method, fresnel, environment, steps, refine):
    if np.ndim(height) != 2:
        raise ValueError(f"height must be a 2-D (N, N) array, got shape {np.shape(height)}")
    check_square_field("height", height)
    from .scene import Scene

    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a Scene, got {type(scene).__name__}")
    light = scene.light_dir if light_dir is None else light_dir
    check_light_dir(light)
    check_ior(ior)
    check_choice("method", method, METHODS)
    if not isinstance(fresnel, (bool, np.bool_)):
        raise TypeError(f"fresnel must be a bool, got {fresnel!r}")
    check_lit_surface(height, scene.floor_clearance() if scene.pool else None, light)
    n = np.shape(height)[0]
    resolution = n if resolution is None else resolution
    if isinstance(resolution, bool) or int(resolution) != resolution or resolution < 2:
        raise ValueError(f"resolution must be an integer >= 2, got {resolution!r}")
    for name, value, low in (("steps", steps, 1), ("refine", refine, 0)):
        if isinstance(value, bool) or int(value) != value or value < low:
            raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
    if environment is not None:
        if method != "march":
            raise ValueError("environment is only used by method='march'")
        if not isinstance(environment, EnvironmentMap):
            raise TypeError(f"environment must be an EnvironmentMap, got {type(environment).__name__}")
        shape = environment.depth.shape
        if (np.ndim(ior) == 0) != (len(shape) == 2):
            raise ValueError(f"environment has shape {shape}: it needs a leading channel axis of 3 "
                             "exactly when ior is a 3-vector (environment_map(scene, R, ior=ior))")
        want = light_frame(jnp.asarray(light, jnp.result_type(float)), jnp.asarray(ior, jnp.result_type(float))).t0
        have = environment.frame.t0
        if all(concrete(a) is not None for a in (*want, *have)) and not np.allclose(
                np.asarray(jnp.stack(have)), np.asarray(jnp.stack(want)), atol=1e-5):
            raise ValueError("environment was built for another light_dir or ior than this call's: "
                             "rebuild it with environment_map(scene, R, ior=ior, light_dir=light_dir)")
    height = jnp.asarray(height)
    if not jnp.issubdtype(height.dtype, jnp.floating):
        height = height.astype(jnp.result_type(float))
    dtype = height.dtype
    return height, jnp.asarray(light, dtype), jnp.asarray(ior, dtype), int(resolution)


def caustic_map(height, scene, *, light_dir=None, ior=DEFAULT_IOR, resolution: int | None = None,
                method: str = "exact", fresnel: bool = True, environment: EnvironmentMap | None = None,
                steps: int = 8, refine: int = 2):
    """Light-space caustic maps of every receiver of `scene` (see the module docstring).

    **Arguments:**

    - `height`: `(N, N)` water heights at cell centres (world units, row along z).
    - `scene`: a `Scene` (its geometry is differentiable).
    - `light_dir`: `(3,)` sun direction, pointing down; default `scene.light_dir`.
    - `ior`: water's index of refraction, or `(3,)` for one map per colour channel.
    - `resolution`: static R of each `(R, R)` light map over `u, v ∈ [−1, 1]`; default N.
    - `method`: static, `"exact"` (exact ray–scene intersection) or `"march"` (march against
      the `environment` map: `steps` coarse samples over the objects' depth range, then
      `refine` safeguarded secant steps, `scene.march`; `steps=50, refine=0` is the paper's
      fixed-step march; the default 8 + 2 is as accurate as it on the default scene).
    - `fresnel`: static, include Fresnel transmittance (relative to flat water).
    - `environment`: an `environment_map(scene, R_env, ior=ior)` to reuse across frames
      (`method="march"`; any resolution, finer resolves receiver edges better; computed per
      call at `R` if omitted).

    **Returns:** `(K, R, R)` relative irradiance per receiver and light-space texel (flat water
    with no occluder → exactly 1 where lit, 0 in shadow), or `(K, R, R, 3)` for a 3-vector
    `ior`. Differentiable in `height`, `light_dir`, `ior` and the scene's geometry (except
    through the piecewise-constant receiver assignment of each cell: a silhouette moving
    across cells has no gradient).
    """
    h, light, i, r = _prepare(height, scene, light_dir, ior, resolution, method, fresnel, environment,
                              steps, refine)
    return _caustic_map_jit(h, scene, light, i, environment, resolution=r, fresnel=bool(fresnel),
                            method=method, steps=int(steps), refine=int(refine))[0]


def caustic_flux(height, scene, **kwargs):
    """The flux budget of `caustic_map` (same arguments): `(entering, landed)`, world areas of
    flat-water-equivalent flux: what enters through the water (or lands directly on objects
    above it), and what lands on each receiver's map, `(K,)` (`(3,)`/`(K, 3)` per channel).
    `entering − sum(landed)` left the light-space square [−1, 1]² or hit nothing."""
    light_dir = kwargs.pop("light_dir", None)
    ior = kwargs.pop("ior", DEFAULT_IOR)
    resolution = kwargs.pop("resolution", None)
    method = kwargs.pop("method", "exact")
    fresnel = kwargs.pop("fresnel", True)
    environment = kwargs.pop("environment", None)
    steps, refine = kwargs.pop("steps", 8), kwargs.pop("refine", 2)
    if kwargs:
        raise TypeError(f"unexpected arguments {sorted(kwargs)}")
    h, light, i, r = _prepare(height, scene, light_dir, ior, resolution, method, fresnel, environment,
                              steps, refine)
    _, entering, landed = _caustic_map_jit(h, scene, light, i, environment, resolution=r,
                                           fresnel=bool(fresnel), method=method, steps=int(steps),
                                           refine=int(refine))
    return entering, landed
