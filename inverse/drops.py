"""`fit_drops`: droplet centres, radii, strengths and fall times from a caustic image (its
starts: `inverse.starts`)."""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax.numpy as jnp
import numpy as np

import jaxcaustics as jc
from jaxcaustics._checks import (
    check_bool,
    check_callable,
    check_grid_size,
    check_int,
    check_scalar,
)
from jaxcaustics.metrics import caustic_error

from ._solve import STATUS, make_solver
from ._stages import (COARSE_ACCEPT as COARSE_ACCEPT, CONVERGED_ERROR as CONVERGED_ERROR,
                      STALL_RTOL as STALL_RTOL, STALL_STEPS as STALL_STEPS, Stages,
                      check_schedule, default_schedule as default_schedule, descend,
                      solve_each)
from .config import Optics
from .losses import loss as image_loss, ssim_psnr
from .params import Bounds, host_constrain, host_unconstrain
from .starts import (CANDIDATE_POOL, INITS, _filter_starts, _init_thetas, _ring_starts,
                     filter_candidates, ring_candidates)
from .targets import load_target, prepare_target, saturation_level

SUCCESS_ERROR = 0.1
"""A fit is `"successful"` only when its solver converged and its caustic error
`‖a − b‖ / ‖b − 1‖` against the target is below this (10 % of the caustic's modulation)."""

AUTO_FACTOR = 0.05
"""`n_drops="auto"` adds drops (ring candidates, best first) while each new one lowers the
coarse-stage loss by at least this fraction of flat water's loss (`loss_m ≤ loss_(m−1) −
0.05 · loss_0`): a real drop of `M` equal ones explains about `1/M` of it, a spurious one
only what the coarse model's own error leaves."""

AUTO_PATIENCE = 2
"""`n_drops="auto"` stops after this many ring candidates in a row that do not earn their
place (each is skipped, the next one tried)."""

RESULTS = ("successful", "not_matched", "max_steps_reached", "nonfinite", "failed")
"""`DropFit.result`: `"not_matched"` means the solver converged but the caustic error is
`SUCCESS_ERROR` or more (a local minimum, or a target the model cannot make)."""


