"""`fit_drops`: droplet centres, radii, strengths (and fall times) from a caustic image."""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxcaustics as jc
from jaxcaustics._checks import (
    as_float_array,
    check_bool,
    check_callable,
    check_grid_size,
    check_int,
    check_scalar,
)
from jaxcaustics.metrics import caustic_error

from . import init as _init
from ._solve import STATUS, blur, blur_matrix, make_solver, solve
from .losses import loss as image_loss, residual as image_residual, ssim_psnr
from .model import render_drops
from .config import Optics
from .params import Bounds, check_theta, constrain, unconstrain
from .targets import load_target, prepare_target, resample


@dataclasses.dataclass(frozen=True)
class DropFit:
    """The result of `fit_drops` (numpy arrays and Python numbers).

    - `drops`: the fitted `jaxcaustics.Drops` (centres `(M, 2)`, radii, strengths in world
      units; `step` the rounded fall times).
    - `theta`: `(M, 4)` rows `(x, z, radius, strength)`, or `(M, 5)` with the fractional
      `fall_time` (updates) last.
    - `loss`: final `mean((a − b)²)` at full resolution (brightness-normalised if chosen).
    - `result`: the optimistix outcome of the last stage (`"successful"`, `"max_steps_reached"`,
      `"nonfinite"`, `"failed"`).
    - `history`: loss before and after every solver step, all stages in order (each stage at
      its own resolution and blur); `stage_ends[k]` is the index of stage `k`'s last entry.
    - `ssim`, `psnr` (dB), `caustic_error` (`‖a − b‖/‖b − 1‖`, `jaxcaustics.metrics`): fit
      `image` vs `target`; NaN for a flat target (no modulation: undefined), `None` in JSON.
    - `iterations`: solver steps, all stages (of the chosen start); `wall_time`: seconds.
    - `image`, `target`: `(R, R)` fitted caustic and the prepared target (mean 1).
    - `start_losses`: per start, the loss after the batched stages (the best is kept).
    """

    drops: jc.Drops
    theta: np.ndarray
    loss: float
    result: str
    history: np.ndarray
    stage_ends: tuple
    ssim: float
    psnr: float
    caustic_error: float
    iterations: int
    wall_time: float
    image: np.ndarray
    target: np.ndarray
    start_losses: np.ndarray
    solver: str = ""

    @property
    def fall_time(self):
        """`(M,)` fractional fall times (updates), or `None` when they were not fitted."""
        return self.theta[:, 4] if self.theta.shape[1] == 5 else None

    def to_json(self) -> dict:
        """A JSON-serialisable summary (drops in world units, metrics, history)."""
        drops = []
        for row in self.theta:
            d = {"center": [float(row[0]), float(row[1])], "radius": float(row[2]),
                 "strength": float(row[3])}
            d["step"] = float(row[4]) if row.shape[0] == 5 else 0
            drops.append(d)
        return {
            "drops": drops,
            "loss": self.loss,
            "result": self.result,
            "ssim": self.ssim,
            "psnr": self.psnr,
            "caustic_error": self.caustic_error if np.isfinite(self.caustic_error) else None,
            "iterations": self.iterations,
            "wall_time": self.wall_time,
            "solver": self.solver,
            "history": [float(v) for v in self.history],
            "stage_ends": list(self.stage_ends),
        }


class _Config(eqx.Module):
    n: int = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    resolution: int = eqx.field(static=True)
    brightness_independent: bool = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)


@eqx.filter_jit
def _fit_stage(z0, target, blur_m, water, optics, bounds, solver, config: _Config):
    """Batched solve of one stage: `z0` `(S, M, K)` → `(z, status, steps, history, loss)`."""

    def residual(z, args):
        target, blur_m, water, optics, bounds = args
        theta = constrain(z, bounds, config.steps)
        img = render_drops(theta, config.n, config.steps, water, optics, config.resolution)
        return image_residual(blur(img, blur_m), target,
                              brightness_independent=config.brightness_independent)

    args = (target, blur_m, water, optics, bounds)

    def one(z):
        z, status, k, hist = solve(solver, residual, z, args, config.max_steps)
        r = residual(z, args)
        return z, status, k, hist, jnp.sum(r * r)

    return jax.vmap(one)(z0)


