"""`fit_drop_design`: a caustic design in terms of the simulator's inputs — many droplets and
their fall times on resting water — so the surface is one the water makes by itself.

The design is `M` drops `θ = (x, z, radius, strength, fall_time)` (bounded by
`inverse.Bounds`, `inverse.params`); the surface is `drop_heights(θ, N, steps)`: resting water,
the drops falling at their (fractional) updates, `steps` updates of the simulator; the
caustic is that surface's floor caustics. The fit:

1. a start: drops on a low-discrepancy layout (radius about their spacing, falling late),
   weak (nearly flat water), or with their strengths by linear least squares against the
   Poisson transport heights (`inverse.transport`; the run is linear in the strengths, so
   one small solve on the `(N², M)` Jacobian, `jax.jacfwd` through the simulator) — the
   drops' version of those heights ripples, and descent from it ends worse;
2. Adam on all drop parameters through the simulator (its adjoint gradient,
   `jaxcaustics.water_adjoint`) on the multiscale brightness-independent loss, as chunks of
   one `lax.scan` (one compile).
"""

from __future__ import annotations

import dataclasses
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxcaustics as jc
from jaxcaustics._checks import check_bool, check_grid_size, check_int, check_scalar
from jaxcaustics.water import _check_params

from .config import Optics
from .freeform import _chunks, max_slope, read_target
from .losses import loss as image_loss, multiscale_loss, ssim_psnr
from .model import caustics, drop_heights
from .params import Bounds, constrain, unconstrain
from .smooth import adam_step
from .targets import resample
from .transport import transport_heights

DESIGN_BOUNDS = dict(center=0.98, radius=(0.03, 0.3), strength=(-0.25, 0.25))
"""Default `Bounds` of a drop design (world units): strengths to ±0.25 (a pool 1 deep)."""


START_HEIGHT = 0.48
"""The transport heights the start's drops are fitted to are scaled to `|h| <= 0.48` (world
units, in a pool 1 deep: `fit_heightfield`'s start, `0.8 × 0.6`)."""


@dataclasses.dataclass(frozen=True)
class DropDesign:
    """The result of `fit_drop_design`.

    - `theta`: `(M, 5)` drops `(x, z, radius, strength, fall_time)` (world units, updates;
      `(M, 4)` without `fit_time`);
      `drops`: the same as `jaxcaustics.Drops` (fall times rounded).
    - `height`: `(N, N)` the water surface after `steps` updates (world units).
    - `image`, `target`: `(R, R)` fitted caustic and prepared target (mean 1).
    - `loss` (image loss), `history` (multiscale loss per iteration), `ssim`, `psnr`;
      `start_ssim`: the least-squares start's SSIM.
    - `max_slope` (dimensionless), `max_height` (world units) of `height`; `iterations`;
      `wall_time` (s).
    """

    theta: np.ndarray
    drops: jc.Drops
    height: np.ndarray
    image: np.ndarray
    target: np.ndarray
    loss: float
    history: np.ndarray
    ssim: float
    psnr: float
    start_ssim: float
    max_slope: float
    max_height: float
    iterations: int
    wall_time: float


class _Config(eqx.Module):
    n: int = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    resolution: int = eqx.field(static=True)
    levels: int = eqx.field(static=True)
    iterations: int = eqx.field(static=True)
    fit_time: bool = eqx.field(static=True, default=True)


def _surface(z, bounds, water, cfg: _Config):
    return drop_heights(constrain(z, bounds, cfg.steps), cfg.n, cfg.steps, water)


def _objective(z, target, bounds, water, optics, cfg: _Config):
    img = caustics(_surface(z, bounds, water, cfg), optics, cfg.resolution)
    return multiscale_loss(img, target, cfg.levels)


@eqx.filter_jit
def _chunk(state, target, bounds, water, optics, lr, cfg: _Config):
    """`cfg.iterations` Adam steps on the unconstrained drops `z` `(M, 5)`."""
    grad = jax.value_and_grad(_objective)

    def step(carry, _):
        z, m, v, t = carry
        f, g = grad(z, target, bounds, water, optics, cfg)
        z, m, v = adam_step(z, g, m, v, t, lr)
        return (z, m, v, t + 1), f

    return jax.lax.scan(step, state, None, length=cfg.iterations)


