"""Heightfield water: the paper's wave update, droplets and the discrete energy.

The update (symplectic Euler on the 5-point Laplacian, Jacobson & Stenkrona / Renou)::

    v ← λ · (v + k · (sum4(h) − 4h))
    h ← h + v

with `k = (c·dt/dx)²` the coupling and `λ` the attenuation. The paper's scheme is `k = 0.5`
(that is `2·(mean4(h) − h)`) and `λ = 0.995`.

**Stability (von Neumann).** A Fourier mode with `sum4 − 4 → −μ`, `μ = 4(sin²(θx/2) + sin²(θz/2))
∈ [0, 8]`, evolves `(v, h)` by `M = [[λ, −λa], [λ, 1 − λa]]` with `a = kμ ∈ [0, 8k]`:
`det M = λ`, `tr M = 1 + λ − λa`. Both roots stay in the closed unit disc (Jury's conditions)
iff `0 ≤ λ ≤ 1` and `0 ≤ λa ≤ 2(1 + λ)` for every mode, i.e.::

    0 ≤ λ ≤ 1   and   0 ≤ k ≤ (1 + λ) / (4λ).

For `λ = 1` the bound is the CFL limit `k ≤ 1/2`. On the boundary itself the checkerboard mode
(`θ = (π, π)`, `μ = 8`) has a double root: with `λ < 1` it is `z = −1` and `z = −λ`, bounded;
with `k = 1/2, λ = 1` it is a double root `z = −1` and that mode grows *linearly* in time
(no exponential blow-up). A periodic grid of even `N` carries that mode exactly; with reflecting
edges the largest `μ` is `4(1 + cos(π/N))·…< 8`, so the reflecting scheme is still (barely)
bounded there. The constant mode (`μ = 0`) always has roots `1` and `λ`: with `λ = 1` a mean
velocity moves the mean height linearly, as it physically should.
"""

from __future__ import annotations

import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import grid
from ._checks import check_choice, check_finite, check_positive, concrete

Boundary = Literal["reflect", "periodic"]
BOUNDARIES = ("reflect", "periodic")


def max_stable_coupling(attenuation) -> float | jnp.ndarray:
    """Largest stable coupling `k = (1 + λ) / (4λ)` for attenuation `λ ∈ (0, 1]`."""
    return (1.0 + attenuation) / (4.0 * attenuation)


