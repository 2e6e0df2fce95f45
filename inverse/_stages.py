"""The stages of a drop fit: the coarse-to-fine schedule and one compiled solve per stage.

A stage is `(R_k, σ_k, f_k)`: the caustic map at `R_k` pixels blurred by `σ_k` pixels, the
water coarsened by `f_k` in space *and* time (an `(N/f, N/f)` grid run for `steps/f` updates,
the same physical run: `k = (c·dt/dx)²` is unchanged when `dx` and `dt` both grow by `f`; the
attenuation per update becomes `λ^f` and fall times `τ/f`). Every stage of one shape shares
one compiled program: the targets, blur, water, optics, bounds and saturation level are
array arguments, and the starts of a stage run one after the other through it.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

import jaxcaustics as jc
from jaxcaustics._checks import check_grid_size, check_int, check_scalar

from ._solve import blur, solve
from .losses import residual as image_residual, saturate
from .model import render_drops
from .params import constrain


class StageConfig(eqx.Module):
    """The static part of a stage (its shapes): water grid, updates, map size, solver steps."""

    n: int = eqx.field(static=True)
    steps: int = eqx.field(static=True)
    full_steps: int = eqx.field(static=True)
    resolution: int = eqx.field(static=True)
    brightness_independent: bool = eqx.field(static=True)
    max_steps: int = eqx.field(static=True)
    stall: int = eqx.field(static=True, default=0)
    stall_rtol: float = eqx.field(static=True, default=1e-3)


def stage_theta(z, mask, bounds, config: StageConfig):
    """Physical `θ` of a stage: fall times scaled to the stage's updates, masked strengths."""
    theta = constrain(z, bounds, config.full_steps)
    if theta.shape[1] == 5 and config.steps != config.full_steps:
        theta = theta.at[:, 4].multiply(config.steps / config.full_steps)
    return theta.at[:, 3].multiply(mask)


def stage_image(z, mask, blur_m, water, optics, bounds, level, config: StageConfig):
    """The stage's model caustic `(R_k, R_k)`: rendered, saturated like the target, blurred."""
    theta = stage_theta(z, mask, bounds, config)
    img = render_drops(theta, config.n, config.steps, water, optics, config.resolution)
    return blur(saturate(img, level), blur_m)


@eqx.filter_jit
def fit_stage(z0, mask, target, blur_m, water, optics, bounds, level, floor, solver,
              config: StageConfig):
    """One start's solve of one stage: `z0` `(M, K)` → `(z, status, steps, history, loss, image)`.

    `mask` `(M,)` multiplies the strengths (0 pins a drop out: `--drops auto` shares one
    program across drop counts); `level` is the target's saturation level (`inf`: none);
    the solve ends, converged, once the loss is at most `floor`."""

    def residual(z, args):
        target, blur_m, water, optics, bounds, level, mask = args
        img = stage_image(z, mask, blur_m, water, optics, bounds, level, config)
        return image_residual(img, target, brightness_independent=config.brightness_independent)

    args = (target, blur_m, water, optics, bounds, level, mask)
    f_struct = jax.ShapeDtypeStruct((config.resolution**2,), z0.dtype)
    z, status, k, hist = solve(solver, residual, z0, args, config.max_steps, config.stall,
                               config.stall_rtol, floor, f_struct)
    img = stage_image(z, mask, blur_m, water, optics, bounds, level, config)
    r = image_residual(img, target, brightness_independent=config.brightness_independent)
    return z, status, k, hist, jnp.sum(r * r), img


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