@eqx.filter_jit
def _render(z, bounds, water, optics, cfg: _Config):
    h = _surface(z, bounds, water, cfg)
    return h, caustics(h, optics, cfg.resolution)


@eqx.filter_jit
def _basis(theta, water, cfg: _Config):
    """`(N², M)`: the run's final heights per unit of each drop's strength (linear)."""

    theta = theta if cfg.fit_time else theta[:, :4]

    def heights(s):
        return drop_heights(theta.at[:, 3].set(s), cfg.n, cfg.steps, water).ravel()

    return jax.jacfwd(heights)(jnp.zeros(theta.shape[0], theta.dtype))


def _layout(m: int, spread: float) -> np.ndarray:
    """`(m, 2)` low-discrepancy centres in `[-spread, spread]²` (the R2 sequence)."""
    g = 1.32471795724474602596  # the plastic number
    k = np.arange(1, m + 1)[:, None]
    u = (0.5 + k * np.array([1 / g, 1 / g**2])) % 1.0
    return spread * (2 * u - 1)


def _start(target, m, n, steps, water, optics, bounds, dtype, cfg, fit: bool):
    """Drops laid out evenly; strengths ±1 % of the bound (alternating), or with `fit` by
    least squares against the transport heights."""
    rlo, rhi = (float(v) for v in np.asarray(bounds.radius))
    slo, shi = (float(v) for v in np.asarray(bounds.strength))
    c = float(np.asarray(bounds.center))
    theta = np.zeros((m, 5))
    theta[:, :2] = _layout(m, 0.9 * c)
    theta[:, 2] = np.clip(2.0 / np.sqrt(m), rlo * 1.01, rhi * 0.99)
    theta[:, 4] = max(steps - 1, 0) * 0.9 if cfg.fit_time else 0.0
    if not fit:
        theta[:, 3] = 0.01 * max(abs(slo), abs(shi)) * np.where(np.arange(m) % 2, -1.0, 1.0)
        theta[:, 3] = np.clip(theta[:, 3], slo + 1e-3 * (shi - slo), shi - 1e-3 * (shi - slo))
        return theta
    h, _ = transport_heights(target, n, optics=optics, dtype=dtype)
    h = np.asarray(h, np.float64)
    h *= min(1.0, START_HEIGHT / max(np.abs(h).max(), 1e-12))  # as `fit_heightfield`'s start
    a = np.asarray(_basis(jnp.asarray(theta, dtype), water, cfg), np.float64)
    a = np.concatenate([a, np.ones((a.shape[0], 1))], axis=1)  # a free offset
    s = np.linalg.lstsq(a, h.ravel(), rcond=None)[0][:m]
    span = shi - slo
    theta[:, 3] = np.clip(s, slo + 0.01 * span, shi - 0.01 * span)
    return theta