class WaterParams(eqx.Module):
    """Coefficients of the wave update, as differentiable array leaves.

    **Arguments:**

    - `coupling`: `k = (c·dt/dx)²`, dimensionless, scalar. Default 0.5 (the paper's scheme).
    - `attenuation`: `λ`, the factor applied to the velocity each step, scalar. Default 0.995.
    - `boundary`: static, `"reflect"` (clamped edges, as the paper's textures; default) or
      `"periodic"`.

    Stable region: `0 ≤ λ ≤ 1`, `0 ≤ k ≤ (1 + λ)/(4λ)` (see the module docstring).
    Concrete values outside it raise `ValueError` naming the bound.
    """

    coupling: jnp.ndarray
    attenuation: jnp.ndarray
    boundary: str = eqx.field(static=True, default="reflect")

    def __init__(self, coupling=0.5, attenuation=0.995, boundary: Boundary = "reflect"):
        check_choice("boundary", boundary, BOUNDARIES)
        self.coupling = jnp.asarray(coupling, dtype=jnp.result_type(float))
        self.attenuation = jnp.asarray(attenuation, dtype=jnp.result_type(float))
        self.boundary = boundary
        check_stable(self.coupling, self.attenuation)

    @classmethod
    def from_physical(
        cls,
        n: int,
        *,
        wave_speed: float = 1.0,
        time_step: float | None = None,
        damping_rate: float = 0.0,
        boundary: Boundary = "reflect",
    ) -> "WaterParams":
        """Parameters for an `(n, n)` grid over the 2-unit pool from physical quantities.

        **Arguments:**

        - `n`: grid size; `dx = 2/n` world units.
        - `wave_speed`: `c`, world units per second.
        - `time_step`: `dt`, seconds; default the paper's Courant number, `c·dt/dx = 1/√2`.
        - `damping_rate`: `γ`, 1/s; the velocity decays as `exp(−γ t)`.

        **Returns:** `WaterParams(k = (c·dt/dx)²/√λ, λ = exp(−γ·dt))` (`k = (c·dt/dx)²` without
        damping; the `1/√λ` splits the damping symmetrically about the force, which keeps the
        scheme second order in `dt`, measured in the tests). The same physical
        simulation then runs at any resolution (with `n`-times more steps per unit time).
        """
        if int(n) < 2:
            raise ValueError(f"n must be >= 2, got {n}")
        check_positive("wave_speed", wave_speed)
        dx = grid.spacing(int(n))
        if time_step is None:
            time_step = dx / (wave_speed * math.sqrt(2.0))
        check_positive("time_step", time_step)
        if damping_rate < 0 or not math.isfinite(damping_rate):
            raise ValueError(f"damping_rate must be finite and >= 0, got {damping_rate}")
        attenuation = math.exp(-damping_rate * time_step)
        # v ← λ(v + k'·L h) with k' = k/√λ is v ← √λ(√λ·v + k·L h): half the damping on each
        # side of the force (Strang splitting), second order in dt also when γ > 0 (with k' = k
        # it is first order). Stable whenever k ≤ 1/2, since (1 + λ)/(4λ) ≥ 1/(2√λ).
        coupling = (wave_speed * time_step / dx) ** 2 / math.sqrt(attenuation)
        return cls(coupling, attenuation, boundary)


def check_stable(coupling, attenuation) -> None:
    """Raise `ValueError` if concrete `(k, λ)` lie outside the stable region."""
    k, lam = concrete(coupling), concrete(attenuation)
    if lam is not None:
        check_finite("attenuation", lam)
        if np.any(lam < 0) or np.any(lam > 1):
            raise ValueError(f"attenuation must lie in [0, 1] for stability, got {lam}")
    if k is not None:
        check_finite("coupling", k)
        if np.any(k < 0):
            raise ValueError(f"coupling must be >= 0 for stability, got {k}")
        if lam is not None and np.any(lam > 0):
            bound = (1.0 + lam) / (4.0 * np.maximum(lam, 1e-300))
            # One ulp of slack so that the boundary itself (k = 1/2, λ = 1) is accepted.
            if np.any(k > bound * (1 + 4 * np.finfo(np.float64).eps)):
                raise ValueError(
                    f"coupling k={k} exceeds the stability bound (1 + λ)/(4λ) = {bound} "
                    f"for attenuation λ={lam}"
                )


class WaterState(eqx.Module):
    """Water heightfield and vertical velocity.

    - `height`: `(N, N)`, world units above the rest plane `y = 0`.
    - `velocity`: `(N, N)`, height change per step (world units per step).
    """

    height: jnp.ndarray
    velocity: jnp.ndarray

    def __check_init__(self):
        if np.shape(self.height) != np.shape(self.velocity):
            raise ValueError(
                f"height and velocity must have the same shape, got {np.shape(self.height)} "
                f"and {np.shape(self.velocity)}"
            )


def rest_state(n: int, dtype=jnp.float32) -> WaterState:
    """Flat water at rest on an `(n, n)` grid."""
    if int(n) < 2:
        raise ValueError(f"n must be >= 2, got {n}")
    z = jnp.zeros((int(n), int(n)), dtype)
    return WaterState(z, z)


def check_state(state: WaterState, name: str = "state") -> None:
    """Shapes and finiteness of a water state (before any work)."""
    from ._checks import check_square_field

    check_square_field(f"{name}.height", state.height)
    check_square_field(f"{name}.velocity", state.velocity)


