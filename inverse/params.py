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


class Bounds(eqx.Module):
    """Physical ranges of the fitted drop parameters (world units; static floats).

    Defaults: centres within `±0.95`, radius in `[0.03, 0.3]`, strength in `[-0.1, 0.1]`.
    """

    center: float = eqx.field(static=True, default=0.95)
    radius: tuple[float, float] = eqx.field(static=True, default=(0.03, 0.3))
    strength: tuple[float, float] = eqx.field(static=True, default=(-0.1, 0.1))

    def __check_init__(self):
        if not 0 < self.center <= 1:
            raise ValueError(f"bounds.center must lie in (0, 1], got {self.center}")
        lo, hi = self.radius
        if not 0 < lo < hi:
            raise ValueError(f"bounds.radius must be (lo, hi) with 0 < lo < hi, got {self.radius}")
        lo, hi = self.strength
        if not lo < hi:
            raise ValueError(f"bounds.strength must be (lo, hi) with lo < hi, got {self.strength}")


def _logit(p):
    return jnp.log(p) - jnp.log1p(-p)


def constrain(z: jnp.ndarray, bounds: Bounds, steps: int) -> jnp.ndarray:
    """Unconstrained `(M, 4|5)` → physical `θ` `(M, 4|5)` (see the module docstring)."""
    c = bounds.center * jnp.tanh(z[:, :2])
    rlo, rhi = bounds.radius
    slo, shi = bounds.strength
    r = rlo + (rhi - rlo) * jax.nn.sigmoid(z[:, 2])
    s = slo + (shi - slo) * jax.nn.sigmoid(z[:, 3])
    cols = [c, r[:, None], s[:, None]]
    if z.shape[1] == 5:
        cols.append((max(steps - 1, 0) * jax.nn.sigmoid(z[:, 4]))[:, None])
    return jnp.concatenate(cols, axis=1)


def unconstrain(theta, bounds: Bounds, steps: int, margin: float = 1e-3) -> jnp.ndarray:
    """Physical `θ` `(M, 4|5)` → unconstrained `z`; values are clipped just inside the bounds."""
    theta = jnp.asarray(theta)
    eps = margin

    def unit(v, lo, hi):
        return jnp.clip((v - lo) / (hi - lo), eps, 1 - eps)

    c = jnp.arctanh(jnp.clip(theta[:, :2] / bounds.center, -1 + eps, 1 - eps))
    r = _logit(unit(theta[:, 2], *bounds.radius))
    s = _logit(unit(theta[:, 3], *bounds.strength))
    cols = [c, r[:, None], s[:, None]]
    if theta.shape[1] == 5:
        cols.append(_logit(unit(theta[:, 4], 0.0, max(steps - 1, 1)))[:, None])
    return jnp.concatenate(cols, axis=1)


def check_theta(name: str, theta, bounds: Bounds, steps: int) -> np.ndarray:
    """Validate a concrete physical `θ` (`(M, 4|5)`, finite, inside the bounds)."""
    t = np.asarray(theta, dtype=np.float64)
    if t.ndim != 2 or t.shape[1] not in (4, 5):
        raise ValueError(f"{name} must have shape (M, 4) or (M, 5), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{name} must be finite")
    if np.any(np.abs(t[:, :2]) >= 1):
        raise ValueError(f"{name}: drop centres must lie inside the pool (|x|, |z| < 1)")
    lo, hi = bounds.radius
    if np.any(t[:, 2] < lo) or np.any(t[:, 2] > hi):
        raise ValueError(f"{name}: radii must lie in bounds.radius = [{lo}, {hi}], got {t[:, 2]}")
    lo, hi = bounds.strength
    if np.any(t[:, 3] < lo) or np.any(t[:, 3] > hi):
        raise ValueError(f"{name}: strengths must lie in bounds.strength = [{lo}, {hi}], got {t[:, 3]}")
    return t
