"""The stages of a drop fit: the coarse-to-fine schedule and one compiled solve per stage.

A stage is `(R_k, σ_k, f_k)`: the caustic map at `R_k` pixels blurred by `σ_k` pixels, the
water coarsened by `f_k` in space *and* time (an `(N/f, N/f)` grid run for `steps/f` updates,
the same physical run: `k = (c·dt/dx)²` is unchanged when `dx` and `dt` both grow by `f`; the
attenuation per update becomes `λ^f` and fall times `τ/f`). Every stage of one shape shares
one compiled program: the targets, blur, water, optics, bounds and saturation level are
array arguments, and the starts of a stage run one after the other through it.
"""

from __future__ import annotations

import importlib
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxcaustics as jc
from jaxcaustics._checks import check_grid_size, check_int, check_scalar
from jaxcaustics._kernels import forward_only
from jaxcaustics.caustics import model_refine

from ._solve import blur, blur_matrix, host_blur_matrix, make_solver, solve
from .losses import normalise, residual as image_residual, saturate
from ._programs import program
from .model import render_drops
from .params import constrain, host_constrain
from .redetect import redetect
from .reseed import reseed
from .targets import resample


class StageConfig(eqx.Module):
    """The static part of a stage (its shapes): water grid, updates, map size, solver steps,
    and the caustics' cubic refinement (`model_refine` of the fit's full water grid, at every
    stage of it)."""

    n: int = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    full_steps: int = eqx.field(static=True)
    resolution: int = eqx.field(static=True)
    brightness_independent: bool = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    stall: int = eqx.field(static=True, default=0)
    stall_rtol: float = eqx.field(static=True, default=1e-3)
    refine: int = eqx.field(static=True, default=1)


def stage_theta(z, mask, bounds, config: StageConfig):
    """Physical `θ` of a stage: fall times scaled to the stage's updates, masked strengths."""
    theta = constrain(z, bounds, config.full_steps)
    if theta.shape[1] == 5 and config.steps != config.full_steps:
        theta = theta.at[:, 4].multiply(config.steps / config.full_steps)
    return theta.at[:, 3].multiply(mask)


def stage_image(z, mask, blur_m, water, optics, bounds, level, config: StageConfig):
    """The stage's model caustic `(R_k, R_k)`: rendered, saturated like the target, blurred."""
    theta = stage_theta(z, mask, bounds, config)
    img = render_drops(theta, config.n, config.steps, water, optics, config.resolution,
                       config.refine)
    return blur(saturate(img, level), blur_m)


def stage_solve(z0, mask, target, blur_m, water, optics, bounds, level, floor, solver,
                config: StageConfig):
    """One start's solve of one stage: `z0` `(M, K)` → `(z, status, steps, history, loss, image)`.

    `mask` `(M,)` multiplies the strengths (0 pins a drop out: `--drops auto` shares one
    program across drop counts); `level` is the target's saturation level (`inf`: none);
    the solve ends, converged, once the loss is at most `floor`. It runs in Jacobi-scaled
    coordinates (`inverse._solve.jacobi_scale`). The returned image is the solution's, read
    back from the solver's accepted residual (no forward pass after the solve): normalised to
    mean 1 with the brightness-independent loss, as the target is."""

    def residual(z, args):
        return _dense_jacobian_residual(z, args, config=config)

    args = (target, blur_m, water, optics, bounds, level, mask)
    f_struct = jax.ShapeDtypeStruct((config.resolution**2,), z0.dtype)
    z, status, k, hist, r = solve(solver, residual, z0, args, config.max_steps, config.stall,
                                  config.stall_rtol, floor, f_struct, scale=True,
                                  return_residual=True)
    # `image_residual` is `(image − target) / R` of the normalised pair: invert it
    rk = config.resolution
    base = normalise(target) if config.brightness_independent else target
    img = r.reshape(rk, rk) * jnp.sqrt(jnp.asarray(rk * rk, r.dtype)) + base
    return z, status, k, hist, jnp.sum(r * r), img


def _stage_residual(z, args, config: StageConfig):
    """The stage's residual `(R_k²,)` at the unconstrained drops `z` `(M, K)`."""
    target, blur_m, water, optics, bounds, level, mask = args
    img = stage_image(z, mask, blur_m, water, optics, bounds, level, config)
    return image_residual(img, target, brightness_independent=config.brightness_independent)