def _check_params(params: WaterParams) -> None:
    if not isinstance(params, WaterParams):
        raise TypeError(f"params must be a WaterParams, got {type(params).__name__}")
    check_stable(params.coupling, params.attenuation)


# --------------------------------------------------------------------------------------------
# The update


def laplacian(h: jnp.ndarray, boundary: Boundary = "reflect") -> jnp.ndarray:
    """5-point `sum4(h) − 4h`, shape `(N, N)`; reflecting edges clamp (replicate the edge)."""
    if boundary == "periodic":
        return (
            jnp.roll(h, 1, 0) + jnp.roll(h, -1, 0) + jnp.roll(h, 1, 1) + jnp.roll(h, -1, 1) - 4 * h
        )
    p = jnp.pad(h, 1, mode="edge")
    return p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:] - 4 * h


def _step(h, v, k, lam, boundary):
    v = lam * (v + k * laplacian(h, boundary))
    return h + v, v


def _coefficients(params: WaterParams, dtype):
    return params.coupling.astype(dtype), params.attenuation.astype(dtype)


@jax.jit
def _step_jit(state: WaterState, params: WaterParams) -> WaterState:
    k, lam = _coefficients(params, state.height.dtype)
    h, v = _step(state.height, state.velocity, k, lam, params.boundary)
    return WaterState(h, v)


def step(state: WaterState, params: WaterParams = WaterParams()) -> WaterState:
    """One update of the water (the paper's scheme for default `params`).

    **Arguments:** `state` with `(N, N)` fields; `params` (`WaterParams`).

    **Returns:** the next `WaterState`.
    """
    check_state(state)
    _check_params(params)
    return _step_jit(state, params)


# --------------------------------------------------------------------------------------------
# Droplets


def drop_profile(n: int, center, radius, strength, dtype=jnp.float32) -> jnp.ndarray:
    """The paper's droplet `s/2·(1 − cos(π·max(0, 1 − dist/r)))` sampled on the `(n, n)` grid.

    `center` is `(x, z)` in world units, `radius` world units, `strength` world units of height
    at the centre. Smooth in all three (finite gradients also when `dist = 0`).
    """
    x, z = grid.mesh(n, dtype)
    center = jnp.asarray(center, dtype)
    d2 = (x - center[0]) ** 2 + (z - center[1]) ** 2
    # s/2·(1 − cos(π(1 − d/r))) = s/2·(1 + cos(π d/r)) for d < r. `cos(√y)`, y = (π d/r)², is
    # smooth in d²: near y = 0 use its Taylor series (double `where`), so first *and* second
    # derivatives are right when the centre sits on a sample (a plain sqrt gives a wrong Hessian).
    y = (jnp.pi**2) * d2 / (radius * radius)
    small = y < 1e-4
    ys = jnp.where(small, 1.0, y)
    c = jnp.where(small, 1.0 - y / 2 + y * y / 24 - y**3 / 720, jnp.cos(jnp.sqrt(ys)))
    return jnp.where(y < jnp.pi**2, 0.5 * strength * (1.0 + c), 0.0)


def add_drop(state: WaterState, center, radius, strength) -> WaterState:
    """Add a droplet to the height of `state`.

    **Arguments:**

    - `center`: `(2,)`, droplet centre `(x, z)`, world units.
    - `radius`: scalar > 0, world units.
    - `strength`: scalar, peak height added (world units; negative makes a dent).

    **Returns:** the new `WaterState` (velocity unchanged).
    """
    check_state(state)
    if np.shape(center) != (2,):
        raise ValueError(f"center must have shape (2,) = (x, z), got {np.shape(center)}")
    check_finite("center", center)
    check_positive("radius", radius)
    check_finite("strength", strength)
    n = state.height.shape[0]
    bump = drop_profile(n, center, radius, strength, state.height.dtype)
    return WaterState(state.height + bump, state.velocity)


