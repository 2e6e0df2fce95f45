"""The optical set-up of a fit: pool depth, water's index of refraction, the sun, Fresnel."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from jaxcaustics.optics import check_ior, check_light_dir
from jaxcaustics._checks import check_positive


class Optics(eqx.Module):
    """What `floor_caustics` needs besides the heights, as array leaves (no recompiles).

    **Arguments:**

    - `depth`: scalar > 0, the floor is the plane `y = -depth`, world units. Default 1.
    - `ior`: scalar index of refraction of water. Default 1.333.
    - `light_dir`: `(3,)` sun direction (the way light travels). Default `(0, -1, 0)`.
    - `fresnel`: static; include Fresnel transmittance. Default `True`.
    """

    depth: jnp.ndarray
    ior: jnp.ndarray
    light_dir: jnp.ndarray
    fresnel: bool = eqx.field(static=True, default=True)

    def __init__(self, depth=1.0, ior=1.333, light_dir=(0.0, -1.0, 0.0), fresnel: bool = True):
        check_positive("optics.depth", depth)
        check_ior(ior)
        if jnp.ndim(ior) != 0:
            raise ValueError(f"optics.ior must be a scalar, got shape {jnp.shape(ior)}")
        check_light_dir(light_dir)
        dtype = jnp.result_type(float)
        self.depth = jnp.asarray(depth, dtype)
        self.ior = jnp.asarray(ior, dtype)
        self.light_dir = jnp.asarray(light_dir, dtype)
        self.fresnel = bool(fresnel)