@eqx.filter_custom_jvp
def _dense_jacobian_residual(z, args, *, config: StageConfig):
    """`_stage_residual`, whose JVP forms the whole Jacobian `(R_k², M·K)` at once by forward
    mode (`jax.jacfwd`: one pass carrying all `M·K` tangents beside the primal) and applies
    it: the solver's linearisation then keeps the matrix, and materialising its operator
    (each Levenberg–Marquardt step's QR) is a matrix product instead of `M·K` replays of the
    linearised model. Same steps and losses; the round trip's stage programs compile in
    5.6 instead of 7.2–7.6 s (XLA, CPU seconds) and trace in 2.0 instead of 2.4 s. Reverse
    mode (BFGS) transposes the product; tangents of `args` take JAX's own JVP."""
    return _stage_residual(z, args, config)


@_dense_jacobian_residual.def_jvp
def _dense_jacobian_residual_jvp(primals, tangents, *, config: StageConfig):
    z, args = primals
    tz, t_args = tangents
    if any(t is not None for t in jax.tree_util.tree_leaves(t_args, is_leaf=lambda t: t is None)):
        # tangents of the data too (the target, the optics...; not the fits' own path):
        # JAX's JVP of the plain residual, `None` tangents being zeros
        return eqx.filter_jvp(lambda z, a: _stage_residual(z, a, config), (z, args), (tz, t_args))

    def both(z):
        r = _stage_residual(z, args, config)
        return r, r

    with forward_only():  # the Jacobian's tangents are never transposed
        jac, r = jax.jacfwd(both, has_aux=True)(z)
    if tz is None:
        return r, None
    return r, jac.reshape(r.shape[0], -1) @ tz.reshape(-1)


fit_stage = program("stage_solve", stage_solve)
"""`stage_solve` compiled (one program per stage shape; kept across runs as a `jax.export`
artefact where JAX's persistent cache is on, `inverse._programs`)."""


def stage_water(water: jc.WaterParams, factor: int) -> jc.WaterParams:
    """`water` for a grid and time step both `factor` times coarser (same coupling, `λ^f`)."""
    if factor == 1:
        return water
    return jc.WaterParams(water.coupling, water.attenuation**factor, water.boundary)


