"""`fit_heightfield`: optimise the water heights themselves to throw a target caustic.

The Mitsuba 3 caustic-design tutorial's problem on our water: heights `h = b · tanh(u)`
(bounded by `b`, world units) on a coarse-to-fine schedule of grids (each stage's result is
upsampled bilinearly to start the next), Adam on `u` in one `lax.scan` per stage, loss the
brightness-independent `mean((img/mean(img) − ref/mean(ref))²)` plus `smoothness ·
mean(|∇h|²)` (slopes, dimensionless).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxcaustics._checks import (
    check_bool,
    check_callable,
    check_grid_size,
    check_int,
    check_scalar,
)

from .losses import loss as image_loss, ssim_psnr
from .model import caustics
from .config import Optics
from .targets import load_target, prepare_target, resample


@dataclasses.dataclass(frozen=True)
class HeightfieldFit:
    """The result of `fit_heightfield`.

    - `height`: `(N, N)` fitted water heights, world units (`|h| < height_bound`).
    - `image`, `target`: `(R, R)` fitted caustic and the prepared target (mean 1).
    - `loss`: final image loss (without the smoothness term); `history`: total loss per
      iteration, all stages; `stage_ends`: index of each stage's last entry.
    - `ssim`, `psnr`: fit vs target; `iterations`; `wall_time` (s); `seconds_per_iteration`
      per stage (compile excluded: each stage is timed on a second, warm call when
      `time_stages`, else it includes the compile).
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


class _Config(eqx.Module):
    resolution: int = eqx.field(static=True)
    iterations: int = eqx.field(static=True)


def _slopes2(h):
    n = h.shape[0]
    dx = 2.0 / n
    return (jnp.mean(jnp.diff(h, axis=0) ** 2) + jnp.mean(jnp.diff(h, axis=1) ** 2)) / dx**2


@eqx.filter_jit
def _adam_stage(u, target, optics, hyper, config: _Config):
    """`iterations` Adam steps on `u` `(N, N)`: `(u, losses (iterations,))`.

    `hyper = (learning_rate, smoothness, height_bound)` are arrays (no recompiles when they
    change).
    """
    lr, smooth, bound = hyper
    b1, b2, eps = 0.9, 0.999, 1e-8

    def total(u):
        h = bound * jnp.tanh(u)
        img = caustics(h, optics, config.resolution)
        return image_loss(img, target) + smooth * _slopes2(h)

    grad = jax.value_and_grad(total)

    def step(carry, t):
        u, m, v = carry
        f, g = grad(u)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        mh = m / (1 - b1 ** (t + 1))
        vh = v / (1 - b2 ** (t + 1))
        u = u - lr * mh / (jnp.sqrt(vh) + eps)
        return (u, m, v), f

    z = jnp.zeros_like(u)
    (u, _, _), losses = jax.lax.scan(step, (u, z, z), jnp.arange(config.iterations, dtype=u.dtype))
    return u, losses