def default_schedule(resolution: int) -> tuple:
    """Coarse-to-fine stages `((R_k, σ_k), …)`: map resolution and blur σ (pixels of `R_k`).

    All starts at `R/2` blurred by 1 px, then the best at `R` unblurred (each stage is one
    compilation: two stages keep the first call's compile time down). Below 32² one stage.
    """
    stages = [(resolution // 2, 1.0)]
    stages = [(r, s) for r, s in stages if r >= 16 and resolution % r == 0]
    return tuple(stages) + ((resolution, 0.0),)


def check_schedule(schedule, resolution: int) -> tuple:
    """A non-empty sequence of `(R_k, σ_k)` pairs: `R_k` integers >= 4 dividing or equal to
    the target resolution's chain, `σ_k >= 0` finite pixels, the last `R_k` = `resolution`."""
    if isinstance(schedule, (str, bytes)) or not hasattr(schedule, "__len__"):
        raise TypeError(f"schedule must be a sequence of (resolution, sigma) pairs, got {schedule!r}")
    stages = tuple(schedule)
    if not stages:
        raise ValueError("schedule must have at least one (resolution, sigma) stage, got an empty one")
    out = []
    for k, stage in enumerate(stages):
        if isinstance(stage, (str, bytes)) or not hasattr(stage, "__len__") or len(stage) != 2:
            raise ValueError(f"schedule[{k}] must be a (resolution, sigma) pair, got {stage!r}")
        rk = check_grid_size(f"schedule[{k}] resolution", stage[0], minimum=4)
        sk = float(check_scalar(f"schedule[{k}] sigma", stage[1], ge=0))
        out.append((rk, sk))
    if out[-1][0] != resolution:
        raise ValueError(f"the last schedule stage must be the target resolution {resolution}, "
                         f"got {stages[-1]}")
    return tuple(out)


def _init_theta(init, target, n_drops, n, steps, water, optics, bounds, fit_time, rng, dtype):
    """Physical start `(M, 4|5)` from `init` ("auto", "random", Drops or an array)."""
    k = 5 if fit_time else 4
    if isinstance(init, str):
        if init == "random":
            return _init.random_drops(n_drops, bounds, rng, steps=steps if fit_time else None)
        if init != "auto":
            raise ValueError(f"init must be 'auto', 'random', a Drops or an (M, 4|5) array, got {init!r}")
        r = target.shape[0]
        templates = {}
        for radius in _init.TEMPLATE_RADII:
            if not float(bounds.radius[0]) <= radius <= float(bounds.radius[1]):
                continue
            theta = jnp.asarray([[0.0, 0.0, radius, _init.TEMPLATE_STRENGTH]], dtype)
            img = np.asarray(render_drops(theta, n, steps, water, optics, r), np.float64)
            templates[radius] = (img - img.mean()) / _init.TEMPLATE_STRENGTH
        theta = _init.matched_drops(target, templates, n_drops, bounds)
        if fit_time:
            theta = np.concatenate([theta, np.zeros((n_drops, 1))], axis=1)
        return theta
    if isinstance(init, jc.Drops):
        cols = [np.asarray(init.center), np.asarray(init.radius)[:, None],
                np.asarray(init.strength)[:, None]]
        if fit_time:
            cols.append(np.asarray(init.step, np.float64)[:, None])
        theta = np.concatenate(cols, axis=1)
    else:
        theta = np.asarray(init, np.float64)
        if theta.ndim == 2 and theta.shape[1] == 4 and fit_time:
            theta = np.concatenate([theta, np.zeros((theta.shape[0], 1))], axis=1)
    theta = check_theta("init", theta, bounds, steps)
    if theta.shape != (n_drops, k):
        raise ValueError(f"init must describe n_drops={n_drops} drops, shape ({n_drops}, {k}), "
                         f"got {theta.shape}")
    return theta


def fit_drops(
    target,
    n_drops: int,
    *,
    steps: int,
    size: int | None = None,
    resolution: int | None = None,
    water: jc.WaterParams | None = None,
    optics: Optics | None = None,
    init="auto",
    solver="levenberg-marquardt",
    starts: int = 4,
    fit_time: bool = False,
    brightness_independent: bool = True,
    schedule=None,
    bounds: Bounds | None = None,
    max_steps: int = 60,
    rtol: float = 1e-4,
    atol: float = 1e-6,
    seed: int = 0,
    callback: Callable[[dict], None] | None = None,
    verbose: bool = False,
    dtype=None,
) -> DropFit:
    """Fit `n_drops` droplets so that `floor_caustics(simulate(…))` reproduces `target`.

    The drops land on flat resting water (or at fitted fractional fall times, `fit_time`),
    then `steps` updates of `water` run on an `(size, size)` grid; the floor caustics under
    `optics` are compared with the target at each stage of a coarse-to-fine `schedule`
    (blurred, lower-resolution maps first), from `starts` starting points solved together
    (`vmap`); the best start after the coarse stages is refined at full resolution.

    **Arguments:**

    - `target`: an image array `(H, H)` or `(H, H, C)` (non-negative; RGB → Rec. 709
      luminance) or a path that `jaxcaustics.read_image` reads. Resampled to `resolution`
      (default `H`) and normalised to mean 1.
    - `n_drops`: number of drops `M ≥ 0` (0: flat water, nothing to fit).
    - `steps`: water updates after the drops land (static).
    - `size`: water grid `N` (default the target resolution).
    - `water`: `jaxcaustics.WaterParams` (default `None`: `WaterParams()`); `optics`:
      `inverse.Optics` (default `Optics()`); both built at call time.
    - `init`: `"auto"` (matched filter on the target, `inverse.init`), `"random"`, a
      `jaxcaustics.Drops` or an `(M, 4|5)` array `(x, z, radius, strength[, fall_time])`.
      Further starts are random perturbations of it.
    - `solver`: `"levenberg-marquardt"`, `"gauss-newton"` (optimistix least squares on the
      pixel residual), `"bfgs"` (optimistix minimise on the scalar loss) or an optimistix
      solver instance (then `rtol`/`atol` are its own).
    - `fit_time`: also fit each drop's fall time (smooth two-step relaxation, `inverse.model`).
    - `brightness_independent`: compare `img/mean(img)` with `target/mean(target)`.
    - `schedule`: `((R_k, σ_k), …)` stages, see `default_schedule`.
    - `bounds`: `inverse.Bounds` physical ranges (by reparameterisation; default `Bounds()`).
    - `max_steps`: solver steps per stage (>= 1); `rtol`, `atol`: solver tolerances, finite
      and > 0 (last stage; coarse stages use 10× looser ones).
    - `callback`: called after each stage with a dict (`stage`, `resolution`, `sigma`,
      `losses`, `steps`, `seconds`); `verbose` prints the same.

    **Returns:** a `DropFit`.
    """
    started = time.perf_counter()
    n_drops = check_int("n_drops", n_drops, minimum=0)
    steps = check_int("steps", steps, minimum=0)
    starts = check_int("starts", starts, minimum=1)
    max_steps = check_int("max_steps", max_steps, minimum=1)
    seed = check_int("seed", seed, minimum=0)
    rtol = float(check_scalar("rtol", rtol, gt=0))
    atol = float(check_scalar("atol", atol, gt=0))
    fit_time = check_bool("fit_time", fit_time)
    brightness_independent = check_bool("brightness_independent", brightness_independent)
    verbose = check_bool("verbose", verbose)
    check_callable("callback", callback)
    water = jc.WaterParams() if water is None else water
    optics = Optics() if optics is None else optics
    bounds = Bounds() if bounds is None else bounds
    if not isinstance(water, jc.WaterParams):
        raise TypeError(f"water must be a jaxcaustics.WaterParams, got {type(water).__name__}")
    if not isinstance(optics, Optics):
        raise TypeError(f"optics must be an inverse.Optics, got {type(optics).__name__}")
    if not isinstance(bounds, Bounds):
        raise TypeError(f"bounds must be an inverse.Bounds, got {type(bounds).__name__}")
    if isinstance(target, (str, bytes)) or hasattr(target, "__fspath__"):
        target = load_target(target, resolution)
    else:
        target = prepare_target(target, resolution)
    r = target.shape[0]
    n = r if size is None else check_grid_size("size", size, minimum=4)
    schedule = default_schedule(r) if schedule is None else check_schedule(schedule, r)
    make_solver(solver, rtol, atol)  # checks the name or type
    if isinstance(init, str) and init not in ("auto", "random"):
        raise ValueError(f"init must be 'auto', 'random', a Drops or an (M, 4|5) array, got {init!r}")
    dtype = dtype or jnp.result_type(float)
    rng = np.random.default_rng(seed)

    if n_drops == 0:
        theta = np.zeros((0, 5 if fit_time else 4))
        return _result(theta, target, n, steps, water, optics, brightness_independent, "successful",
                       np.asarray([]), (), 0, started, np.zeros(1), str(solver), dtype)

    theta0 = _init_theta(init, target, n_drops, n, steps, water, optics, bounds, fit_time, rng, dtype)
    thetas = _init.jitter(theta0, starts, bounds, rng)
    z = jnp.asarray(np.stack([np.asarray(unconstrain(t, bounds, steps)) for t in thetas]), dtype)
    histories, stage_ends, total_steps, status = [], [], 0, 0
    start_losses = np.zeros(starts)
    for k, (rk, sigma) in enumerate(schedule):
        last = k == len(schedule) - 1
        t_stage = time.perf_counter()
        if last and z.shape[0] > 1:
            z = z[int(np.argmin(start_losses))][None]
        tk = jnp.asarray(_stage_target(target, rk, sigma), dtype)
        bm = blur_matrix(rk, sigma, dtype)
        tol = 1.0 if last else 10.0
        slv = make_solver(solver, rtol * tol, atol * tol)
        cfg = _Config(n, steps, rk, bool(brightness_independent), max_steps)
        z, st, ks, hist, losses = jax.block_until_ready(
            _fit_stage(z, tk, bm, water, optics, bounds, slv, cfg))
        losses = np.asarray(losses)
        if not last:
            start_losses = np.where(np.isfinite(losses), losses, np.inf)
        best = int(np.argmin(np.where(np.isfinite(losses), losses, np.inf)))
        h = np.asarray(hist[best])
        h = h[np.isfinite(h)]
        histories.append(h)
        stage_ends.append(sum(len(x) for x in histories) - 1)
        total_steps += int(ks[best])
        status = int(st[best])
        info = {"stage": k, "resolution": rk, "sigma": sigma, "losses": losses.tolist(),
                "steps": np.asarray(ks).tolist(), "seconds": time.perf_counter() - t_stage}
        if callback is not None:
            callback(info)
        if verbose:
            print(f"  stage {k}: {rk}² σ={sigma:g} px  best loss {losses[best]:.3e}  "
                  f"steps {int(ks[best])}  ({info['seconds']:.1f} s, {len(losses)} starts)")
    theta = np.asarray(constrain(z[0], bounds, steps), np.float64)
    return _result(theta, target, n, steps, water, optics, brightness_independent, STATUS[status],
                   np.concatenate(histories), tuple(stage_ends), total_steps, started,
                   start_losses, str(solver), dtype)


def _stage_target(target: np.ndarray, resolution: int, sigma: float) -> np.ndarray:
    t = resample(target, resolution)
    b = np.asarray(blur_matrix(resolution, sigma, jnp.float32), np.float64)
    return b @ t @ b.T


def _caustic_error(image, target) -> float:
    """`jaxcaustics.metrics.caustic_error`, NaN for a flat target (undefined there)."""
    if not np.any(np.asarray(target) != 1.0):
        return float("nan")
    return float(caustic_error(jnp.asarray(image), jnp.asarray(target)))


def _result(theta, target, n, steps, water, optics, bi, result, history, stage_ends, iterations,
            started, start_losses, solver, dtype):
    r = target.shape[0]
    image = np.asarray(render_drops(jnp.asarray(theta, dtype), n, steps, water, optics, r), np.float64)
    final = float(image_loss(jnp.asarray(image), jnp.asarray(target), brightness_independent=bi))
    ssim, psnr = ssim_psnr(image, target)
    if theta.shape[0]:
        step = np.round(theta[:, 4]).astype(np.int32) if theta.shape[1] == 5 else None
        drops = jc.Drops(theta[:, :2], theta[:, 2], theta[:, 3], step)
    else:
        drops = None
    return DropFit(
        drops=drops, theta=theta, loss=final, result=result, history=np.asarray(history),
        stage_ends=stage_ends, ssim=ssim, psnr=psnr, caustic_error=_caustic_error(image, target),
        iterations=iterations, wall_time=time.perf_counter() - started, image=image,
        target=target, start_losses=np.asarray(start_losses), solver=solver,
    )
