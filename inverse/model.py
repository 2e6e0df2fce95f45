"""The forward model of a drop fit: drop parameters → water → floor caustics (traced code).

The caustics go through the heights' cubic refinement up to 128² water
(`jaxcaustics.caustics.model_refine`): the fits' targets are photon-traced or photographed.

`θ` rows are `(x, z, radius, strength[, fall_time])` (see `inverse.params`). Without a fall
time every drop lands on the initial (flat, resting) water, then `steps` updates run. With a
fractional fall time `τ` a drop is relaxed into two drops at the updates `⌊τ⌋` and `⌊τ⌋ + 1`
with strengths weighted `(1 − frac(τ), frac(τ))`: continuous (piecewise linear) in `τ`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

import jaxcaustics as jc
from jaxcaustics.caustics import model_refine
from jaxcaustics._checks import as_float_array, check_grid_size, check_int
from jaxcaustics.water import Drops, WaterState, _check_params, drop_profile

from .config import Optics


def _check_theta(theta):
    theta = as_float_array("theta", theta, ndim=2, finite=False)
    if theta.shape[1] not in (4, 5):
        raise ValueError(f"theta must have shape (M, 4) or (M, 5), got {theta.shape}")
    return theta


def drop_heights(theta, n: int, steps: int, water: jc.WaterParams | None = None) -> jnp.ndarray:
    """Water heights `(n, n)` (world units) after `steps` updates, drops `θ` `(M, 4|5)`.

    `n` (grid size) and `steps` are static integers; `water` defaults to `WaterParams()`."""
    theta = _check_theta(theta)
    n = check_grid_size("n", n)
    steps = check_int("steps", steps, minimum=0)
    water = _check_params(water, "water")
    dtype = theta.dtype
    if theta.shape[0] == 0:
        return jnp.zeros((n, n), dtype)
    if theta.shape[1] == 4:
        profiles = jax.vmap(lambda c, r, s: drop_profile(n, c, r, s, dtype))(
            theta[:, :2], theta[:, 2], theta[:, 3]
        )
        h0 = jnp.sum(profiles, axis=0)
        return jc.simulate(WaterState(h0, jnp.zeros_like(h0)), water, steps).height
    tau = theta[:, 4]
    t0 = jax.lax.stop_gradient(jnp.floor(tau))
    frac = tau - t0
    s = theta[:, 3]
    drops = Drops(
        jnp.concatenate([theta[:, :2], theta[:, :2]]),
        jnp.concatenate([theta[:, 2], theta[:, 2]]),
        jnp.concatenate([s * (1 - frac), s * frac]),
        jnp.concatenate([t0, t0 + 1]).astype(jnp.int32),
    )
    return jc.simulate(jc.rest_state(n, dtype), water, steps, drops=drops).height


def caustics(height, optics: Optics, resolution: int, samples: int | None = None,
             refine: int = 1) -> jnp.ndarray:
    """Floor caustics `(R, R)` of `height` under `optics` (relative irradiance); `refine`
    static (`jaxcaustics.floor_caustics`)."""
    if not isinstance(optics, Optics):
        raise TypeError(f"optics must be an inverse.Optics, got {type(optics).__name__}")
    height = as_float_array("height", height, ndim=2, finite=False)
    dtype = height.dtype
    return jc.floor_caustics(
        height,
        depth=optics.depth.astype(dtype),
        ior=optics.ior.astype(dtype),
        light_dir=optics.light_dir.astype(dtype),
        resolution=resolution,
        fresnel=optics.fresnel,
        samples=samples,
        refine=refine,
    )


def render_drops(theta, n: int, steps: int, water, optics: Optics, resolution: int,
                 refine: int | None = None):
    """Floor caustics `(R, R)` of drops `θ` `(M, 4|5)` after `steps` updates on `(n, n)` water
    (`water` may be `None`: the paper's `WaterParams()`), through the heights' cubic
    refinement `refine` (static; default `jaxcaustics.caustics.model_refine(n)`: 2 up to
    128² water)."""
    refine = model_refine(n) if refine is None else refine
    return caustics(drop_heights(theta, n, steps, water), optics, resolution, refine=refine)