class Drops(eqx.Module):
    """A schedule of `M` droplets for `simulate`.

    - `center`: `(M, 2)` centres `(x, z)`, world units.
    - `radius`: `(M,)`, world units, > 0.
    - `strength`: `(M,)`, world units of height.
    - `step`: `(M,)` integers: drop `m` is added just before update number `step[m]`
      (0 = onto the initial state). Drops at or after `steps` never fall.
    """

    center: jnp.ndarray
    radius: jnp.ndarray
    strength: jnp.ndarray
    step: jnp.ndarray

    def __init__(self, center, radius, strength, step=None):
        center = jnp.asarray(center, dtype=jnp.result_type(float))
        if center.ndim == 1:
            center = center[None]
        if center.ndim != 2 or center.shape[1] != 2:
            raise ValueError(f"center must have shape (M, 2), got {center.shape}")
        m = center.shape[0]
        radius = jnp.broadcast_to(jnp.asarray(radius, dtype=center.dtype), (m,))
        strength = jnp.broadcast_to(jnp.asarray(strength, dtype=center.dtype), (m,))
        step = jnp.zeros((m,), jnp.int32) if step is None else jnp.asarray(step)
        step = jnp.broadcast_to(step, (m,))
        self.center, self.radius, self.strength, self.step = center, radius, strength, step

    def __check_init__(self):
        check_finite("drops.center", self.center)
        check_positive("drops.radius", self.radius)
        check_finite("drops.strength", self.strength)
        s = concrete(self.step)
        if s is not None:
            if not np.issubdtype(s.dtype, np.integer):
                raise TypeError(f"drops.step must be integers, got dtype {s.dtype}")
            if np.any(s < 0):
                raise ValueError(f"drops.step must be >= 0, got {s}")

    @property
    def count(self) -> int:
        return self.center.shape[0]


def _drops_at(n, drops: Drops, t, dtype):
    """Sum of the profiles of the drops scheduled at step `t`, `(n, n)`."""
    falls = (drops.step == t).astype(dtype)

    def one(c, r, s, w):
        return drop_profile(n, c, r, s * w, dtype)

    return jnp.sum(jax.vmap(one)(drops.center, drops.radius, drops.strength, falls), axis=0)


# --------------------------------------------------------------------------------------------
# Time loop


# Steps per fused block. Measured on 2-core CPU (jaxcaustics bench water, float32): K = 3 is the
# best at 256² and 1024²; K ≥ 4 is slower (XLA fuses the block into loops that recompute the
# stencil cone; optimisation barriers between steps are dropped by XLA CPU) and, in float32,
# K ≥ 6 drifts from the single-step path by more than rounding.
_FUSE = 3


def _ghost_pad(x, width: int, boundary):
    """Extend `x` by `width` ghost cells per side that evolve consistently under the stencil.

    Reflecting (clamped) edges are a half-sample mirror (`mode="symmetric"`), periodic a wrap.
    """
    if width == 0:
        return x
    return jnp.pad(x, width, mode="wrap" if boundary == "periodic" else "symmetric")


def _leapfrog_valid(hp, h, k, lam):
    """One update in two-level form on the interior only.

    `h` is `(M, M)`, `hp` (the height before the last update) is `(M − 2 + 2j, …)` for any
    `j ≥ 0` (only its centre is read). Returns `(h_centre, h_new)`, both `(M − 2, M − 2)`.
    With `v = h − hp` this is `v ← λ(v + k·L h); h ← h + v` in the same operation order as
    `_step`, so it agrees with it to rounding (only `v` is rounded once more, as `h − hp`).
    """
    c = h[1:-1, 1:-1]
    o = (hp.shape[0] - c.shape[0]) // 2
    if o:
        hp = hp[o:-o, o:-o]
    v = lam * ((c - hp) + k * (h[:-2, 1:-1] + h[2:, 1:-1] + h[1:-1, :-2] + h[1:-1, 2:] - 4 * c))
    return c, c + v


