"""The configuration of a fit's optical set-up: pool depth, water's index of refraction, the
sun, Fresnel (`Optics`). Not optics code itself: that lives in `jaxcaustics.optics`."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from jaxcaustics._checks import as_float_array, check_bool, check_scalar
from jaxcaustics.optics import check_ior, check_light_dir


class Optics(eqx.Module):
    """What `floor_caustics` needs besides the heights, as array leaves (no recompiles).

    **Arguments:**

    - `depth`: scalar > 0, the floor is the plane `y = -depth`, world units. Default 1.
    - `ior`: scalar index of refraction of water. Default 1.333.
    - `light_dir`: `(3,)` sun direction (the way light travels; a tuple of traced scalars is
      fine). Default `(0, -1, 0)`.
    - `fresnel`: static bool; include Fresnel transmittance. Default `True`.
    """

    depth: jnp.ndarray
    ior: jnp.ndarray
    light_dir: jnp.ndarray
    fresnel: bool = eqx.field(static=True, default=True)

    def __init__(self, depth=1.0, ior=1.333, light_dir=(0.0, -1.0, 0.0), fresnel: bool = True):
        dtype = jnp.result_type(float)
        self.fresnel = check_bool("optics.fresnel", fresnel)
        self.depth = check_scalar("optics.depth", depth, gt=0, dtype=dtype)
        self.ior = check_scalar("optics.ior", ior, gt=0, dtype=dtype)
        check_ior(self.ior)
        self.light_dir = as_float_array("optics.light_dir", light_dir, shape=(3,), dtype=dtype)
        check_light_dir(self.light_dir)