def default_sizes(resolution: int) -> tuple:
    """Grid sizes of the coarse-to-fine schedule: `R/4, R/2, R` (those ≥ 16)."""
    return tuple(s for s in (resolution // 4, resolution // 2) if s >= 16) + (resolution,)


def fit_heightfield(
    target,
    *,
    resolution: int | None = None,
    sizes=None,
    iterations=200,
    optics: Optics | None = None,
    height_bound: float = 0.3,
    smoothness: float = 1e-4,
    learning_rate=None,
    init=None,
    seed: int = 0,
    callback: Callable[[dict], None] | None = None,
    verbose: bool = False,
    time_stages: bool = False,
    dtype=None,
) -> HeightfieldFit:
    """Fit water heights whose floor caustics reproduce `target` (for example a logo).

    **Arguments:**

    - `target`: image array `(H, H)`/`(H, H, C)` (non-negative) or a path; resampled to
      `resolution` (default `H`) and normalised to mean 1.
    - `sizes`: the water grids of the coarse-to-fine stages, ending at `resolution` (default
      `default_sizes`); each stage maps at its own grid size.
    - `iterations`: Adam steps per stage (an int, or one per stage; default 0.05 on the coarsest grid, down geometrically to 0.005).
    - `optics`: `inverse.Optics` (default `None`: `Optics()`); `height_bound`: `|h| < b`,
      world units, finite and > 0 (an array leaf of the compiled stage: no recompiles).
    - `smoothness`: weight of `mean(|∇h|²)`; `learning_rate`: Adam's step on `u` (a float, or
      one per stage; default 0.05 on the coarsest grid, down geometrically to 0.005).
    - `init`: optional `(n, n)` starting heights (world units, `|h| < b`); default flat water
      plus `1e-4`-high noise (`seed`): the box-footprint caustics have zero gradient at
      exactly flat water.
    - `callback(dict)` / `verbose`: progress after each stage.
    - `time_stages`: run each stage twice and time the warm run (for benchmarks).

    **Returns:** a `HeightfieldFit`.
    """
    started = time.perf_counter()
    check_callable("callback", callback)
    verbose = check_bool("verbose", verbose)
    time_stages = check_bool("time_stages", time_stages)
    seed = check_int("seed", seed, minimum=0)
    height_bound = float(check_scalar("height_bound", height_bound, gt=0))
    smoothness = float(check_scalar("smoothness", smoothness, ge=0))
    optics = Optics() if optics is None else optics
    if isinstance(target, (str, bytes)) or hasattr(target, "__fspath__"):
        target = load_target(target, resolution)
    else:
        target = prepare_target(target, resolution)
    r = target.shape[0]
    if sizes is None:
        sizes = default_sizes(r)
    else:
        if isinstance(sizes, (str, bytes)) or not hasattr(sizes, "__len__"):
            raise TypeError(f"sizes must be a sequence of grid sizes, got {sizes!r}")
        sizes = tuple(check_grid_size(f"sizes[{k}]", s, minimum=4) for k, s in enumerate(sizes))
    if not sizes or sizes[-1] != r:
        raise ValueError(f"sizes must be grid sizes >= 4 ending at the resolution {r}, got {sizes}")
    its = (iterations,) * len(sizes) if np.ndim(iterations) == 0 else tuple(iterations)
    if len(its) != len(sizes):
        raise ValueError(f"iterations must be an integer >= 1 or one per stage ({len(sizes)}), "
                         f"got {iterations!r}")
    its = tuple(check_int("iterations", i, minimum=1) for i in its)
    if learning_rate is None:  # 0.05 on the coarsest grid down to 0.005 on the finest
        learning_rate = tuple(0.05 * 0.1 ** (k / max(len(sizes) - 1, 1)) for k in range(len(sizes)))
    lrs = (learning_rate,) * len(sizes) if np.ndim(learning_rate) == 0 else tuple(learning_rate)
    if len(lrs) != len(sizes):
        raise ValueError(f"learning_rate must be a number or one per stage ({len(sizes)}), "
                         f"got {learning_rate!r}")
    lrs = tuple(float(check_scalar("learning_rate", a, gt=0)) for a in lrs)
    if not isinstance(optics, Optics):
        raise TypeError(f"optics must be an inverse.Optics, got {type(optics).__name__}")
    dtype = dtype or jnp.result_type(float)
    b = float(height_bound)
    if init is None:
        h = 1e-4 * np.random.default_rng(seed).standard_normal((sizes[0], sizes[0]))
    else:
        h = np.asarray(init, np.float64)
        if h.ndim != 2 or h.shape[0] != h.shape[1] or not np.all(np.isfinite(h)):
            raise ValueError(f"init must be a finite square (n, n) heightfield, got shape {h.shape}")
        if np.any(np.abs(h) >= b):
            raise ValueError(f"init heights must satisfy |h| < height_bound = {b}")
    histories, ends, per_it = [], [], []
    for k, (n, it, lr) in enumerate(zip(sizes, its, lrs)):
        t0 = time.perf_counter()
        hyper = (jnp.asarray(lr, dtype), jnp.asarray(smoothness, dtype), jnp.asarray(b, dtype))
        if h.shape[0] != n:
            h = resample(h, n) if h.shape[0] > n else _upsample(h, n)
        u = jnp.asarray(np.arctanh(np.clip(h / b, -0.999, 0.999)), dtype)
        tk = jnp.asarray(resample(target, n), dtype)
        cfg = _Config(n, int(it))
        if time_stages:
            jax.block_until_ready(_adam_stage(u, tk, optics, hyper, cfg))
            t0 = time.perf_counter()
        u, losses = jax.block_until_ready(_adam_stage(u, tk, optics, hyper, cfg))
        seconds = time.perf_counter() - t0
        per_it.append(seconds / it)
        h = b * np.tanh(np.asarray(u, np.float64))
        histories.append(np.asarray(losses))
        ends.append(sum(len(x) for x in histories) - 1)
        info = {"stage": k, "size": n, "iterations": int(it), "loss": float(losses[-1]),
                "seconds": seconds, "seconds_per_iteration": seconds / it}
        if callback is not None:
            callback(info)
        if verbose:
            print(f"  stage {k}: {n}²  {it} iterations  loss {float(losses[-1]):.3e}  "
                  f"{1e3 * seconds / it:.1f} ms/iteration")
    image = np.asarray(caustics(jnp.asarray(h, dtype), optics, r), np.float64)
    final = float(image_loss(jnp.asarray(image), jnp.asarray(target)))
    ssim, psnr = ssim_psnr(image / image.mean(), target)
    return HeightfieldFit(
        height=h, image=image, target=target, loss=final, history=np.concatenate(histories),
        stage_ends=tuple(ends), ssim=ssim, psnr=psnr, iterations=int(sum(its)),
        wall_time=time.perf_counter() - started, seconds_per_iteration=tuple(per_it),
    )


def _upsample(h: np.ndarray, n: int) -> np.ndarray:
    from skimage.transform import resize

    return resize(h, (n, n), order=1, mode="edge", anti_aliasing=False)
