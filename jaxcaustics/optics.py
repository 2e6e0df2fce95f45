"""Geometric optics at the air–water interface: the sun, Snell refraction, Fresnel.

Directions point the way light travels (the default sun is `(0, -1, 0)`); normals point up,
out of the water.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._checks import concrete

DEFAULT_IOR = 1.333
"""Water's index of refraction (air = 1)."""

MIN_LIGHT_ELEVATION = 1e-3
"""Smallest accepted `-l_y` of the unit light direction: grazing light is refused."""


def check_light_dir(light_dir) -> None:
    """Raise `ValueError` unless a concrete `light_dir` is a finite 3-vector pointing down."""
    if np.shape(light_dir) != (3,):
        raise ValueError(f"light_dir must be a 3-vector (x, y, z), got shape {np.shape(light_dir)}")
    c = concrete(light_dir)
    if c is None:
        return
    if not np.all(np.isfinite(c)):
        raise ValueError(f"light_dir must be finite, got {c}")
    norm = np.linalg.norm(c)
    if norm == 0 or -c[1] / norm < MIN_LIGHT_ELEVATION:
        raise ValueError(
            f"light_dir must point down into the water (y component < -{MIN_LIGHT_ELEVATION} "
            f"of its length); got {c}: upward or parallel light never enters the pool"
        )


def check_ior(ior) -> None:
    """Raise unless a concrete `ior` is a positive finite scalar or 3-vector (r, g, b)."""
    if np.ndim(ior) > 1 or (np.ndim(ior) == 1 and np.shape(ior) != (3,)):
        raise ValueError(f"ior must be a scalar or a 3-vector (r, g, b), got shape {np.shape(ior)}")
    c = concrete(ior)
    if c is not None and (not np.all(np.isfinite(c)) or np.any(c <= 0)):
        raise ValueError(f"ior must be finite and > 0, got {c}")


def unit(v: jnp.ndarray) -> jnp.ndarray:
    """`v / |v|` along the last axis."""
    return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True))


def refract(d: jnp.ndarray, n: jnp.ndarray, ior) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Snell refraction of unit directions `d` (…, 3) entering water through unit normals `n`.

    `n` points against `d` (up, out of the water). Air (index 1) to water (index `ior`), so
    there is no total internal reflection.

    **Returns:** `(t, cos_i, cos_t)`: unit refracted directions (…, 3), and the cosines of the
    incidence and refraction angles (…,).
    """
    eta = 1.0 / ior
    cos_i = -jnp.sum(d * n, axis=-1)
    sin_t2 = eta * eta * jnp.maximum(0.0, 1.0 - cos_i * cos_i)
    cos_t = jnp.sqrt(1.0 - sin_t2)
    t = eta * d + (eta * cos_i - cos_t)[..., None] * n
    return t, cos_i, cos_t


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
    _, cos_i, cos_t = refract(l, jnp.array([0.0, 1.0, 0.0], l.dtype), ior)
    return fresnel_transmittance(cos_i, cos_t, ior)
