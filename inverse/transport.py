"""A transport (Poisson) initialisation for freeform design: heights that move light onto a target.

Under a vertical sun a thin water surface with slopes `∇h` bends each ray by
`(1 − 1/n) ∇h` (Snell, small slopes), so the ray through `x` lands on the floor at
`x + D (1 − 1/n) ∇h(x)` (depth `D`, index `n`). If the floor displacement is the gradient of a
potential, `d = ∇φ`, then `h = φ / (D (1 − 1/n))` up to a constant, and the linearised
Monge–Ampère equation of light conservation, `1 + ∇²φ = 1 / target`, becomes for
`target = 1 + δ` the Poisson problem `∇²φ = −δ` with reflecting edges (no light leaves the
pool), solved exactly with the DCT (`inverse.smooth.poisson_solve`).

Beyond small contrasts the linearisation is only a first step, so `transport_heights`
iterates it on the full equation pulled back to the water grid: with the current map
`T(x) = x + ∇φ(x)` and `J(x) = target(T(x)) · det(I + ∇∇φ(x))` (1 where light is conserved),
`φ ← φ + α ψ` with `∇²ψ = −log J` (where the footprint is too large for the target's
brightness, `J > 1`: a bump in `φ` that focuses the light). Each iteration is a bilinear lookup of the target,
finite differences and one DCT solve; no rendering, no gradients. Dark targets are floored at
`floor` (mean 1) so that `log J` stays finite. The thin-lens model ignores Snell's nonlinearity
and the heights' own offset from the floor: it is a start for the gradient fit, which renders
exactly.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxcaustics._checks import check_grid_size, check_int, check_scalar

from .config import Optics
from .smooth import poisson_solve
from .targets import prepare_target


class _Config(eqx.Module):
    n: int = eqx.field(static=True)
    resolution: int = eqx.field(static=True)
    iterations: int = eqx.field(static=True)


def _to_grid(image, n: int):
    """An `(R, R)` map onto the `(n, n)` height grid (box average or bilinear)."""
    r = image.shape[-1]
    if r == n:
        return image
    if r % n == 0:
        f = r // n
        return image.reshape(n, f, n, f).mean(axis=(1, 3))
    return jax.image.resize(image, (n, n), "linear")


def _sample(image, z, x):
    """Bilinear samples of an `(R, R)` pool-square image at world points `(z, x)` (clamped)."""
    r = image.shape[-1]
    i = jnp.clip((z + 1.0) * r / 2.0 - 0.5, 0.0, r - 1.0)
    j = jnp.clip((x + 1.0) * r / 2.0 - 0.5, 0.0, r - 1.0)
    return jax.scipy.ndimage.map_coordinates(image, [i, j], order=1, mode="nearest")


def _jacobian(phi, dx):
    """Floor points `x + ∇φ` at the cell centres and `det(I + ∇∇φ)` (central differences,
    one-sided at the edges; `phi` `(n, n)`, world units)."""
    gz, gx = jnp.gradient(phi, dx)
    n = phi.shape[-1]
    c = -1.0 + (jnp.arange(n, dtype=phi.dtype) + 0.5) * dx
    z, x = c[:, None] + gz, c[None, :] + gx
    zz, zx = jnp.gradient(z, dx)
    xz, xx = jnp.gradient(x, dx)
    return z, x, zz * xx - zx * xz


def _transport_impl(target, phi0, optics: Optics, step, floor, cfg: _Config):
    dtype = target.dtype
    dx = 2.0 / cfg.n
    dense = jnp.maximum(target, floor)
    dense = dense / jnp.mean(dense)

    def body(phi, _):
        z, x, det = _jacobian(phi, dx)
        # light conservation: target(T(x)) det(DT) = 1 (uniform light in); log-residual
        j = _sample(dense, z, x) * jnp.maximum(det, 1e-3)
        res = jnp.log(j)
        return phi + step * poisson_solve(-res, dx), jnp.mean(res**2)

    phi, losses = jax.lax.scan(body, phi0, None, length=cfg.iterations)
    scale = optics.depth.astype(dtype) * (1.0 - 1.0 / optics.ior.astype(dtype))
    h = phi / scale
    return h - jnp.mean(h), losses


_transport = eqx.filter_jit(_transport_impl)


def transport_heights(
    target,
    n: int | None = None,
    *,
    optics: Optics | None = None,
    iterations: int = 8,
    step: float = 0.5,
    floor: float = 0.05,
    dtype=None,
):
    """Heights `(n, n)` (world units, mean 0) whose floor caustic approximates `target`.

    **Arguments:**

    - `target`: `(R, R)` (or `(R, R, C)`) non-negative image, normalised here to mean 1.
    - `n`: height grid size (default `R`); any size (finer than the map is fine).
    - `optics`: `inverse.Optics` (default `Optics()`); the displacement per slope uses its depth
      and index (a vertical sun is assumed by the model; other suns still converge slower).
    - `iterations`: Poisson fixed-point iterations (≥ 1; the first is the linearised
      transport from flat water); `step`: their relaxation `α` in `(0, 2)`; `floor`: the
      darkest target level kept (relative to the mean, in `(0, 1]`).

    **Returns:** `(heights (n, n), losses (iterations,))`, `losses[k]` the mean of
    `(log J)²` before update `k` (0 when the thin-lens map conserves light exactly).
    """
    optics = Optics() if optics is None else optics
    if not isinstance(optics, Optics):
        raise TypeError(f"optics must be an inverse.Optics, got {type(optics).__name__}")
    target = prepare_target(target)
    r = target.shape[0]
    n = r if n is None else check_grid_size("n", n, minimum=4)
    iterations = check_int("iterations", iterations, minimum=1)
    step = float(check_scalar("step", step, gt=0, lt=2))
    floor = float(check_scalar("floor", floor, gt=0, le=1))
    dtype = dtype or jnp.result_type(float)
    h, losses = _transport(jnp.asarray(target, dtype), jnp.zeros((n, n), dtype), optics,
                           jnp.asarray(step, dtype), jnp.asarray(floor, dtype),
                           _Config(n, r, iterations))
    return np.asarray(h, np.float64), np.asarray(losses, np.float64)