def fit_drop_design(
    target,
    n_drops: int = 64,
    *,
    steps: int = 16,
    resolution: int | None = None,
    size: int | None = None,
    iterations: int = 300,
    learning_rate: float = 0.02,
    levels: int = 3,
    water: jc.WaterParams | None = None,
    optics: Optics | None = None,
    bounds: Bounds | None = None,
    init="layout",
    fit_time: bool = True,
    dtype=None,
) -> DropDesign:
    """Design `n_drops` droplets whose run throws `target` on the floor.

    **Arguments:**

    - `target`: image `(H, H)`/`(H, H, C)` or a path (as `fit_heightfield`), resampled to
      `resolution` (default `H`), mean 1.
    - `n_drops`: drops `M >= 1`; `steps`: water updates of the run (>= 1, static); `size`:
      water grid `N` (default the resolution).
    - `iterations`: Adam steps (>= 1); `learning_rate` (> 0, in the unconstrained drop
      parameters); `levels`: scales of the multiscale loss.
    - `water`: `jaxcaustics.WaterParams` (default the paper's); `optics`: `inverse.Optics`;
      `bounds`: `inverse.Bounds` of the drops (default `DESIGN_BOUNDS`).
    - `init`: `"layout"` (default: drops laid out evenly, strengths ±1 % of the bound:
      nearly flat water), `"transport"` (their strengths fitted to the transport heights;
      measured worse on `camera` at 64²: SSIM 0.19 against 0.37), or an `(M, 5)` array of
      physical drops (`(M, 4)` without `fit_time`).
    - `fit_time`: fit each drop's fall time (default); `False`: all drops fall on the
      resting water at update 0 (the run of their summed profiles; its gradient measured
      ~14× cheaper at 64², 64 drops, 16 updates: `jaxcaustics.simulate` with drops falling
      during the run is the slow part).

    **Returns:** a `DropDesign`.
    """
    started = time.perf_counter()
    n_drops = check_int("n_drops", n_drops, minimum=1)
    steps = check_int("steps", steps, minimum=1)
    iterations = check_int("iterations", iterations, minimum=1)
    levels = check_int("levels", levels, minimum=1, maximum=8)
    lr = float(check_scalar("learning_rate", learning_rate, gt=0))
    water = _check_params(water, "water")
    optics = Optics() if optics is None else optics
    if not isinstance(optics, Optics):
        raise TypeError(f"optics must be an inverse.Optics, got {type(optics).__name__}")
    bounds = Bounds(**DESIGN_BOUNDS) if bounds is None else bounds
    if not isinstance(bounds, Bounds):
        raise TypeError(f"bounds must be an inverse.Bounds, got {type(bounds).__name__}")
    fit_time = check_bool("fit_time", fit_time)
    k_cols = 5 if fit_time else 4
    if not (isinstance(init, str) and init in ("transport", "layout")):
        th = np.asarray(init, np.float64)
        if th.shape != (n_drops, k_cols) or not np.all(np.isfinite(th)):
            raise ValueError(f"init must be 'transport', 'layout' or a finite ({n_drops}, "
                             f"{k_cols}) array of drops, got shape {th.shape}")
    target = read_target(target, resolution)
    r = target.shape[0]
    n = r if size is None else check_grid_size("size", size, minimum=4)
    dtype = dtype or jnp.result_type(float)
    cfg1 = _Config(n, steps, r, levels, 1, fit_time)
    if isinstance(init, str):
        theta = _start(target, n_drops, n, steps, water, optics, bounds, dtype, cfg1,
                       fit=init == "transport")[:, :k_cols]
    else:
        theta = np.asarray(init, np.float64)
    z = unconstrain(jnp.asarray(theta, dtype), bounds, steps)
    tk = jnp.asarray(target, dtype)
    _, img0 = _render(z, bounds, water, optics, cfg1)
    start_ssim, _ = ssim_psnr(np.asarray(img0, np.float64), target)
    pieces = _chunks(iterations)
    cfg = _Config(n, steps, r, levels, pieces[0], fit_time)
    state = (z, jnp.zeros_like(z), jnp.zeros_like(z), jnp.zeros((), dtype))
    history = []
    lr_ = jnp.asarray(lr, dtype)
    for _ in pieces:
        state, losses = _chunk(state, tk, bounds, water, optics, lr_, cfg)
        history.append(np.asarray(losses, np.float64))
    h, img = (np.asarray(x, np.float64) for x in _render(state[0], bounds, water, optics, cfg1))
    theta = np.asarray(constrain(state[0], bounds, steps), np.float64)
    ssim, psnr = ssim_psnr(img / max(img.mean(), 1e-12), target)
    when = np.round(theta[:, 4]) if fit_time else np.zeros(n_drops)
    drops = jc.Drops(theta[:, :2], theta[:, 2], theta[:, 3], when.astype(np.int32))
    return DropDesign(
        theta=theta, drops=drops, height=h, image=img, target=target,
        loss=float(image_loss(jnp.asarray(img), jnp.asarray(target))),
        history=np.concatenate(history), ssim=ssim, psnr=psnr, start_ssim=start_ssim,
        max_slope=max_slope(h), max_height=float(np.abs(h).max()), iterations=iterations,
        wall_time=time.perf_counter() - started,
    )


__all__ = ["DESIGN_BOUNDS", "DropDesign", "fit_drop_design"]
