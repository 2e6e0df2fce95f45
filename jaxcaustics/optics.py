"""Geometric optics at the air–water interface: the sun, Snell refraction, Fresnel.

Directions point the way light travels (the default sun is `(0, -1, 0)`); normals point up,
out of the water.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._checks import as_float_array, check_scalar, concrete

DEFAULT_IOR = 1.333
"""Water's index of refraction (air = 1)."""

MIN_LIGHT_ELEVATION = 1e-3
"""Smallest accepted `-l_y` of the unit light direction: grazing light is refused."""


def check_light_dir(light_dir) -> None:
    """Raise unless `light_dir` is a 3-vector; if concrete, finite and pointing down.

    `ValueError` for the shape and values, `TypeError` for non-numeric input."""
    v = as_float_array("light_dir", light_dir, shape=(3,))
    c = concrete(v)
    if c is None:
        return
    norm = np.linalg.norm(c)
    if norm == 0 or -c[1] / norm < MIN_LIGHT_ELEVATION:
        raise ValueError(
            f"light_dir must point down into the water (y component < -{MIN_LIGHT_ELEVATION} "
            f"of its length); got {c}: upward or parallel light never enters the pool"
        )


def check_ior(ior) -> None:
    """Raise unless `ior` is a scalar or 3-vector (r, g, b); if concrete, finite and ≥ 1.

    An index below 1 (water less dense than air) would reflect light totally at the surface
    from above: nothing in this package models that, so it is refused."""
    v = as_float_array("ior", ior)
    if v.ndim > 1 or (v.ndim == 1 and v.shape != (3,)):
        raise ValueError(f"ior must be a scalar or a 3-vector (r, g, b), got shape {v.shape}")
    c = concrete(v)
    if c is not None and np.any(c < 1):
        raise ValueError(f"ior must be finite and >= 1 (air is 1, water 1.333), got {c}")


def check_depth(depth) -> None:
    """Raise unless `depth` is a scalar; if concrete, finite and > 0 (`TypeError` if not numeric)."""
    check_scalar("depth", depth, gt=0)


def unit(v: jnp.ndarray) -> jnp.ndarray:
    """`v / |v|` along the last axis."""
    return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True))


def refract_components(d, n, ior):
    """Snell refraction through an interface, one component per array.

    The one implementation of Snell's law in the package (`refract` stacks it; the caustic
    maps, the reference tracer and the renderer call it directly: on XLA CPU, `(…, 3)` dot
    products are reductions that run slowly forward and backward, separate components fuse).

    **Arguments:**

    - `d`: `(dx, dy, dz)`, unit directions of travel, arrays broadcastable against each other.
    - `n`: `(nx, ny, nz)`, unit normals pointing against `d` (towards where `d` comes from).
    - `ior`: the relative index `n_behind / n_in_front` (scalar or broadcastable): from air
      into water `ior ≥ 1` (1.333), with no total internal reflection; from water into air
      `1/1.333`, and beyond the critical angle `cos_t = 0`: total internal reflection, where
      `fresnel_transmittance` is exactly 0 and `t` is meaningless.

    **Returns:** `((tx, ty, tz), cos_i, cos_t)`: the unit refracted direction and the cosines of
    the incidence and refraction angles. `cos_i ≤ 0` means the facet faces away from `d`.
    """
    (dx, dy, dz), (nx, ny, nz) = d, n
    eta = 1.0 / ior
    cos_i = -(dx * nx + dy * ny + dz * nz)
    sin_t2 = eta * eta * jnp.maximum(0.0, 1.0 - cos_i * cos_i)
    # Clamped (total internal reflection) with a gradient that stays finite there.
    inside = sin_t2 < 1.0
    cos_t = jnp.where(inside, jnp.sqrt(jnp.where(inside, 1.0 - sin_t2, 1.0)), 0.0)
    k = eta * cos_i - cos_t
    return (eta * dx + k * nx, eta * dy + k * ny, eta * dz + k * nz), cos_i, cos_t


def refract(d: jnp.ndarray, n: jnp.ndarray, ior) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Snell refraction of unit directions `d` (…, 3) entering water through unit normals `n`.

    `n` points against `d` (up, out of the water); `refract_components` on stacked vectors.

    **Returns:** `(t, cos_i, cos_t)`: unit refracted directions (…, 3), and the cosines of the
    incidence and refraction angles (…,).
    """
    d, n = jnp.broadcast_arrays(jnp.asarray(d), jnp.asarray(n))
    t, cos_i, cos_t = refract_components(
        (d[..., 0], d[..., 1], d[..., 2]), (n[..., 0], n[..., 1], n[..., 2]), ior
    )
    return jnp.stack(t, axis=-1), cos_i, cos_t


def fresnel_transmittance(cos_i, cos_t, ior) -> jnp.ndarray:
    """Unpolarised Fresnel power transmittance from air into a medium of index `ior`.

    `T = 1 − (r_s² + r_p²)/2` with `r_s = (cos_i − η cos_t)/(cos_i + η cos_t)` and
    `r_p = (η cos_i − cos_t)/(η cos_i + cos_t)`, `η = ior`.
    """
    rs = (cos_i - ior * cos_t) / (cos_i + ior * cos_t)
    rp = (ior * cos_i - cos_t) / (ior * cos_i + cos_t)
    return 1.0 - 0.5 * (rs * rs + rp * rp)


def flat_transmittance(light_dir, ior) -> jnp.ndarray:
    """Fresnel transmittance of the sun through flat water (the normalisation of floor maps)."""
    l = unit(jnp.asarray(light_dir))
    _, cos_i, cos_t = refract_components((l[0], l[1], l[2]), (0.0, 1.0, 0.0), ior)
    return fresnel_transmittance(cos_i, cos_t, ior)


def transmit(d, n, ior, *, fresnel: bool = True, light_dir=None):
    """Refract sun rays into the water and weigh them: the surface stage of every caustic map.

    **Arguments:** `d`, `n`, `ior` as for `refract_components`; `fresnel` (static): weigh by
    the Fresnel transmittance, else by 1; `light_dir`: with `fresnel`, the `(3,)` sun direction
    whose flat-water transmittance normalises the weight (`None`: the bare transmittance).

    **Returns:** `(t, weight)`: the refracted direction `(tx, ty, tz)` and the transmitted
    power (relative to flat water's when `light_dir` is given: flat water then weighs exactly
    1), `0` where the facet faces away from the sun (`cos_i ≤ 0`: in its own shadow).
    """
    t, cos_i, cos_t = refract_components(d, n, ior)
    if not fresnel:
        weight = jnp.ones_like(cos_i)
    elif light_dir is None:
        weight = fresnel_transmittance(cos_i, cos_t, ior)
    else:
        weight = fresnel_transmittance(cos_i, cos_t, ior) / flat_transmittance(light_dir, ior)
    return t, jnp.where(cos_i > 0, jnp.maximum(weight, 0.0), 0.0)