def _leapfrog_steps(hp, h, k, lam, boundary, count: int):
    """`count` updates with one ghost padding (temporal blocking): no per-step pad or copy.

    Carries `(h_prev, h)`: one stencil and one output array per update (the `(h, v)` form
    writes two). `h_prev` needs one ghost cell less than `h`.
    """
    hp, h = _ghost_pad(hp, count - 1, boundary), _ghost_pad(h, count, boundary)
    for _ in range(count):
        hp, h = _leapfrog_valid(hp, h, k, lam)
    return hp, h


def _advance(h, v, k, lam, boundary, steps: int, t0, drops: Drops | None):
    """`steps` updates from step index `t0`, adding scheduled drops; checkpointed in blocks.

    Runs in two-level (leapfrog) form: the carry is `(h_prev, h)` with `v = h − h_prev`
    (converted on entry and exit); a drop adds to both levels, which leaves `v` unchanged.
    Updates run in fused chunks of `_FUSE` steps (`_leapfrog_steps`); a chunk with a drop falling
    strictly inside it takes `_FUSE` single steps instead (`lax.cond`), a drop at its first step
    is added before it. Reverse-mode memory is `O(sqrt(steps))` states: the outer scan stores one
    state per block and each block's inner chunks are recomputed on the way back.
    """
    if steps == 0:
        return h, v
    n = h.shape[0]
    fuse = _FUSE if n >= _FUSE else 1

    def drop_in(c, t):
        if drops is None:
            return c
        hp, h = c

        def add(c):
            d = _drops_at(n, drops, t, h.dtype).astype(h.dtype)
            return c[0] + d, c[1] + d

        return jax.lax.cond(jnp.any(drops.step == t), add, lambda c: c, (hp, h))

    def one(c):
        return _leapfrog_steps(*c, k, lam, boundary, 1)

    def single(carry, t):
        return one(drop_in(carry, t))

    def chunk(carry, t):
        if fuse == 1:
            return single(carry, t)
        carry = drop_in(carry, t)

        def fast(c):
            return _leapfrog_steps(*c, k, lam, boundary, fuse)

        if drops is None:
            return fast(carry)

        def slow(c):
            c = one(c)
            for j in range(1, fuse):
                c = single(c, t + j)
            return c

        inside = jnp.any((drops.step > t) & (drops.step < t + fuse))
        return jax.lax.cond(inside, slow, fast, carry)

    def run(carry, ts):
        return jax.lax.scan(lambda c, t: (chunk(c, t), None), carry, ts)[0]

    carry = (h - v, h)
    chunks, rest = divmod(steps, fuse)
    if chunks:
        block = max(1, int(math.isqrt(chunks)))
        n_blocks, tail = divmod(chunks, block)
        starts = t0 + fuse * jnp.arange(chunks, dtype=jnp.int32)
        block_fn = jax.checkpoint(run)
        carry = jax.lax.scan(
            lambda c, ts: (block_fn(c, ts), None),
            carry,
            starts[: n_blocks * block].reshape(n_blocks, block),
        )[0]
        if tail:
            carry = run(carry, starts[n_blocks * block :])
    if rest:
        ts = t0 + chunks * fuse + jnp.arange(rest, dtype=jnp.int32)
        carry = jax.lax.scan(lambda c, t: (single(c, t), None), carry, ts)[0]
    hp, h = carry
    return h, h - hp


def _simulate(state, params, drops, start, steps: int, save_every: int | None):
    k, lam = _coefficients(params, state.height.dtype)
    h, v = state.height, state.velocity
    if save_every is None:
        h, v = _advance(h, v, k, lam, params.boundary, steps, start, drops)
        return WaterState(h, v)

    def frame(carry, t0):
        carry = _advance(*carry, k, lam, params.boundary, save_every, t0, drops)
        return carry, carry[0]

    n_frames = steps // save_every
    t0s = start + jnp.arange(n_frames, dtype=jnp.int32) * save_every
    (h, v), frames = jax.lax.scan(frame, (h, v), t0s)
    rest = steps - n_frames * save_every
    h, v = _advance(h, v, k, lam, params.boundary, rest, start + n_frames * save_every, drops)
    return WaterState(h, v), frames


