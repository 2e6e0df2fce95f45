"""Bounded drop parameters by reparameterisation: unconstrained `z` ↔ physical `θ`.

A drop is the row `θ = (x, z, radius, strength[, fall_time])` of an `(M, 4)` or `(M, 5)` array:

- centre `(x, z) = c · tanh(u)`: strictly inside the pool (`|x|, |z| < c`, `c = center_bound`);
- `radius = lo + (hi − lo) · sigmoid(u)`, world units;
- `strength = lo + (hi − lo) · sigmoid(u)`, world units of height (negative: a dent);
- `fall_time = t_max · sigmoid(u)`, in updates (fractional; see `inverse.model`).

Every `z ∈ ℝ` maps inside the bounds, so unconstrained solvers (Levenberg–Marquardt,
Gauss–Newton, BFGS) respect them.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxcaustics._checks import as_float_array, check_int, concrete


class Bounds(eqx.Module):
    """Physical ranges of the fitted drop parameters (world units), as array leaves.

    - `center`: scalar `c ∈ (0, 1]`: centres satisfy `|x|, |z| < c`. Default 0.95.
    - `radius`: `(2,)` `(lo, hi)`, `0 < lo < hi`. Default `(0.03, 0.3)`.
    - `strength`: `(2,)` `(lo, hi)`, `lo < hi`, finite (negative: a dent). Default
      `(-0.1, 0.1)`.

    Array leaves: new bounds do not recompile a fit stage, and `constrain` is differentiable
    in them. Concrete values are checked (finite, ordered) on construction.
    """

    center: jnp.ndarray
    radius: jnp.ndarray
    strength: jnp.ndarray

    def __init__(self, center=0.95, radius=(0.03, 0.3), strength=(-0.1, 0.1)):
        dtype = jnp.result_type(float)
        self.center = as_float_array("bounds.center", center, shape=(), dtype=dtype)
        self.radius = as_float_array("bounds.radius", radius, shape=(2,), dtype=dtype)
        self.strength = as_float_array("bounds.strength", strength, shape=(2,), dtype=dtype)

    def __check_init__(self):
        c = concrete(self.center)
        if c is not None and not 0 < c <= 1:
            raise ValueError(f"bounds.center must lie in (0, 1], got {c}")
        r = concrete(self.radius)
        if r is not None and not 0 < r[0] < r[1]:
            raise ValueError(f"bounds.radius must be (lo, hi) with 0 < lo < hi, got {tuple(r)}")
        t = concrete(self.strength)
        if t is not None and not t[0] < t[1]:
            raise ValueError(f"bounds.strength must be (lo, hi) with lo < hi, got {tuple(t)}")


def _logit(p):
    return jnp.log(p) - jnp.log1p(-p)


def _check_z(name, z):
    z = as_float_array(name, z, ndim=2, finite=False)
    if z.shape[1] not in (4, 5):
        raise ValueError(f"{name} must have shape (M, 4) or (M, 5), got {z.shape}")
    return z


def _check_bounds(bounds):
    if not isinstance(bounds, Bounds):
        raise TypeError(f"bounds must be an inverse.Bounds, got {type(bounds).__name__}")
    return bounds


def constrain(z: jnp.ndarray, bounds: Bounds, steps: int) -> jnp.ndarray:
    """Unconstrained `(M, 4|5)` → physical `θ` `(M, 4|5)` (see the module docstring).

    `steps` (static integer >= 0) bounds the fall time: `fall_time ∈ (0, steps − 1)`.
    Differentiable in `z` and in the `bounds` leaves."""
    z = _check_z("z", z)
    bounds = _check_bounds(bounds)
    steps = check_int("steps", steps, minimum=0)
    c = bounds.center * jnp.tanh(z[:, :2])
    rlo, rhi = bounds.radius[0], bounds.radius[1]
    slo, shi = bounds.strength[0], bounds.strength[1]
    r = rlo + (rhi - rlo) * jax.nn.sigmoid(z[:, 2])
    s = slo + (shi - slo) * jax.nn.sigmoid(z[:, 3])
    cols = [c, r[:, None], s[:, None]]
    if z.shape[1] == 5:
        cols.append((max(steps - 1, 0) * jax.nn.sigmoid(z[:, 4]))[:, None])
    return jnp.concatenate(cols, axis=1)


def unconstrain(theta, bounds: Bounds, steps: int, margin: float = 1e-3) -> jnp.ndarray:
    """Physical `θ` `(M, 4|5)` → unconstrained `z`; values are clipped just inside the bounds
    (`margin` of each range, a float in `(0, 0.5)`)."""
    theta = _check_z("theta", theta)
    bounds = _check_bounds(bounds)
    steps = check_int("steps", steps, minimum=0)
    if not 0 < margin < 0.5:
        raise ValueError(f"margin must lie in (0, 0.5), got {margin}")
    eps = margin

    def unit(v, lo, hi):
        return jnp.clip((v - lo) / (hi - lo), eps, 1 - eps)

    c = jnp.arctanh(jnp.clip(theta[:, :2] / bounds.center, -1 + eps, 1 - eps))
    r = _logit(unit(theta[:, 2], bounds.radius[0], bounds.radius[1]))
    s = _logit(unit(theta[:, 3], bounds.strength[0], bounds.strength[1]))
    cols = [c, r[:, None], s[:, None]]
    if theta.shape[1] == 5:
        cols.append(_logit(unit(theta[:, 4], 0.0, max(steps - 1, 1)))[:, None])
    return jnp.concatenate(cols, axis=1)


def _host_bounds(bounds: Bounds):
    bounds = _check_bounds(bounds)
    return (float(np.asarray(bounds.center)), np.asarray(bounds.radius, np.float64),
            np.asarray(bounds.strength, np.float64))


def _host_z(name, z):
    z = np.asarray(z, np.float64)
    if z.ndim < 2 or z.shape[-1] not in (4, 5):
        raise ValueError(f"{name} must have shape (..., M, 4) or (..., M, 5), got {z.shape}")
    return z


def _sigmoid(u):
    return 0.5 * (1.0 + np.tanh(0.5 * u))  # overflow-free


def host_constrain(z, bounds: Bounds, steps: int) -> np.ndarray:
    """`constrain` in float64 numpy on the host, for `(…, M, 4|5)` arrays: the host code
    of a fit (starts, re-seed candidates, results) runs no JAX operation, so a first run
    compiles none of them one by one."""
    z = _host_z("z", z)
    steps = check_int("steps", steps, minimum=0)
    c, (rlo, rhi), (slo, shi) = _host_bounds(bounds)
    out = np.empty_like(z)
    out[..., :2] = c * np.tanh(z[..., :2])
    out[..., 2] = rlo + (rhi - rlo) * _sigmoid(z[..., 2])
    out[..., 3] = slo + (shi - slo) * _sigmoid(z[..., 3])
    if z.shape[-1] == 5:
        out[..., 4] = max(steps - 1, 0) * _sigmoid(z[..., 4])
    return out


def host_unconstrain(theta, bounds: Bounds, steps: int, margin: float = 1e-3) -> np.ndarray:
    """`unconstrain` in float64 numpy on the host, for `(…, M, 4|5)` arrays (see
    `host_constrain`)."""
    theta = _host_z("theta", theta)
    steps = check_int("steps", steps, minimum=0)
    if not 0 < margin < 0.5:
        raise ValueError(f"margin must lie in (0, 0.5), got {margin}")
    c, (rlo, rhi), (slo, shi) = _host_bounds(bounds)

    def logit_unit(v, lo, hi):
        p = np.clip((v - lo) / (hi - lo), margin, 1 - margin)
        return np.log(p) - np.log1p(-p)

    out = np.empty_like(theta)
    out[..., :2] = np.arctanh(np.clip(theta[..., :2] / c, -1 + margin, 1 - margin))
    out[..., 2] = logit_unit(theta[..., 2], rlo, rhi)
    out[..., 3] = logit_unit(theta[..., 3], slo, shi)
    if theta.shape[-1] == 5:
        out[..., 4] = logit_unit(theta[..., 4], 0.0, max(steps - 1, 1))
    return out


def check_theta(name: str, theta, bounds: Bounds, steps: int) -> np.ndarray:
    """Validate a concrete physical `θ` (`(M, 4|5)`, finite, inside the bounds)."""
    t = np.asarray(as_float_array(name, theta, finite=False), dtype=np.float64)
    if t.ndim != 2 or t.shape[1] not in (4, 5):
        raise ValueError(f"{name} must have shape (M, 4) or (M, 5), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name} must be finite")
    if np.any(np.abs(t[:, :2]) >= 1):
        raise ValueError(f"{name}: drop centres must lie inside the pool (|x|, |z| < 1)")
    lo, hi = (float(v) for v in np.asarray(bounds.radius))
    if np.any(t[:, 2] < lo) or np.any(t[:, 2] > hi):
        raise ValueError(f"{name}: radii must lie in bounds.radius = [{lo}, {hi}], got {t[:, 2]}")
    lo, hi = (float(v) for v in np.asarray(bounds.strength))
    if np.any(t[:, 3] < lo) or np.any(t[:, 3] > hi):
        raise ValueError(f"{name}: strengths must lie in bounds.strength = [{lo}, {hi}], got {t[:, 3]}")
    return t
