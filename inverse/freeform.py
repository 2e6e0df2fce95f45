"""`fit_heightfield`: optimise the water heights themselves to throw a target caustic.

The Mitsuba 3 caustic-design tutorial's problem on our water, with what makes it work on
photographs:

- a coarse-to-fine schedule of map sizes (each stage's result is upsampled to start the
  next), the heights on a grid `supersample` times finer than each stage's map;
- `method="smooth"` (default): Large Steps' parameterisation `h = b·tanh((I + λL)⁻¹u / b)`
  (an exact DCT solve, `inverse.smooth`) with its max-normalised Adam; `method="adam"`: the
  tutorial's `h = b·tanh(u)` with per-entry Adam;
- `init="transport"` (default): start from the Poisson transport heights
  (`inverse.transport`), then refine by gradient;
- the loss: the brightness-independent `mean((img/mean(img) − ref/mean(ref))²)` summed over
  `levels` scales (`inverse.losses.multiscale_loss`), plus `smoothness · mean(|∇h|²)` and a
  penalty on slopes above `slope_bound` (slopes dimensionless);
- `water_steps > 0`: the design is the initial heights of a run (water at rest velocity) and
  the caustic is that of the surface after `water_steps` updates, so the water can make it.

Each stage runs its Adam steps as chunks of one `lax.scan` (one compile per stage), so
progress can be shown between chunks.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from jaxcaustics._checks import (
    check_bool,
    check_choice,
    check_callable,
    check_grid_size,
    check_int,
    check_scalar,
)

import jaxcaustics as jc
from jaxcaustics.water import _check_params

from . import _design as core
from .config import Optics
from .losses import ssim_psnr
from .targets import load_target, prepare_target, resample
from .transport import transport_heights

INITS = ("transport", "flat")

COARSE_SOLVERS = ("adam", "lm")
"""`coarse_solver`: `"adam"` (every stage by the method's Adam), `"lm"` (stages before the
last whose grid is at most `LM_MAX_GRID`² heights by optimistix Levenberg–Marquardt)."""

LM_RTOL, LM_ATOL = 1e-4, 1e-8
"""Tolerances of a Levenberg–Marquardt stage."""

LM_MAX_GRID = 32
"""Largest height grid a Levenberg–Marquardt stage takes (its Jacobian is `(pixels, N²)`)."""


@dataclasses.dataclass(frozen=True)
class HeightfieldFit:
    """The result of `fit_heightfield`.

    - `height`: `(N, N)` water heights that throw the caustic, world units (with
      `water_steps`, the surface after the run; otherwise `|h| < height_bound`).
    - `initial_height`: `(N, N)` the run's initial heights with `water_steps > 0`, else `None`.
    - `image`, `target`: `(R, R)` fitted caustic and the prepared target (mean 1).
    - `loss`: final image loss (without the smoothness term); `history`: total loss per
      iteration, all stages; `stage_ends`: index of each stage's last entry.
    - `ssim`, `psnr`: fit vs target; `iterations`; `wall_time` (s); `seconds_per_iteration`
      per stage (compile excluded: each stage is timed on a second, warm call when
      `time_stages`, else it includes the compile).
    - `max_slope`: the largest slope `|∇h|` of `height` (dimensionless, forward
      differences): what the design asks of the water; `max_height`: `max |h|` (world units).
    - `method`, `init`: the choices made.
    """

    height: np.ndarray
    image: np.ndarray
    target: np.ndarray
    loss: float
    history: np.ndarray
    stage_ends: tuple
    ssim: float
    psnr: float
    iterations: int
    wall_time: float
    seconds_per_iteration: tuple
    max_slope: float = float("nan")
    max_height: float = float("nan")
    initial_height: np.ndarray | None = None
    method: str = "smooth"
    init: str = "transport"


def default_sizes(resolution: int) -> tuple:
    """Map sizes of the coarse-to-fine schedule: `R/4, R/2, R` (those ≥ 16)."""
    return tuple(s for s in (resolution // 4, resolution // 2) if s >= 16) + (resolution,)


def max_slope(h) -> float:
    """The largest `|∇h|` of `(N, N)` heights over the pool (`dx = 2/N`), dimensionless."""
    h = np.asarray(h, np.float64)
    gz, gx = np.gradient(h, 2.0 / h.shape[-1], axis=(-2, -1))
    return float(np.sqrt(gz**2 + gx**2).max())



@dataclasses.dataclass(frozen=True)
class _Plan:
    """A checked fit configuration (the same for every target of a batch)."""

    resolution: int
    sizes: tuple
    grids: tuple
    iterations: tuple
    learning_rates: tuple
    method: str
    init: object
    levels: int
    smoothing: float
    smoothness: float
    height_bound: float
    slope_bound: float
    slope_weight: float
    water_steps: int
    water: object
    optics: Optics
    seed: int
    dtype: object
    lm_stages: tuple = ()


def _per_stage(name, value, count, check):
    values = (value,) * count if np.ndim(value) == 0 else tuple(value)
    if len(values) != count:
        raise ValueError(f"{name} must be a number or one per stage ({count}), got {value!r}")
    return tuple(check(v) for v in values)


def make_plan(
    resolution: int,
    *,
    sizes=None,
    iterations=None,
    optics=None,
    height_bound=None,
    smoothness=None,
    learning_rate=None,
    method="smooth",
    init="transport",
    supersample=1,
    levels=None,
    smoothing=None,
    slope_bound=None,
    slope_weight=10.0,
    water_steps=0,
    water=None,
    seed=0,
    dtype=None,
    coarse_solver="adam",
    lm_steps=20,
) -> _Plan:
    """Check every fit option (before any work) and fill in the method's defaults."""
    method = check_choice("method", method, core.METHODS)
    coarse_solver = check_choice("coarse_solver", coarse_solver, COARSE_SOLVERS)
    lm_steps = check_int("lm_steps", lm_steps, minimum=1)
    seed = check_int("seed", seed, minimum=0)
    if height_bound is None:
        height_bound = 0.6 if method == "smooth" else 0.3
    height_bound = float(check_scalar("height_bound", height_bound, gt=0))
    smooth_default = 0.0 if method == "smooth" else 1e-4
    smoothness = float(check_scalar("smoothness", smooth_default if smoothness is None else smoothness, ge=0))
    supersample = check_int("supersample", supersample, minimum=1, maximum=8)
    levels = check_int("levels", (3 if method == "smooth" else 1) if levels is None else levels,
                       minimum=1, maximum=8)
    smoothing = float(check_scalar("smoothing", 0.25 if smoothing is None else smoothing, ge=0))
    slope_bound = float("inf") if slope_bound is None else float(check_scalar("slope_bound", slope_bound, gt=0))
    slope_weight = float(check_scalar("slope_weight", slope_weight, ge=0))
    water_steps = check_int("water_steps", water_steps, minimum=0)
    water = _check_params(water, "water") if water_steps else None
    optics = Optics() if optics is None else optics
    if not isinstance(optics, Optics):
        raise TypeError(f"optics must be an inverse.Optics, got {type(optics).__name__}")
    r = resolution
    if sizes is None:
        sizes = default_sizes(r) if method == "adam" else (r,)
        if coarse_solver == "lm" and method == "smooth" and r > LM_MAX_GRID * supersample:
            sizes = (LM_MAX_GRID // supersample, r)
    else:
        if isinstance(sizes, (str, bytes)) or not hasattr(sizes, "__len__"):
            raise TypeError(f"sizes must be a sequence of grid sizes, got {sizes!r}")
        sizes = tuple(check_grid_size(f"sizes[{k}]", s, minimum=4) for k, s in enumerate(sizes))
    if not sizes or sizes[-1] != r:
        raise ValueError(f"sizes must be grid sizes >= 4 ending at the resolution {r}, got {sizes}")
    if iterations is None:
        iterations = 200 if method == "adam" else 1000
    its = (iterations,) * len(sizes) if np.ndim(iterations) == 0 else tuple(iterations)
    if len(its) != len(sizes):
        raise ValueError(f"iterations must be an integer >= 1 or one per stage ({len(sizes)}), "
                         f"got {iterations!r}")
    its = tuple(check_int("iterations", i, minimum=1) for i in its)
    lm = tuple(coarse_solver == "lm" and k < len(sizes) - 1 and supersample * s <= LM_MAX_GRID
               for k, s in enumerate(sizes))
    its = tuple(lm_steps if m else i for i, m in zip(its, lm))  # an LM stage: its steps
    if learning_rate is None:
        if method == "adam":  # 0.05 on the coarsest grid down to 0.005 on the finest
            learning_rate = tuple(0.05 * 0.1 ** (k / max(len(sizes) - 1, 1)) for k in range(len(sizes)))
        else:
            learning_rate = 0.1
    lrs = _per_stage("learning_rate", learning_rate, len(sizes),
                     lambda a: float(check_scalar("learning_rate", a, gt=0)))
    if isinstance(init, str):
        init = check_choice("init", init, INITS)
    elif init is not None:
        h = np.asarray(init, np.float64)
        if h.ndim != 2 or h.shape[0] != h.shape[1] or not np.all(np.isfinite(h)):
            raise ValueError(f"init must be 'transport', 'flat' or a finite square (n, n) "
                             f"heightfield, got shape {h.shape}")
        if np.any(np.abs(h) >= height_bound):
            raise ValueError(f"init heights must satisfy |h| < height_bound = {height_bound}")
        init = h
    else:
        init = "flat"
    return _Plan(r, sizes, tuple(supersample * s for s in sizes), its, lrs, method, init, levels,
                 smoothing, smoothness, height_bound, slope_bound, slope_weight, water_steps,
                 water, optics, seed, dtype or jnp.result_type(float), lm)


def _hyper(plan: _Plan, lr: float, grid: int) -> core.Hyper:
    d = plan.dtype
    # λ = (ℓ / dx)²: the same smoothing length ℓ (world units) on every grid
    lam = (plan.smoothing * grid / 2.0) ** 2
    # numpy scalars: no eager conversion compiled per leaf; jit takes them as arrays
    return core.Hyper(np.asarray(lr, d), np.asarray(plan.smoothness, d),
                      np.asarray(plan.height_bound, d), np.asarray(lam, d),
                      np.asarray(plan.slope_bound, d), np.asarray(plan.slope_weight, d),
                      plan.water)


def _resize(h: np.ndarray, n: int) -> np.ndarray:
    if h.shape[-1] == n:
        return h
    if h.shape[-1] > n:
        return np.stack([resample(x, n) for x in h])
    from skimage.transform import resize

    return np.stack([resize(x, (n, n), order=1, mode="edge", anti_aliasing=False) for x in h])


def _initial(plan: _Plan, targets: np.ndarray) -> np.ndarray:
    """`(B, n, n)` starting heights on the first stage's grid."""
    n, b = plan.grids[0], plan.height_bound
    if isinstance(plan.init, np.ndarray):
        return _resize(np.repeat(plan.init[None], targets.shape[0], 0), n)
    rng = np.random.default_rng(plan.seed)
    # flat water plus noise 1e-4·(64/n) high (slopes ~0.3 % whatever the grid): the
    # box-footprint caustics have zero gradient at exactly flat water. The same for every
    # target of a batch: a batched fit equals the fits one by one.
    noise = 1e-4 * min(1.0, 64 / n) * np.repeat(rng.standard_normal((1, n, n)), targets.shape[0], 0)
    if plan.init == "flat":
        return noise
    out = []
    for t in targets:
        h, _ = transport_heights(resample(t, plan.sizes[0]), n, optics=plan.optics, dtype=plan.dtype)
        out.append(h * min(1.0, 0.8 * b / max(np.abs(h).max(), 1e-12)))
    return np.stack(out)  # smooth transport heights: no noise needed


def _chunks(iterations: int, most: int = 50) -> tuple:
    """Split a stage's iterations into equal chunks (one compile), at most `most` long."""
    if iterations <= most:
        return (iterations,)
    size = max(d for d in range(1, most + 1) if iterations % d == 0)
    if size < 10:
        return (iterations,)
    return (size,) * (iterations // size)


def _current(plan: _Plan, u, hyper, size: int):
    """`(surface (N, N), caustic (size, size))` of batch entry 0 at parameters `u` `(B, N, N)`."""
    cfg = core.Config(size, 1, plan.method, plan.levels, plan.water_steps)
    h0 = core.design_jit(u[0], hyper, cfg)
    s, img = core.render_jit(h0, plan.optics, hyper, cfg)
    return np.asarray(s, np.float64), np.asarray(img, np.float64)


def run(plan: _Plan, targets: np.ndarray, *, runner=None, lm_runner=None, place=None,
        fetch=None, progress=None, callback=None, verbose=False, time_stages=False):
    """The coarse-to-fine stages on a batch of prepared targets `(B, R, R)` (mean 1).

    `runner(states, targets, optics, hyper, cfg)` runs one chunk (default `_design.chunk_jit`),
    `lm_runner(us, targets, optics, hyper, cfg, solver)` one least-squares stage (default
    `_design.lm_stage_jit`), `place(x)` puts an array with a leading batch axis on the devices
    (default as is) and `fetch(x)` brings such an array back whole (default `np.asarray`).

    **Returns:** a dict of `(B, …)` numpy arrays and per-stage timings.
    """
    runner = core.chunk_jit if runner is None else runner
    lm_runner = core.lm_stage_jit if lm_runner is None else lm_runner
    place = (lambda x: x) if place is None else place
    fetch = np.asarray if fetch is None else fetch
    dtype = plan.dtype
    h = _initial(plan, targets)
    batch = targets.shape[0]
    histories, ends, per_it = [], [], []
    total_its, done = int(sum(plan.iterations)), 0
    for k, (size, n, it, lr) in enumerate(zip(plan.sizes, plan.grids, plan.iterations, plan.learning_rates)):
        h = _resize(h, n)
        hyper = _hyper(plan, lr, n)
        tk = place(np.stack([resample(t, size) for t in targets]).astype(dtype))
        u = core.parameter_jit(np.asarray(h, dtype), hyper, plan.method)
        z = np.zeros(u.shape, dtype)
        states = tuple(place(x) for x in (u, z, z, np.zeros((batch,), dtype)))
        if plan.lm_stages and plan.lm_stages[k]:
            cfg = core.Config(size, it, plan.method, plan.levels, plan.water_steps)
            solver = optx.LevenbergMarquardt(rtol=LM_RTOL, atol=LM_ATOL)
            if time_stages:
                jax.block_until_ready(lm_runner(states[0], tk, plan.optics, hyper, cfg, solver))
            t0 = time.perf_counter()
            u, losses = lm_runner(states[0], tk, plan.optics, hyper, cfg, solver)
            states = (u,) + states[1:]
            losses = np.asarray(fetch(losses), np.float64)
            done += it
            if progress is not None:
                progress({"stage": k, "size": size, "done": done, "total": total_its,
                          "loss": float(np.mean(losses[:, -1])),
                          "current": functools.partial(_current, plan, states[0], hyper, size)})
            stage_losses = [losses]
            pieces = ()
        else:
            pieces = _chunks(it)
            cfg = core.Config(size, pieces[0], plan.method, plan.levels, plan.water_steps)
            stage_losses = []
        if pieces:
            if time_stages:
                jax.block_until_ready(runner(states, tk, plan.optics, hyper, cfg))
            t0 = time.perf_counter()
        for piece in pieces:
            states, losses = runner(states, tk, plan.optics, hyper, cfg)
            losses = np.asarray(fetch(losses), np.float64)
            stage_losses.append(losses)
            done += piece
            if progress is not None:
                progress({"stage": k, "size": size, "done": done, "total": total_its,
                          "loss": float(np.mean(losses[:, -1])),
                          "current": functools.partial(_current, plan, states[0], hyper, size)})
        seconds = time.perf_counter() - t0
        per_it.append(seconds / it)
        losses = np.concatenate(stage_losses, axis=1)
        histories.append(losses)
        ends.append(sum(x.shape[1] for x in histories) - 1)
        h = np.asarray(fetch(core.design_jit(states[0], hyper, cfg)), np.float64)
        info = {"stage": k, "size": size, "grid": n, "iterations": int(it),
                "loss": float(np.mean(losses[:, -1])), "seconds": seconds,
                "seconds_per_iteration": seconds / it}
        if callback is not None:
            callback(info)
        if verbose:
            print(f"  stage {k}: {size}² map, {n}² heights, {it} iterations, loss "
                  f"{info['loss']:.3e}, {1e3 * seconds / it:.1f} ms/iteration")
    cfg = core.Config(plan.resolution, 1, plan.method, plan.levels, plan.water_steps)
    hyper = _hyper(plan, plan.learning_rates[-1], plan.grids[-1])
    surfaces, images = [], []
    for x in h:
        s, img = core.render_jit(jnp.asarray(x, dtype), plan.optics, hyper, cfg)
        surfaces.append(np.asarray(s, np.float64))
        images.append(np.asarray(img, np.float64))
    return {"design": h, "height": np.stack(surfaces), "image": np.stack(images),
            "history": np.concatenate(histories, axis=1), "stage_ends": tuple(ends),
            "seconds_per_iteration": tuple(per_it), "iterations": total_its,
            "parameters": states[0]}


def result(plan: _Plan, out: dict, index: int, target: np.ndarray, started: float) -> HeightfieldFit:
    """The `HeightfieldFit` of batch entry `index` of `run`'s output."""
    image, height = out["image"][index], out["height"][index]
    a = image / (image.mean() if image.mean() > 0 else 1.0)
    b = target / (target.mean() if target.mean() > 0 else 1.0)
    final = float(np.mean((a - b) ** 2))  # `losses.loss` in numpy (no eager compiles)
    ssim, psnr = ssim_psnr(image / max(image.mean(), 1e-12), target)
    init = plan.init if isinstance(plan.init, str) else "given"
    return HeightfieldFit(
        height=height, image=image, target=target, loss=final,
        history=out["history"][index], stage_ends=out["stage_ends"], ssim=ssim, psnr=psnr,
        iterations=out["iterations"], wall_time=time.perf_counter() - started,
        seconds_per_iteration=out["seconds_per_iteration"], max_slope=max_slope(height),
        max_height=float(np.abs(height).max()),
        initial_height=out["design"][index] if plan.water_steps else None,
        method=plan.method, init=init,
    )


def read_target(target, resolution):
    """A path or an array → the prepared `(R, R)` target (mean 1), checked."""
    if isinstance(target, (str, bytes)) or hasattr(target, "__fspath__"):
        return load_target(target, resolution)
    return prepare_target(target, resolution)


def fit_heightfield(
    target,
    *,
    resolution: int | None = None,
    sizes=None,
    iterations=None,
    optics: Optics | None = None,
    height_bound: float | None = None,
    smoothness: float | None = None,
    learning_rate=None,
    init="transport",
    seed: int = 0,
    method: str = "smooth",
    supersample: int = 1,
    levels: int | None = None,
    smoothing: float | None = None,
    slope_bound: float | None = None,
    slope_weight: float = 10.0,
    water_steps: int = 0,
    water: jc.WaterParams | None = None,
    callback: Callable[[dict], None] | None = None,
    progress: Callable[[dict], None] | None = None,
    verbose: bool = False,
    time_stages: bool = False,
    dtype=None,
    coarse_solver: str = "adam",
    lm_steps: int = 20,
) -> HeightfieldFit:
    """Fit water heights whose floor caustics reproduce `target` (a photograph, a logo).

    **Arguments:**

    - `target`: image array `(H, H)`/`(H, H, C)` (non-negative, finite, not all black) or a
      path; resampled to `resolution` (default `H`) and normalised to mean 1.
    - `sizes`: the map sizes of the coarse-to-fine stages, ending at `resolution` (default
      one stage `(R,)` for `"smooth"` (the transport start does the coarse work),
      `default_sizes` for `"adam"`); a stage's heights are on a `supersample × size` grid.
    - `iterations`: Adam steps per stage (an int, or one per stage; default 1000 for
      `"smooth"`, 200 for `"adam"`).
    - `optics`: `inverse.Optics` (default `Optics()`); `height_bound`: `|h| < b`, world
      units (default 0.6 for `"smooth"`, 0.3 for `"adam"`; the pool is `optics.depth` deep).
    - `method`: `"smooth"` (Large Steps: `h = b·tanh((I + λL)⁻¹u / b)`, max-normalised Adam)
      or `"adam"` (`h = b·tanh(u)`, per-entry Adam); see the module docstring.
    - `smoothing`: the smoothing length `ℓ` of `"smooth"` in world units (default 0.25):
      `λ = (ℓ / dx)²` on each grid; `smoothness`: weight of
      `mean(|∇h|²)` (default 0 for `"smooth"`, 1e-4 for `"adam"`).
    - `learning_rate`: a float or one per stage (default: `"smooth"` 0.1 (world units of
      `u`), `"adam"` 0.05 down to 0.005 geometrically).
    - `init`: `"transport"` (default: the Poisson transport heights of the first stage's
      target, scaled into `0.8·b`), `"flat"` (flat water plus `1e-4` noise, `seed`), `None`
      (= `"flat"`) or `(n, n)` heights (`|h| < b`).
    - `supersample`: heights per map pixel along each axis (1–8; Mitsuba's tutorial uses 4).
    - `levels`: scales of the multiscale loss (default 3 for `"smooth"`, 1 for `"adam"`).
    - `slope_bound`: optional bound on `|∂h/∂x|`, `|∂h/∂z|` (dimensionless), enforced by the
      penalty `slope_weight · mean(relu(|slope| − bound)²)`; the fit reports `max_slope`.
    - `water_steps`: `> 0` fits the initial heights of a run of that many updates of `water`
      (`WaterParams`, default the paper's) starting at rest; the caustic is the run's.
    - `callback(dict)` after each stage; `progress(dict)` after each chunk of iterations
      (`{"stage", "size", "done", "total", "loss", "current"}`, where `current()` renders
      the surface and caustic reached so far, on demand); `verbose` prints each stage.
    - `time_stages`: compile each stage's chunk first and time the warm runs (benchmarks).
    - `coarse_solver`: `"adam"` (default) or `"lm"`: the stages before the last with at most
      `LM_MAX_GRID`² heights are solved by optimistix Levenberg–Marquardt (at most
      `lm_steps` steps, their iterations) on the same objective as a residual; with `"lm"`
      and no `sizes`, `"smooth"` runs `(32, R)`.

    **Returns:** a `HeightfieldFit`.
    """
    started = time.perf_counter()
    check_callable("callback", callback)
    check_callable("progress", progress)
    verbose = check_bool("verbose", verbose)
    time_stages = check_bool("time_stages", time_stages)
    target = read_target(target, resolution)
    plan = make_plan(
        target.shape[0], sizes=sizes, iterations=iterations, optics=optics,
        height_bound=height_bound, smoothness=smoothness, learning_rate=learning_rate,
        method=method, init=init, supersample=supersample, levels=levels, smoothing=smoothing,
        slope_bound=slope_bound, slope_weight=slope_weight, water_steps=water_steps,
        water=water, seed=seed, dtype=dtype, coarse_solver=coarse_solver, lm_steps=lm_steps,
    )
    out = run(plan, target[None], progress=progress, callback=callback, verbose=verbose,
              time_stages=time_stages)
    return result(plan, out, 0, target, started)
