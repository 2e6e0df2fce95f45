"""The traced core of freeform design: parameter → heights → caustic → loss, and chunks of
descent steps over a batch of problems (`lax.map` over the leading axis, `lax.scan` in time).

Shared by `fit_heightfield` (a batch of one) and `fit_heightfield_batch` (the batch sharded
over devices with `shard_map`); both call the same `_chunk`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

import jaxcaustics as jc
from jaxcaustics.water import WaterState

from ._solve import solve
from .losses import multiscale_loss, multiscale_residual
from .model import caustics
from .smooth import adam_step, smooth_inverse, smooth_solve, uniform_adam_step

METHODS = ("smooth", "adam")
"""`"smooth"`: `h = b·tanh((I + λL)⁻¹u / b)`, max-normalised Adam (Large Steps).
`"adam"`: `h = b·tanh(u)`, per-entry Adam (the Mitsuba tutorial's set-up)."""


class Config(eqx.Module):
    """Static choices of one chunk of descent."""

    resolution: int = eqx.field(static=True)
    iterations: int = eqx.field(static=True)
    method: str = eqx.field(static=True)
    levels: int = eqx.field(static=True)
    water_steps: int = eqx.field(static=True)  # 0: the heights are the design


class Hyper(eqx.Module):
    """Array hyper-parameters (no recompiles): learning rate, smoothness weight, height bound
    `b` (world units), smoothing `λ`, slope bound (`inf`: none) and its penalty weight."""

    lr: jnp.ndarray
    smooth: jnp.ndarray
    bound: jnp.ndarray
    lam: jnp.ndarray
    slope_bound: jnp.ndarray
    slope_weight: jnp.ndarray
    water: jc.WaterParams | None = None


def slopes(h):
    """Forward-difference slopes `(∂h/∂z (N−1, N), ∂h/∂x (N, N−1))`, dimensionless."""
    dx = 2.0 / h.shape[-1]
    return jnp.diff(h, axis=-2) / dx, jnp.diff(h, axis=-1) / dx


def design(u, hyper: Hyper, cfg: Config):
    """The designed surface of parameter `u` `(N, N)`: heights (world units) for the water's
    run to start from (`water_steps > 0`) or to be (`0`)."""
    if cfg.method == "smooth":
        return hyper.bound * jnp.tanh(smooth_solve(u, hyper.lam) / hyper.bound)
    return hyper.bound * jnp.tanh(u)


def parameter(h, hyper: Hyper, method: str):
    """The inverse of `design` (heights strictly inside the bound)."""
    x = jnp.arctanh(jnp.clip(h / hyper.bound, -0.999, 0.999))
    if method == "smooth":
        return smooth_inverse(hyper.bound * x, hyper.lam)
    return x


def surface(h0, hyper: Hyper, cfg: Config):
    """The water surface that throws the caustic: `h0`, or the run from rest heights `h0`."""
    if cfg.water_steps == 0:
        return h0
    state = WaterState(h0, jnp.zeros_like(h0))
    return jc.simulate(state, hyper.water, cfg.water_steps).height


def objective(u, target, optics, hyper: Hyper, cfg: Config):
    """Multiscale image loss + `smooth·mean(|∇h|²)` + the slope penalty (scalar)."""
    h = surface(design(u, hyper, cfg), hyper, cfg)
    img = caustics(h, optics, cfg.resolution)
    sz, sx = slopes(h)
    over = jnp.mean(jax.nn.relu(jnp.abs(sz) - hyper.slope_bound) ** 2) + jnp.mean(
        jax.nn.relu(jnp.abs(sx) - hyper.slope_bound) ** 2
    )
    smooth = jnp.mean(sz**2) + jnp.mean(sx**2)
    return multiscale_loss(img, target, cfg.levels) + hyper.smooth * smooth + hyper.slope_weight * over


def residual(u, target, optics, hyper: Hyper, cfg: Config):
    """`objective` as a residual vector (`sum(r²) = objective`), for least-squares solvers."""
    h = surface(design(u, hyper, cfg), hyper, cfg)
    img = caustics(h, optics, cfg.resolution)
    sz, sx = slopes(h)
    parts = [multiscale_residual(img, target, cfg.levels)]
    for s in (sz, sx):
        parts.append(jnp.sqrt(hyper.smooth / s.size) * s.ravel())
        over = jax.nn.relu(jnp.abs(s) - hyper.slope_bound).ravel()
        parts.append(jnp.sqrt(hyper.slope_weight / s.size) * over)
    return jnp.concatenate(parts)


def lm_stage(us, targets, optics, hyper: Hyper, cfg: Config, solver):
    """A least-squares solve (`solver`, e.g. optimistix Levenberg–Marquardt) of every
    problem of a batch, at most `cfg.iterations` steps: `us` `(B, N, N)`, `targets`
    `(B, R, R)`. **Returns:** `(us, losses (B, iterations + 1))`, the loss before and after
    each step (repeating the last after convergence)."""

    def one(a):
        u0, t = a

        def fn(u, args):
            return residual(u, *args, cfg)

        u, _, k, hist = solve(solver, fn, u0, (t, optics, hyper), cfg.iterations)
        idx = jnp.minimum(jnp.arange(hist.shape[0]), k)
        return u, hist[idx]

    return jax.lax.map(one, (us, targets))


lm_stage_jit = eqx.filter_jit(lm_stage)


def _one(state, target, optics, hyper: Hyper, cfg: Config):
    u, m, v, t = state
    grad = jax.value_and_grad(objective)
    update = uniform_adam_step if cfg.method == "smooth" else adam_step

    def step(carry, _):
        u, m, v, t = carry
        f, g = grad(u, target, optics, hyper, cfg)
        u, m, v = update(u, g, m, v, t, hyper.lr)
        return (u, m, v, t + 1), f

    return jax.lax.scan(step, (u, m, v, t), None, length=cfg.iterations)


def chunk(states, targets, optics, hyper: Hyper, cfg: Config):
    """`cfg.iterations` descent steps on every problem of a batch.

    **Arguments:** `states = (u, m, v, t)` with `u, m, v` `(B, N, N)` and `t` `(B,)` (the
    Adam step count); `targets` `(B, R, R)` (mean 1).

    **Returns:** `(states, losses (B, iterations))`.
    """
    return jax.lax.map(lambda a: _one(a[0], a[1], optics, hyper, cfg), (states, targets))


chunk_jit = eqx.filter_jit(chunk)


def render(h0, optics, hyper: Hyper, cfg: Config):
    """`(surface (N, N), caustic (R, R))` of designed heights `h0`."""
    h = surface(h0, hyper, cfg)
    return h, caustics(h, optics, cfg.resolution)


render_jit = eqx.filter_jit(render)
design_jit = eqx.filter_jit(design)
parameter_jit = eqx.filter_jit(parameter)
"""`design` and `parameter` compiled: one program each instead of a dozen eager operations
(each compiled on its own; the cold first run of a fit is compile-bound)."""
