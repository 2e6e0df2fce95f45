"""The exact reference for scene caustic maps: photons through the smooth surface into the scene.

The photons of `jaxcaustics.reference` (stratified-jittered entry points over the pool square,
`s²` per texel; the same strata and jitter), each traced exactly:

1. its sun line is cast against the spheres and meshes above the water down to the surface
   point where it meets the water (`reference._intersect`, safeguarded Newton on the smooth
   surface); if an object blocks it, the photon lands there, weight `1/T_flat` (the
   unrefracted sun, relative to flat water's transmission; 1 without Fresnel), at its entry
   point's texel (the blocked sun line's light-space chart);
2. otherwise it is refracted at the exact normal (`optics.transmit`, weight `T/T_flat`), and
   its first hit in the scene found exactly (`scene.intersect`); it lands on that receiver in
   the texel of the hit's light-space chart (`scene.light`).

`caustic_map_reference(...)[k]` is then `Σ weights in texel / s²` per receiver `k`: the
quantity `scene.caustic_map` approximates, with no footprints, no shared chart domains and no
corner splitting: each photon lands on exactly one receiver.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .. import reference as _ref
from .._checks import check_choice, check_square_field
from ..optics import DEFAULT_IOR, check_ior, check_light_dir, flat_transmittance, transmit
from ..surface import normal_components
from ..analytic import INTERPOLANTS, Surface
from .environment import above_water, sky_distance
from .intersect import intersect
from .light import light_frame, ray_chart


def _trace(surface, scene, x0, z0, frame, ior, fresnel: bool, march: int, newton: int):
    """Photons entering at `(x0, z0)`: `(receiver, u, v, weight)`."""
    l = frame.l
    (y, gx, gz), ax, az = _ref._intersect(surface, x0, z0, l, march, newton)
    p = (x0 + y * ax, y, z0 + y * az)
    blocked_by, _ = above_water(scene, p, frame, sky_distance(scene, l[1]))
    light = jnp.stack(l)
    t, w = transmit(l, normal_components(gx, gz), ior, fresnel=fresnel, light_dir=light)
    hit = intersect(scene, p, t)
    u, v, _ = ray_chart(p, t, hit.s, frame.t0)
    direct = (1.0 / flat_transmittance(light, ior)) if fresnel else 1.0
    blocked = blocked_by >= 0
    receiver = jnp.where(blocked, blocked_by, jnp.where(hit.hit, hit.receiver, -1))
    weight = jnp.where(blocked, direct, jnp.where(hit.hit, w, 0.0))
    return receiver, jnp.where(blocked, x0, u), jnp.where(blocked, z0, v), weight


@functools.partial(jax.jit, static_argnames=("resolution", "side", "fresnel", "march", "newton"))
def _histogram(surface, scene, light, ior, key, *, resolution, side, fresnel, march, newton):
    r = resolution
    m = r * side
    k = scene.n_receivers
    frame = light_frame(light, ior)
    batch, chunks = _ref._chunks(m)

    def body(hist, chunk):
        x0, z0, valid = _ref._batch_entry_points(key, *chunk, batch, m, light.dtype)
        receiver, u, v, w = _trace(surface, scene, x0, z0, frame, ior, fresnel, march, newton)
        j = jnp.floor((u + 1.0) * (0.5 * r))
        i = jnp.floor((v + 1.0) * (0.5 * r))
        inside = (i >= 0) & (i < r) & (j >= 0) & (j < r) & valid & (receiver >= 0)
        cell = jnp.where(inside, (receiver * r + i) * r + j, 0).astype(jnp.int32)
        return hist.at[cell].add(jnp.where(inside, w, 0.0)), None

    hist = jax.lax.scan(body, jnp.zeros((k * r * r,), light.dtype), chunks)[0]
    return hist.reshape(k, r, r) / (side * side)


def caustic_map_reference(height, scene, *, light_dir=None, ior=DEFAULT_IOR, resolution: int | None = None,
                          fresnel: bool = True, photons_per_pixel: int = 64, seed: int = 0,
                          interpolant: str = "bicubic"):
    """Scene caustic maps by exact photon tracing (the ground truth for `caustic_map`).

    **Arguments:** `height`: `(N, N)` heights (traced through the `interpolant`) or a
    `surfaces.Surface`; `scene`; `light_dir` (default `scene.light_dir`); scalar `ior`;
    `resolution` R (default N; required for a `Surface`); `fresnel`; `photons_per_pixel` `s²`
    (a perfect square); `seed`; `interpolant` as in `jaxcaustics.reference.floor_caustics`.

    **Returns:** `(K, R, R)` relative irradiance per receiver and light-space texel.
    """
    light = scene.light_dir if light_dir is None else light_dir
    check_light_dir(light)
    check_ior(ior)
    if np.ndim(ior) != 0:
        raise ValueError(f"ior must be a scalar here (one trace per channel), got shape {np.shape(ior)}")
    if not isinstance(fresnel, (bool, np.bool_)):
        raise TypeError(f"fresnel must be a bool, got {fresnel!r}")
    check_choice("interpolant", interpolant, INTERPOLANTS)
    if isinstance(height, Surface):
        if resolution is None:
            raise ValueError("resolution must be given when height is a Surface")
    else:
        check_square_field("height", height)
        resolution = np.shape(height)[0] if resolution is None else resolution
    if isinstance(resolution, bool) or int(resolution) != resolution or resolution < 2:
        raise ValueError(f"resolution must be an integer >= 2, got {resolution!r}")
    side = _ref._side(photons_per_pixel)
    surface = _ref._as_surface(height, interpolant)
    dtype = surface.dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    return _histogram(surface, scene, jnp.asarray(light, dtype), jnp.asarray(ior, dtype), jax.random.PRNGKey(seed),
                      resolution=int(resolution), side=side, fresnel=bool(fresnel),
                      march=_ref.MARCH_STEPS, newton=_ref.NEWTON_STEPS)