_simulate_jit = jax.jit(_simulate, static_argnames=("steps", "save_every"))


def _is_count(x, minimum: int) -> bool:
    """`x` is an integer (or integral number) `>= minimum`; `False` for anything else (None, str)."""
    try:
        return not isinstance(x, bool) and int(x) == x and x >= minimum
    except (TypeError, ValueError, OverflowError):
        return False


def simulate(
    state: WaterState,
    params: WaterParams = WaterParams(),
    steps: int = 1,
    *,
    drops: Drops | None = None,
    save_every: int | None = None,
    start=0,
):
    """Run `steps` water updates as one `lax.scan`, with droplets falling on schedule.

    **Arguments:**

    - `state`: initial `WaterState`, `(N, N)` fields.
    - `params`: `WaterParams` (array leaves: no recompiles when they change).
    - `steps`: number of updates (static).
    - `drops`: optional `Drops` schedule; drop `m` is added before update `drops.step[m]`.
    - `save_every`: optional static `k`; also return the height after every `k` updates.
    - `start`: index of the first update (an integer array, not static): drops fall at their
      absolute `step`, so a long run can be split into chunks without recompiling.

    **Returns:** the final `WaterState`; with `save_every`, `(state, frames)` where `frames` is
    `(steps // k, N, N)`: the heights after updates `k, 2k, …`.

    Gradients (reverse mode) store `O(sqrt(steps))` states (block checkpointing): 10 000 steps
    at 256² need ~100 MB.
    """
    check_state(state)
    _check_params(params)
    if not _is_count(steps, 0):
        raise ValueError(f"steps must be an integer >= 0, got {steps!r}")
    if save_every is not None and not _is_count(save_every, 1):
        raise ValueError(f"save_every must be an integer >= 1, got {save_every!r}")
    if drops is not None and not isinstance(drops, Drops):
        raise TypeError(f"drops must be a Drops schedule, got {type(drops).__name__}")
    start_c = concrete(start)
    if start_c is not None and (start_c.ndim != 0 or start_c < 0):
        raise ValueError(f"start must be a scalar integer >= 0, got {start!r}")
    start = jnp.asarray(start, jnp.int32)
    return _simulate_jit(state, params, drops, start, int(steps), save_every)


# --------------------------------------------------------------------------------------------
# Energy


def _edge_products(a, b, boundary):
    """`Σ_edges (a_p − a_q)(b_p − b_q)` over the grid graph (with wrap edges if periodic)."""
    if boundary == "periodic":
        da0, db0 = a - jnp.roll(a, 1, 0), b - jnp.roll(b, 1, 0)
        da1, db1 = a - jnp.roll(a, 1, 1), b - jnp.roll(b, 1, 1)
    else:
        da0, db0 = jnp.diff(a, axis=0), jnp.diff(b, axis=0)
        da1, db1 = jnp.diff(a, axis=1), jnp.diff(b, axis=1)
    return jnp.sum(da0 * db0) + jnp.sum(da1 * db1)


def energy(state: WaterState, params: WaterParams = WaterParams()) -> jnp.ndarray:
    """Discrete wave energy, kinetic + potential, summed over the grid (scalar).

    `E = ½ Σ v² + ½ k Σ_edges ∇h · ∇h_prev` with `h_prev = h − v` the height before the last
    update. This is the leapfrog scheme's exact invariant: for `λ = 1` it is conserved to
    rounding, and inside the stable region it is positive definite (it bounds the state). With
    `λ < 1` it decays (each step removes `(1 − λ)` of the velocity).
    """
    check_state(state)
    h, v = state.height, state.velocity
    k = params.coupling.astype(h.dtype)
    return 0.5 * jnp.sum(v * v) + 0.5 * k * _edge_products(h, h - v, params.boundary)