def default_schedule(resolution: int, size: int | None = None, steps: int | None = None) -> tuple:
    """Coarse-to-fine stages `((R_k, σ_k, f_k), …)` for an `R` map of `size`² water.

    All starts at half the map resolution blurred by 1 px on water half as fine in space and
    time (`f = 2`: an eighth of the work), then the best at full resolution, unblurred. The
    coarse stage is at the map resolution only below 128² water (64² coarse water is the least
    that resolves the drops), and skipped below 32² maps."""
    size = resolution if size is None else size
    stages = []
    if resolution % 2 == 0 and resolution // 2 >= 16:
        f = 2 if size % 2 == 0 and size >= 128 and (steps is None or steps >= 8) else 1
        stages.append((resolution // 2, 1.0, f))
    return tuple(stages) + ((resolution, 0.0, 1),)


def check_schedule(schedule, resolution: int, size: int) -> tuple:
    """A non-empty sequence of `(R_k, σ_k)` or `(R_k, σ_k, f_k)` stages: `R_k >= 4` integers,
    `σ_k >= 0` finite pixels, `f_k >= 1` dividing the water grid `size`, the last stage at the
    target `resolution` with `f = 1`. **Returns:** 3-tuples."""
    if isinstance(schedule, (str, bytes)) or not hasattr(schedule, "__len__"):
        raise TypeError(f"schedule must be a sequence of (resolution, sigma[, factor]) stages, "
                        f"got {schedule!r}")
    stages = tuple(schedule)
    if not stages:
        raise ValueError("schedule must have at least one (resolution, sigma) stage, got an empty one")
    out = []
    for k, stage in enumerate(stages):
        if isinstance(stage, (str, bytes)) or not hasattr(stage, "__len__") or len(stage) not in (2, 3):
            raise ValueError(f"schedule[{k}] must be a (resolution, sigma[, factor]) tuple, got {stage!r}")
        rk = check_grid_size(f"schedule[{k}] resolution", stage[0], minimum=4)
        sk = float(check_scalar(f"schedule[{k}] sigma", stage[1], ge=0))
        fk = check_int(f"schedule[{k}] factor", stage[2], minimum=1) if len(stage) == 3 else 1
        if size % fk:
            raise ValueError(f"schedule[{k}] factor {fk} must divide the water grid size {size}")
        out.append((rk, sk, fk))
    if out[-1][0] != resolution or out[-1][2] != 1:
        raise ValueError(f"the last schedule stage must be the target resolution {resolution} "
                         f"with factor 1, got {stages[-1]}")
    return tuple(out)


STALL_STEPS, STALL_RTOL = 3, 0.01
"""A stage also ends, as converged, when its loss fell by less than 1 % over the last 3
solver steps (`inverse._solve.solve`): the slow creep at the noise floor of a quantised
target, where float32 steps never meet the solver's own tolerances."""

CONVERGED_ERROR = 0.02
"""A stage also ends, as converged, once its loss is at most `CONVERGED_ERROR²` times flat
water's (a caustic error of 2 % at the stage's resolution): an absolute tolerance."""

REDETECT_ROUNDS, REDETECT_CONTINUE = 3, 0.8
"""A last stage still not matched re-detects (`inverse.redetect`, then a re-seed) up to
`REDETECT_ROUNDS` times, a round after the first only when the round before brought the loss
to at most `REDETECT_CONTINUE` of where it started: each round replaces one drop, and an
eight-drop pool at 128² (hard pool case 8) had two left to find (the first round took its
loss from 2.6e-2 to 4.9e-3, the second to 3.1e-5). A round that gains less (at the photon
noise of a traced target) ends them."""

COARSE_ACCEPT = 0.25
"""Starts are tried in order; once one reaches a coarse loss below this fraction of flat
water's, the remaining starts of that stage are skipped (the coarse water's own dispersion
leaves about 0.2 at the true drops of the default pool)."""


PREFETCH_THREADS = 2
"""Background threads of `Stages.prefetch` (the machine this was tuned on has 2 cores: the
round trip's two stage programs then compile at once, 8 and 9 s of one core each)."""


class Stages:
    """Per-stage data (targets, blur, coarse water, configuration) built once; `run(k, z,
    mask)` solves stage `k` from one start through its compiled program."""

    def __init__(self, target, schedule, n, steps, water, optics, bounds, level, solver, rtol,
                 atol, bi, max_steps, dtype):
        self.stages = []
        for k, (rk, sigma, fk) in enumerate(schedule):
            last = k == len(schedule) - 1
            tol = 1.0 if last else 10.0
            t = stage_target(target, rk, sigma)
            self.stages.append(dict(
                target=jnp.asarray(t, dtype), target_np=t,
                blur=blur_matrix(rk, sigma, dtype),
                water=stage_water(water, fk),
                solver=make_solver(solver, rtol * tol, atol * tol),
                floor=jnp.asarray(CONVERGED_ERROR**2 * float(np.mean((t / t.mean() - 1) ** 2)),
                                  dtype),
                config=StageConfig(n // fk, max(1, round(steps / fk)) if steps else 0, steps, rk,
                                   bool(bi), max_steps, STALL_STEPS, STALL_RTOL, model_refine(n)),
            ))
        self.optics, self.bounds = optics, bounds
        self.level = jnp.asarray(level, dtype)
        self.dtype = dtype
        self._ready = {}  # (program, stage) → future of its background compile (`prefetch`)

    def _args(self, k, z, mask):
        s = self.stages[k]
        return (jnp.asarray(z, self.dtype), jnp.asarray(mask, self.dtype), s["target"],
                s["blur"], s["water"], self.optics, self.bounds, self.level, s["floor"],
                s["solver"], s["config"])

    def _candidate_args(self, k, zs, mask):
        s = self.stages[k]
        return (jnp.asarray(zs, self.dtype), jnp.asarray(mask, self.dtype), s["target"],
                s["blur"], s["water"], self.optics, self.bounds, self.level, s["config"])

    def prefetch(self, m: int, columns: int, reseed: bool = False) -> None:
        """Trace, lower and compile (or load from the persistent cache) the programs a fit of
        `m` drops (`columns` 4 or 5) will call, in `PREFETCH_THREADS` background threads, in
        the order it calls them (XLA compiles one program on one core: the stages' compiles
        run side by side): each stage's solve, then (with `reseed`) the coarse stages' re-seed
        (`inverse.reseed`; off by default: a coarse stage re-seeds only when its fit is poor,
        `wants_reseed`, and compiling it for nothing takes a core from the fit). The
        fit's own work (starts, earlier stages' solves) runs meanwhile: XLA releases Python
        while it computes, so tracing a later stage overlaps it. A call waits for its own
        program; a failed background compile is simply done again (and raises) there."""
        from concurrent.futures import ThreadPoolExecutor

        from .reseed import candidate_count, candidate_losses

        if m == 0:
            return
        pool = ThreadPoolExecutor(PREFETCH_THREADS, thread_name_prefix="inverse-prefetch")
        z, mask = np.zeros((m, columns)), np.ones(m)
        zs = np.zeros((candidate_count(m, columns), m, columns))
        last = len(self.stages) - 1
        for k in range(len(self.stages)):
            self._ready[("solve", k)] = pool.submit(
                lambda k=k: fit_stage.prepare(*self._args(k, z, mask)))
        for k in range(len(self.stages)):
            if reseed and k < last:
                self._ready[("reseed", k)] = pool.submit(
                    lambda k=k: candidate_losses.prepare(*self._candidate_args(k, zs, mask)))
        # the result's SSIM (scikit-image's structural_similarity and scipy.ndimage, ~0.3 s)
        # while the stages run; `skimage.metrics` loads its submodules lazily, on attribute
        pool.submit(lambda: importlib.import_module("skimage.metrics").structural_similarity)
        pool.shutdown(wait=False)

    def _wait(self, key) -> None:
        future = self._ready.pop(key, None)
        if future is not None:
            future.exception()  # waits; a failed compile is done again (and raises) by the caller

    def losses(self, k, zs, mask) -> np.ndarray:
        """`(C,)` stage-`k` losses of the `(C, M, K)` unconstrained candidates `zs`."""
        from .reseed import candidate_losses

        self._wait(("reseed", k))
        return np.asarray(candidate_losses(*self._candidate_args(k, zs, mask)), np.float64)

    def flat_loss(self, k) -> float:
        t = self.stages[k]["target_np"]
        return float(np.mean((t / t.mean() - 1) ** 2))

    def __call__(self, k, z, mask) -> dict:
        self._wait(("solve", k))
        z, st, ks, hist, loss, img = jax.block_until_ready(fit_stage(*self._args(k, z, mask)))
        return {"z": np.asarray(z), "status": int(st), "steps": int(ks),
                "history": np.asarray(hist), "loss": float(loss), "image": np.asarray(img)}


def stage_target(target: np.ndarray, resolution: int, sigma: float) -> np.ndarray:
    t = resample(target, resolution)
    b = host_blur_matrix(resolution, sigma).astype(np.float32).astype(np.float64)
    return b @ t @ b.T


def wants_reseed(p, k: int, loss: float) -> bool:
    """Whether problem `p`'s stage `k`, at `loss`, re-seeds its best solution
    (`inverse.reseed`): a coarse stage only when its fit is poor, its loss at least
    `COARSE_ACCEPT` times flat water's (no start was good enough to skip the others: on the
    default pool the true drops leave 0.13); the last stage when its loss is above
    `p.success_error²` times flat water's (a fit that would not be "successful")."""
    if not p.reseed:
        return False
    if k < len(p.schedule) - 1:
        return bool(loss >= COARSE_ACCEPT * p.run.flat_loss(k))
    return bool(loss > p.success_error**2 * p.run.flat_loss(k))


def _best(outs) -> int:
    """Index of the lowest finite loss among `Stages` outcome dicts."""
    return int(np.argmin([o["loss"] if np.isfinite(o["loss"]) else np.inf for o in outs]))


def solve_each(problems):
    """`descend`'s solve, one start at a time through each problem's compiled stage."""

    def solve(k, items):
        return [problems[b].run(k, z, np.ones(problems[b].n_drops)) for b, z in items]

    return solve


def descend(problems, zs, first, solve) -> list:
    """The coarse-to-fine stages of a batch of fits with the same options and schedule.

    `zs[b]` are problem `b`'s starts (unconstrained `(M, K)` arrays); `solve(k, items)` solves
    stage `k` from each `(b, z)` of `items` and returns their outcome dicts (`Stages`), in
    order. Every stage tries the starts in order, a problem's remaining starts skipped once
    one reaches `COARSE_ACCEPT` of flat water's loss; the best of a stage is re-seeded where
    `wants_reseed` says (`inverse.reseed`; its outcome joins the stage's as one more start),
    and the last stage's, if still not matched, gets a drop re-detected in its residual
    (`inverse.redetect`, kept only where it lowers the loss, then re-seeded again; up to
    `REDETECT_ROUNDS` rounds while each lowers the loss by a fifth);
    the last stage refines the best.

    `problems` are `inverse.drops` set-ups (`schedule`, `run` (`Stages`), `bounds`, `steps`,
    `callback`, `verbose`, `progress`).

    **Returns:** per problem a dict: the last stage's `z`, `image`, `status`; `history`,
    `stage_ends`, `steps` (solver steps of the chosen start), `start_losses`,
    `stage_seconds`, `flats` (flat water's loss per stage).
    """
    from tqdm.auto import tqdm

    p0, count = problems[0], len(problems)
    schedule = p0.schedule
    zs = [list(z) for z in zs]
    ticks = sum(len(zs[0]) if k < len(schedule) - 1 else 1 for k in range(first, len(schedule)))
    bar = tqdm(total=count * ticks, desc="fit drops", unit="solve", disable=not p0.progress,
               leave=False)
    histories = [[] for _ in problems]
    stage_ends = [[] for _ in problems]
    flats = [[] for _ in problems]
    total_steps = [0] * count
    start_losses = [np.zeros(len(z)) for z in zs]
    stage_seconds = []
    try:
        for k in range(first, len(schedule)):
            rk, sigma, fk = schedule[k]
            last = k == len(schedule) - 1
            t_stage = time.perf_counter()
            for b in range(count):
                if last and len(zs[b]) > 1:
                    zs[b] = [zs[b][int(np.argmin(start_losses[b]))]]
            outs = [[] for _ in problems]
            done = [False] * count
            for j in range(max(len(z) for z in zs)):
                todo = [b for b in range(count) if not done[b] and j < len(zs[b])]
                if not todo:
                    break
                for b, o in zip(todo, solve(k, [(b, zs[b][j]) for b in todo])):
                    outs[b].append(o)
                    bar.update(1)
                    if not last and o["loss"] < COARSE_ACCEPT * problems[b].run.flat_loss(k):
                        done[b] = True
                        bar.update(len(zs[b]) - j - 1)
                bar.set_postfix(stage=k, loss=f"{min(o['loss'] for o in outs[todo[0]]):.3e}")
            for b in range(count):
                o = outs[b][_best(outs[b])]
                if wants_reseed(problems[b], k, o["loss"]):
                    one = (lambda z, b=b: solve(k, [(b, z)])[0])
                    better = reseed(problems[b], k, o["z"], o["loss"], one, problems[b].verbose)
                    if better is not None:
                        outs[b].append(better)
                        o = better
                    for _ in range(REDETECT_ROUNDS if last else 0):
                        start = o["loss"]
                        if not wants_reseed(problems[b], k, start):
                            break
                        found = redetect(problems[b], k, o, one, problems[b].verbose)
                        if found is None:
                            break
                        outs[b].append(found)  # the new drop may start with the wrong sign
                        o = found
                        again = reseed(problems[b], k, found["z"], found["loss"], one,
                                       problems[b].verbose)
                        if again is not None:
                            outs[b].append(again)
                            o = again
                        if o["loss"] > REDETECT_CONTINUE * start:
                            break
            stage_seconds.append(time.perf_counter() - t_stage)
            for b, p in enumerate(problems):
                losses = np.asarray([o["loss"] for o in outs[b]])
                finite = np.where(np.isfinite(losses), losses, np.inf)
                if not last:
                    start_losses[b] = finite
                best = int(np.argmin(finite))
                zs[b] = [o["z"] for o in outs[b]]
                h = outs[b][best]["history"]
                histories[b].append(h[np.isfinite(h)])
                stage_ends[b].append(sum(len(x) for x in histories[b]) - 1)
                flats[b].append(p.run.flat_loss(k))
                total_steps[b] += outs[b][best]["steps"]
                info = {"stage": k, "resolution": rk, "sigma": sigma, "factor": fk,
                        "losses": losses.tolist(), "loss": float(finite[best]),
                        "steps": [o["steps"] for o in outs[b]], "seconds": stage_seconds[-1],
                        "image": outs[b][best]["image"],
                        "theta": host_constrain(zs[b][best], p.bounds, p.steps)}
                if p.callback is not None:
                    p.callback(info)
                if p.verbose:
                    who = f"target {b}, " if count > 1 else ""
                    bar.write(f"  {who}stage {k}: {rk}² map σ={sigma:g} px, water /{fk}: best "
                              f"loss {finite[best]:.3e}, {outs[b][best]['steps']} steps "
                              f"({stage_seconds[-1]:.1f} s, {len(losses)} starts)")
    finally:
        bar.close()
    out = []
    for b in range(count):
        o = outs[b][_best(outs[b])]  # the last stage refines one start (or its re-seed)
        out.append({"z": o["z"], "image": o["image"], "status": o["status"],
                    "history": np.concatenate(histories[b]), "stage_ends": tuple(stage_ends[b]),
                    "steps": total_steps[b], "start_losses": start_losses[b],
                    "stage_seconds": tuple(stage_seconds), "flats": tuple(flats[b])})
    return out