@dataclasses.dataclass(frozen=True)
class DropFit:
    """The result of `fit_drops` (numpy arrays and Python numbers).

    - `drops`: the fitted `jaxcaustics.Drops` (centres `(M, 2)`, radii, strengths in world
      units; `step` the rounded fall times).
    - `theta`: `(M, 4)` rows `(x, z, radius, strength)`, or `(M, 5)` with the fractional
      `fall_time` (updates) last.
    - `loss`: final `mean((a − b)²)` at full resolution (brightness-normalised if chosen).
    - `result`: `"successful"` (the solver converged *and* `caustic_error < success_error`),
      `"not_matched"` (converged, error too large), `"max_steps_reached"`, `"nonfinite"`,
      `"failed"`; `solver_result` is the last stage's optimistix outcome alone.
    - `history`: loss before and after every solver step, all stages in order (each stage at
      its own resolution and blur); `stage_ends[k]` is the index of stage `k`'s last entry.
    - `ssim`, `psnr` (dB), `caustic_error` (`‖a − b‖/‖b − 1‖`, `jaxcaustics.metrics`): fit
      `image` vs `target`; NaN for a flat target (no modulation: undefined), `None` in JSON.
    - `iterations`: solver steps, all stages (of the chosen start); `wall_time`: seconds.
    - `image`, `target`: `(R, R)` fitted caustic (clipped like the target where the target
      was saturated; normalised to mean 1 with `brightness_independent`, as the loss compares
      it) and the prepared target (mean 1).
    - `start_losses`: per start, the loss after the coarse stages (the best is kept), then
      that of the re-seeded best start where the re-seed lowered it (`inverse.reseed`).
    - `count_losses`: with `n_drops="auto"`, the coarse loss with `0, 1, 2, …` accepted
      drops, then that of the last candidate refused (if any).
    - `stage_seconds`: wall time of each stage (the first call of a shape includes compiling).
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
    solver_result: str = ""
    success_error: float = SUCCESS_ERROR
    count_losses: tuple = ()
    stage_seconds: tuple = ()
    schedule: tuple = ()
    stage_flat_losses: tuple = ()

    def relative_history(self) -> np.ndarray:
        """`history` divided, stage by stage, by the loss flat water has at that stage's
        resolution and blur (≈ caustic error²): comparable across stages, 1 = no better than
        flat water. The raw history jumps where a sharper stage begins."""
        h = np.asarray(self.history, np.float64).copy()
        if len(self.stage_flat_losses) != len(self.stage_ends):
            return h
        begin = 0
        for end, flat in zip(self.stage_ends, self.stage_flat_losses):
            h[begin:end + 1] /= flat if flat > 0 else 1.0
            begin = end + 1
        return h

    @property
    def fall_time(self):
        """`(M,)` fractional fall times (updates), or `None` when they were not fitted."""
        return self.theta[:, 4] if self.theta.shape[1] == 5 else None

    @property
    def successful(self) -> bool:
        return self.result == "successful"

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
            "solver_result": self.solver_result,
            "success_error": self.success_error,
            "ssim": self.ssim,
            "psnr": self.psnr,
            "caustic_error": self.caustic_error if np.isfinite(self.caustic_error) else None,
            "iterations": self.iterations,
            "wall_time": self.wall_time,
            "stage_seconds": list(self.stage_seconds),
            "solver": self.solver,
            "count_losses": list(self.count_losses),
            "history": [float(v) for v in self.history],
            "stage_ends": list(self.stage_ends),
            "schedule": [list(s) for s in self.schedule],
            "stage_flat_losses": list(self.stage_flat_losses),
        }




def fit_drops(
    target,
    n_drops,
    *,
    steps: int,
    size: int | None = None,
    resolution: int | None = None,
    water: jc.WaterParams | None = None,
    optics: Optics | None = None,
    init="auto",
    solver="levenberg-marquardt",
    starts: int = 4,
    fit_time: bool = True,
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
    success_error: float = SUCCESS_ERROR,
    saturation="auto",
    progress: bool = False,
    max_drops: int = 8,
    auto_factor: float = AUTO_FACTOR,
    reseed: bool = True,
) -> DropFit:
    """Fit droplets so that `floor_caustics(simulate(…))` reproduces `target`.

    Each drop falls at a fitted fractional update (`fit_time`, the default; a smooth two-step
    relaxation, `inverse.model`) onto resting water, then `steps` updates of `water` run on
    an `(size, size)` grid; the floor caustics under `optics` are compared with the target at
    each stage of a coarse-to-fine `schedule` (coarser water in space and time, lower map
    resolution and blur first). Starts come from the target's caustic rings (the space-time
    matched filter `inverse.init.space_time_drops`: centres, fall times, signs and radii
    before any gradient step); the best start after the coarse stages is refined at full
    resolution.

    **Arguments:**

    - `target`: an image array `(H, H)` or `(H, H, C)` (non-negative; RGB → Rec. 709
      luminance) or a path that `jaxcaustics.read_image` reads. Resampled to `resolution`
      (default `H`) and normalised to mean 1.
    - `n_drops`: number of drops `M ≥ 0` (0: flat water, nothing to fit), or `"auto"`: add
      drops (ring candidates, best first, at most `max_drops`) while each lowers the coarse
      loss by at least `auto_factor` (default `AUTO_FACTOR`) times flat water's loss.
    - `steps`: water updates after the start (static).
    - `size`: water grid `N` (default the target resolution).
    - `water`: `jaxcaustics.WaterParams` (default `None`: `WaterParams()`); `optics`:
      `inverse.Optics` (default `Optics()`); both built at call time.
    - `init`: `"auto"` (the space-time matched filter: centre, fall time, sign and radius of
      each drop from one simulated drop's rings at every age, `inverse.init.space_time_drops`),
      `"rings"` (circle Hough transform, then each candidate's fall time and sign scored),
      `"matched"` (the matched filter,
      `inverse.init`, drops at update 0), `"random"`, a `jaxcaustics.Drops` or an `(M, 4|5)`
      array `(x, z, radius, strength[, fall_time])` (further starts perturb it).
    - `solver`: `"levenberg-marquardt"`, `"gauss-newton"`, `"bfgs"` or an optimistix solver
      instance (then `rtol`/`atol` are its own).
    - `starts`: starting points tried in the coarse stages (one compiled program serves all).
    - `fit_time`: fit each drop's fall time (default); `False` pins every drop to update 0.
    - `brightness_independent`: compare `img/mean(img)` with `target/mean(target)`.
    - `schedule`: `((R_k, σ_k[, f_k]), …)` stages, see `default_schedule`.
    - `bounds`: `inverse.Bounds` physical ranges (by reparameterisation; default `Bounds()`).
    - `max_steps`: solver steps per stage (>= 1); `rtol`, `atol`: solver tolerances, finite
      and > 0 (last stage; coarse stages use 10× looser ones).
    - `success_error`: caustic-error threshold of a `"successful"` result (default 0.1).
    - `saturation`: `"auto"` detects a clipped target (`inverse.targets.saturation_level`)
      and clips the model alike; `None` never; a number is the level (target units).
    - `callback`: called after each stage with a dict (`stage`, `resolution`, `sigma`,
      `factor`, `losses`, `loss`, `steps`, `seconds`, `image`); `verbose` prints the same;
      `progress` shows a tqdm bar (one tick per start and stage) with the current loss.
    - `reseed`: after a coarse stage whose fit is poor (loss at least `COARSE_ACCEPT` of flat
      water's), and after the last one when it is not matched, try
      every drop with its sign flipped or strength rescaled at shifted fall times (one
      batched forward pass, `inverse.reseed`) and solve again from the best (default `True`);
      a last stage still not matched then replaces, in turn, each drop by one the matched
      filter finds in the residual `target − fit` and solves again from the best
      (`inverse.redetect`), kept only where the loss falls; again while a round lowers the
      loss by a fifth (`REDETECT_CONTINUE`), at most `REDETECT_ROUNDS` (3) rounds.

    **Returns:** a `DropFit`.
    """
    started = time.perf_counter()
    p = _setup(target, n_drops, steps=steps, size=size, resolution=resolution, water=water,
               optics=optics, init=init, solver=solver, starts=starts, fit_time=fit_time,
               brightness_independent=brightness_independent, schedule=schedule,
               bounds=bounds, max_steps=max_steps, rtol=rtol, atol=atol, seed=seed,
               callback=callback, verbose=verbose, dtype=dtype, success_error=success_error,
               saturation=saturation, progress=progress, max_drops=max_drops,
               auto_factor=auto_factor, reseed=reseed)
    count_losses, first = (), 0
    if p.auto:
        zs, count_losses = _auto_count(p)
        first = 1 if len(p.schedule) > 1 else 0
    if p.n_drops == 0:
        return _result(np.zeros((0, p.k_cols)), p.target, np.ones_like(p.target),
                       p.brightness_independent, "successful", "successful", p.success_error,
                       [], (), 0, started, np.zeros(1), str(p.solver), count_losses, (),
                       p.schedule, ())
    if not p.auto:
        p.run.prefetch(p.n_drops, p.k_cols)  # compiles while the starts are made
        zs = _starts(p)
    out = descend([p], [zs], first, solve_each([p]))[0]
    return finish(p, out, started, count_losses)


def finish(p, out: dict, started: float, count_losses=()) -> DropFit:
    """The `DropFit` of one problem's `descend` outcome."""
    theta = host_constrain(out["z"], p.bounds, p.steps)
    return _result(theta, p.target, np.asarray(out["image"], np.float64),
                   p.brightness_independent, STATUS[out["status"]], None, p.success_error,
                   out["history"], out["stage_ends"], out["steps"], started,
                   out["start_losses"], str(p.solver), count_losses, out["stage_seconds"],
                   p.schedule, out["flats"])


@dataclasses.dataclass
class _Setup:
    """One target's checked fit (`fit_drops`' options after checking, its stage data)."""

    target: np.ndarray
    n_drops: object
    auto: bool
    steps: int
    n: int
    schedule: tuple
    water: jc.WaterParams
    optics: Optics
    bounds: Bounds
    init: object
    solver: object
    starts: int
    fit_time: bool
    brightness_independent: bool
    success_error: float
    max_drops: int
    auto_factor: float
    callback: object
    verbose: bool
    progress: bool
    rng: np.random.Generator
    k_cols: int
    dtype: object
    run: Stages
    reseed: bool = True


def _setup(target, n_drops, *, steps, size, resolution, water, optics, init, solver, starts,
           fit_time, brightness_independent, schedule, bounds, max_steps, rtol, atol, seed,
           callback, verbose, dtype, success_error, saturation, progress, max_drops,
           auto_factor, reseed=True) -> _Setup:
    """Check every argument of `fit_drops` (before any work) and build the stage data."""
    auto = isinstance(n_drops, str)
    if auto:
        if n_drops != "auto":
            raise ValueError(f"n_drops must be an integer >= 0 or 'auto', got {n_drops!r}")
    else:
        n_drops = check_int("n_drops", n_drops, minimum=0)
    steps = check_int("steps", steps, minimum=0)
    starts = check_int("starts", starts, minimum=1)
    max_steps = check_int("max_steps", max_steps, minimum=1)
    max_drops = check_int("max_drops", max_drops, minimum=1)
    seed = check_int("seed", seed, minimum=0)
    rtol = float(check_scalar("rtol", rtol, gt=0))
    atol = float(check_scalar("atol", atol, gt=0))
    success_error = float(check_scalar("success_error", success_error, gt=0))
    auto_factor = float(check_scalar("auto_factor", auto_factor, gt=0, lt=1))
    fit_time = check_bool("fit_time", fit_time)
    brightness_independent = check_bool("brightness_independent", brightness_independent)
    verbose = check_bool("verbose", verbose)
    progress = check_bool("progress", progress)
    reseed = check_bool("reseed", reseed)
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
    schedule = (default_schedule(r, n, steps) if schedule is None
                else check_schedule(schedule, r, n))
    make_solver(solver, rtol, atol)  # checks the name or type
    if isinstance(init, str) and init not in INITS:
        raise ValueError(f"init must be one of {INITS}, a Drops or an (M, 4|5) array, got {init!r}")
    if auto and not (isinstance(init, str) and init in ("auto", "rings")):
        raise ValueError("n_drops='auto' takes its candidates from the rings: init must be 'auto'")
    if isinstance(saturation, str):
        if saturation != "auto":
            raise ValueError(f"saturation must be 'auto', None or a level > 1, got {saturation!r}")
        level = saturation_level(target)
    elif saturation is None:
        level = float("inf")
    else:
        level = float(check_scalar("saturation", saturation, gt=1))
    dtype = dtype or jnp.result_type(float)
    run = Stages(target, schedule, n, steps, water, optics, bounds, level, solver, rtol, atol,
                  brightness_independent, max_steps, dtype)
    return _Setup(target, n_drops, auto, steps, n, schedule, water, optics, bounds, init, solver,
                  starts, fit_time, brightness_independent, success_error, max_drops,
                  auto_factor, callback, verbose, progress, np.random.default_rng(seed),
                  5 if fit_time else 4, dtype, run, reseed)


def _starts(p: _Setup) -> list:
    """The starts of a fixed drop count, unconstrained: a list of `(M, K)` arrays."""
    thetas = _init_thetas(p.init, p.target, p.n_drops, p.starts, p.n, p.steps, p.water,
                          p.optics, p.bounds, p.fit_time, p.rng, p.dtype, p.schedule[0])
    return list(host_unconstrain(thetas, p.bounds, p.steps))


def _auto_count(p: _Setup):
    """`n_drops="auto"`: candidates (the space-time matched filter's picks, or the rings'
    with `init="rings"`), best first, kept while each earns its place in the coarse stage.
    Sets `p.n_drops`; **returns** `([z], count_losses)`."""
    run, steps, stage = p.run, p.steps, p.schedule[0]
    if p.init == "rings":
        found = ring_candidates(p.target, steps, p.n, p.water, p.optics, stage,
                                p.max_drops + CANDIDATE_POOL, p.fit_time)
        found = (found[0][:p.max_drops], found[1][:p.max_drops])
        m_pad = max(1, found[0].shape[0])
        base = _ring_starts(p.target, m_pad, 1, p.n, steps, p.water, p.optics, stage, p.bounds,
                            p.fit_time, p.rng, found)[0]
    else:
        found = filter_candidates(p.target, steps, p.n, p.water, p.optics, stage, p.max_drops,
                                  p.fit_time)
        m_pad = max(1, found.shape[0])
        base = _filter_starts(p.target, m_pad, 1, p.n, steps, p.water, p.optics, stage, p.bounds,
                              p.fit_time, p.rng, found)[0]
    z_all = host_unconstrain(base, p.bounds, steps)
    losses, z_cur, active, misses, last_miss = [run.flat_loss(0)], z_all.copy(), [], 0, None
    for j in range(m_pad):
        trial = active + [j]
        mask = np.zeros(m_pad)
        mask[trial] = 1.0
        out = run(0, z_cur, mask)
        if p.verbose:
            print(f"  auto: candidate {j} with {len(active)} drops: coarse loss {out['loss']:.3e}")
        if out["loss"] <= losses[-1] - p.auto_factor * losses[0]:
            active, misses, last_miss = trial, 0, None
            z_cur[trial] = out["z"][trial]
            losses.append(out["loss"])
        else:  # a spurious candidate (an echo, an inner ring): try the next ones
            misses, last_miss = misses + 1, out["loss"]
            if misses >= AUTO_PATIENCE:
                break
    if last_miss is not None:
        losses.append(last_miss)
    p.n_drops = len(active)
    return [z_cur[active]], tuple(float(v) for v in losses)


def _caustic_error(image, target) -> float:
    """`jaxcaustics.metrics.caustic_error` of the mean-1 `image`, NaN for a flat target."""
    if not np.any(np.asarray(target) != 1.0):
        return float("nan")
    image = np.asarray(image, np.float64)
    image = image / image.mean() if image.mean() > 0 else image
    return float(caustic_error(jnp.asarray(image), jnp.asarray(target)))


def _result(theta, target, image, bi, solver_result, result, success_error, history,
            stage_ends, iterations, started, start_losses, solver, count_losses, stage_seconds,
            schedule, flats):
    final = float(image_loss(jnp.asarray(image), jnp.asarray(target), brightness_independent=bi))
    ssim, psnr = ssim_psnr(image, target)
    error = _caustic_error(image, target)
    if result is None:
        result = solver_result
        if solver_result == "successful" and not (np.isnan(error) or error < success_error):
            result = "not_matched"
    if theta.shape[0]:
        step = np.round(theta[:, 4]).astype(np.int32) if theta.shape[1] == 5 else None
        drops = jc.Drops(theta[:, :2], theta[:, 2], theta[:, 3], step)
    else:
        drops = None
    return DropFit(
        drops=drops, theta=theta, loss=final, result=result, history=np.asarray(history),
        stage_ends=stage_ends, ssim=ssim, psnr=psnr, caustic_error=error,
        iterations=iterations, wall_time=time.perf_counter() - started, image=image,
        target=target, start_losses=np.asarray(start_losses), solver=solver,
        solver_result=solver_result, success_error=success_error,
        count_losses=count_losses, stage_seconds=stage_seconds, schedule=tuple(schedule),
        stage_flat_losses=tuple(float(v) for v in flats),
    )
