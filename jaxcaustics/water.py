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

The fused time loop of `simulate` (kernels, packed layout, chunks with drops) is
`jaxcaustics.water_kernel`; its gradient rules are `jaxcaustics.water_adjoint`.
"""

from __future__ import annotations

import math
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import drop_fields, grid
from ._checks import (
    MAX_FIELD_MAGNITUDE,
    as_float_array,
    check_choice,
    check_finite,
    check_grid_size,
    check_int,
    check_scalar,
    concrete,
    is_traced,
)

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
        dtype = jnp.result_type(float)
        self.coupling = as_float_array("coupling", coupling, shape=(), dtype=dtype)
        self.attenuation = as_float_array("attenuation", attenuation, shape=(), dtype=dtype)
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

        - `n`: grid size (static integer >= 2); `dx = 2/n` world units.
        - `wave_speed`: `c > 0`, world units per second (scalar; may be traced).
        - `time_step`: `dt > 0`, seconds; default the paper's Courant number, `c·dt/dx = 1/√2`.
        - `damping_rate`: `γ >= 0`, 1/s, any finite value; the velocity decays as `exp(−γ t)`.

        **Returns:** `WaterParams(k = (c·dt/dx)²/√λ, λ = exp(−γ·dt))` (`k = (c·dt/dx)²` without
        damping; the `1/√λ` splits the damping symmetrically about the force, which keeps the
        scheme second order in `dt`, measured in the tests). The same physical
        simulation then runs at any resolution (with `n`-times more steps per unit time).

        Traceable (`jax.grad` through `wave_speed`, `time_step`, `damping_rate`): no Python
        branches on values. For very strong damping the per-step decay `γ·dt` is capped at
        `MAX_DECAY_EXPONENT` (40 in float32, 300 in float64: `λ ≥ e⁻⁴⁰ ≈ 4·10⁻¹⁸`), so that
        `k` stays finite (`k·λ = (c·dt/dx)²·√λ` is what the update applies); there the water is
        overdamped either way — the velocity is gone after one step.
        """
        n = check_grid_size("n", n)
        dtype = jnp.result_type(float)
        c = check_scalar("wave_speed", wave_speed, gt=0, dtype=dtype)
        dx = grid.spacing(n)
        if time_step is None:  # Courant number c·dt/dx = 1/√2: (c·dt/dx)² = 1/2 exactly
            dt = dx / (c * math.sqrt(2.0))
            courant2 = jnp.asarray(0.5, dtype)
        else:
            dt = check_scalar("time_step", time_step, gt=0, dtype=dtype)
            courant2 = (c * dt / dx) ** 2
        gamma = check_scalar("damping_rate", damping_rate, ge=0, dtype=dtype)
        a = jnp.minimum(gamma * dt, MAX_DECAY_EXPONENT[jnp.dtype(dtype).itemsize])
        attenuation = jnp.exp(-a)
        # v ← λ(v + k'·L h) with k' = k/√λ is v ← √λ(√λ·v + k·L h): half the damping on each
        # side of the force (Strang splitting), second order in dt also when γ > 0 (with k' = k
        # it is first order). Stable whenever k ≤ 1/2, since (1 + λ)/(4λ) ≥ 1/(2√λ).
        coupling = courant2 * jnp.exp(0.5 * a)
        return cls(coupling, attenuation, boundary)


MAX_DECAY_EXPONENT = {4: 40.0, 8: 300.0}
"""Cap on `γ·dt` in `WaterParams.from_physical`, by float width in bytes (see there)."""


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

    def __init__(self, height, velocity):
        # Integer (or boolean) fields are converted to float explicitly: in their own dtype the
        # update would round every velocity to 0 and freeze the water.
        h = as_float_array("height", height, finite=False)
        self.height = h
        self.velocity = as_float_array("velocity", velocity, finite=False, dtype=h.dtype)

    def __check_init__(self):
        if np.shape(self.height) != np.shape(self.velocity):
            raise ValueError(
                f"height and velocity must have the same shape, got {np.shape(self.height)} "
                f"and {np.shape(self.velocity)}"
            )


def _float_dtype(name, dtype):
    try:
        d = jnp.dtype(dtype)
    except TypeError:
        raise TypeError(f"{name} must be a floating dtype, got {dtype!r}") from None
    if not jnp.issubdtype(d, jnp.floating):
        raise TypeError(f"{name} must be a floating dtype, got {d}")
    return d


def rest_state(n: int, dtype=jnp.float32) -> WaterState:
    """Flat water at rest on an `(n, n)` grid (`n` an integer in `[2, MAX_GRID_SIZE]`)."""
    n = check_grid_size("n", n)
    z = jnp.zeros((n, n), _float_dtype("dtype", dtype))
    return WaterState(z, z)


def check_state(state: WaterState, name: str = "state") -> None:
    """Type, shapes, finiteness and magnitude (`<= MAX_FIELD_MAGNITUDE`) of a water state."""
    if not isinstance(state, WaterState):
        raise TypeError(f"{name} must be a WaterState, got {type(state).__name__}")
    for field in ("height", "velocity"):
        x = getattr(state, field)
        shape = np.shape(x)
        if len(shape) != 2:
            raise ValueError(f"{name}.{field} must be a 2-D (N, N) array, got shape {shape}")
        if shape[0] != shape[1]:
            raise ValueError(f"{name}.{field} must be square (N, N), got shape {shape}")
        check_grid_size(f"{name}.{field} size N", shape[0])
        as_float_array(f"{name}.{field}", x, max_abs=MAX_FIELD_MAGNITUDE)


def _check_params(params, name: str = "params") -> WaterParams:
    """`params`, or the paper's `WaterParams()` for `None` (built at call time)."""
    if params is None:
        return WaterParams()
    if not isinstance(params, WaterParams):
        raise TypeError(f"{name} must be a WaterParams, got {type(params).__name__}")
    check_stable(params.coupling, params.attenuation)
    return params


# --------------------------------------------------------------------------------------------
# The update


def laplacian(h: jnp.ndarray, boundary: Boundary = "reflect") -> jnp.ndarray:
    """5-point `sum4(h) − 4h`, shape `(N, N)`; reflecting edges clamp (replicate the edge).

    `boundary` is `"reflect"` or `"periodic"` (anything else raises `ValueError`)."""
    check_choice("boundary", boundary, BOUNDARIES)
    h = as_float_array("h", h, ndim=2, finite=False)
    return _laplacian(h, boundary)


def _laplacian(h, boundary):
    if boundary == "periodic":
        return (
            jnp.roll(h, 1, 0) + jnp.roll(h, -1, 0) + jnp.roll(h, 1, 1) + jnp.roll(h, -1, 1) - 4 * h
        )
    p = jnp.pad(h, 1, mode="edge")
    return p[:-2, 1:-1] + p[2:, 1:-1] + p[1:-1, :-2] + p[1:-1, 2:] - 4 * h


def _step(h, v, k, lam, boundary):
    v = lam * (v + k * _laplacian(h, boundary))
    return h + v, v


def _coefficients(params: WaterParams, dtype):
    return params.coupling.astype(dtype), params.attenuation.astype(dtype)


@jax.jit
def _step_jit(state: WaterState, params: WaterParams) -> WaterState:
    k, lam = _coefficients(params, state.height.dtype)
    h, v = _step(state.height, state.velocity, k, lam, params.boundary)
    return WaterState(h, v)


def step(state: WaterState, params: WaterParams | None = None) -> WaterState:
    """One update of the water (the paper's scheme for default `params`).

    **Arguments:** `state` with `(N, N)` fields; `params` (`WaterParams`, default `None`: the
    paper's `WaterParams()`).

    **Returns:** the next `WaterState`.
    """
    check_state(state)
    params = _check_params(params)
    return _step_jit(state, params)


# --------------------------------------------------------------------------------------------
# Droplets


def drop_profile(n: int, center, radius, strength, dtype=jnp.float32) -> jnp.ndarray:
    """The paper's droplet `s/2·(1 − cos(π·max(0, 1 − dist/r)))` sampled on the `(n, n)` grid.

    `center` is `(x, z)` in world units, `(2,)` (a tuple of traced scalars is fine), `radius`
    (scalar) world units, `strength` (scalar) world units of height at the centre. Smooth in
    all three (finite gradients also when `dist = 0`). **Returns:** `(n, n)` heights.
    """
    n = check_grid_size("n", n)
    dtype = _float_dtype("dtype", dtype)
    center = as_float_array("center", center, shape=(2,), dtype=dtype)
    radius = as_float_array("radius", radius, shape=(), dtype=dtype)
    strength = as_float_array("strength", strength, shape=(), dtype=dtype)
    x, z = grid.mesh(n, dtype)
    # s/2·(1 − cos(π(1 − d/r))) = s/2·(1 + cos(π d/r)) = s·cos²(π d/(2r)) for d < r, with
    # cos(√u), u = (π d/(2r))² ∈ [0, π²/4], as its Taylor series in u: smooth in d² (first and
    # second derivatives right also where the centre sits on a sample) and a vectorised
    # polynomial (XLA CPU's cos ran ~20× slower; drops fall in the time loop).
    dx, dz = x - center[0], z - center[1]
    return drop_fields.profile(dx * dx + dz * dz, radius, strength)


def add_drop(state: WaterState, center, radius, strength) -> WaterState:
    """Add a droplet to the height of `state`.

    **Arguments:**

    - `center`: `(2,)`, droplet centre `(x, z)`, world units.
    - `radius`: scalar > 0, world units (`(2,)` `center`: a tuple of traced scalars is fine).
    - `strength`: scalar, peak height added (world units; negative makes a dent).

    **Returns:** the new `WaterState` (velocity unchanged).
    """
    check_state(state)
    dtype = state.height.dtype
    center = as_float_array("center", center, shape=(2,), dtype=dtype)
    radius = check_scalar("radius", radius, gt=0, dtype=dtype)
    strength = check_scalar("strength", strength, dtype=dtype)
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
        center = as_float_array("drops.center", center, dtype=jnp.result_type(float))
        if center.ndim == 1:
            center = center[None]
        if center.ndim != 2 or center.shape[1] != 2:
            raise ValueError(f"drops.center must have shape (M, 2), got {center.shape}")
        m = center.shape[0]

        def per_drop(name, x, dtype=center.dtype):
            x = as_float_array(name, x, dtype=dtype) if dtype is not None else x
            if x.shape not in ((), (m,)):
                raise ValueError(f"{name} must be a scalar or have shape ({m},) (one per drop, "
                                 f"as drops.center {center.shape}), got shape {x.shape}")
            return jnp.broadcast_to(x, (m,))

        radius = per_drop("drops.radius", radius)
        strength = per_drop("drops.strength", strength)
        if step is None:
            step = jnp.zeros((m,), jnp.int32)
        else:
            if isinstance(step, (str, bytes)) or (not hasattr(step, "dtype") and not is_traced(step)
                                                  and np.asarray(step).dtype.kind not in "iu"):
                raise TypeError(f"drops.step must be integers, got {step!r}")
            step = jnp.asarray(step)
            if not jnp.issubdtype(step.dtype, jnp.integer):
                raise TypeError(f"drops.step must be integers, got dtype {step.dtype}")
            step = per_drop("drops.step", step, dtype=None)
        self.center, self.radius, self.strength, self.step = center, radius, strength, step

    def __check_init__(self):
        for name, x in (("drops.center", self.center), ("drops.strength", self.strength)):
            as_float_array(name, x)
        check_positive_values("drops.radius", self.radius)
        s = concrete(self.step)
        if s is not None and np.any(s < 0):
            raise ValueError(f"drops.step must be >= 0, got {s}")

    @property
    def count(self) -> int:
        return self.center.shape[0]


def check_positive_values(name, x) -> None:
    """Raise unless a concrete `x` is finite and `> 0` everywhere."""
    c = concrete(x)
    if c is not None:
        if not np.all(np.isfinite(c)):
            raise ValueError(f"{name} must be finite, got {c}")
        if np.any(c <= 0):
            raise ValueError(f"{name} must be > 0, got {c}")


# --------------------------------------------------------------------------------------------
# Time loop (the fused kernel and its chunking: `water_kernel`; gradient rules: `water_adjoint`)


def _simulate(state, params, drops, start, steps: int, save_every: int | None):
    from . import water_adjoint  # the gradient rules (imports this module)

    k, lam = _coefficients(params, state.height.dtype)
    arrays = None if drops is None else (drops.center, drops.radius, drops.strength, drops.step)
    out = water_adjoint.evolve(params.boundary, steps, save_every, state.height, state.velocity,
                               k, lam, arrays, start)
    if save_every is None:
        return WaterState(*out)
    return WaterState(out[0], out[1]), out[2]


_simulate_jit = jax.jit(_simulate, static_argnames=("steps", "save_every"))


def _check_start(start):
    """`start` as an int32 scalar array; integer scalars only (also traced ones)."""
    if isinstance(start, (bool, np.bool_)) or start is None or isinstance(start, (str, bytes)):
        raise TypeError(f"start must be a scalar integer >= 0, got {start!r}")
    if not hasattr(start, "dtype"):
        if not isinstance(start, (int, np.integer)):
            raise TypeError(f"start must be a scalar integer >= 0, got {start!r}")
        start = np.asarray(start)
    if not jnp.issubdtype(start.dtype, jnp.integer):
        raise TypeError(f"start must be a scalar integer >= 0, got dtype {start.dtype}")
    if np.ndim(start) != 0:
        raise ValueError(f"start must be a scalar integer >= 0, got shape {np.shape(start)}")
    c = concrete(start)
    if c is not None and c < 0:
        raise ValueError(f"start must be a scalar integer >= 0, got {int(c)}")
    if c is not None and not isinstance(start, jax.Array):  # (no eager device op per call)
        return np.int32(c)
    return jnp.asarray(start, jnp.int32)


def simulate(
    state: WaterState,
    params: WaterParams | None = None,
    steps: int = 1,
    *,
    drops: Drops | None = None,
    save_every: int | None = None,
    start=0,
):
    """Run `steps` water updates as one `lax.scan`, with droplets falling on schedule.

    **Arguments:**

    - `state`: initial `WaterState`, `(N, N)` fields.
    - `params`: `WaterParams` (array leaves: no recompiles when they change); default `None`,
      the paper's `WaterParams()`.
    - `steps`: number of updates (static).
    - `drops`: optional `Drops` schedule; drop `m` is added before update `drops.step[m]`.
    - `save_every`: optional static `k`; also return the height after every `k` updates.
    - `start`: index of the first update (an integer array, not static): drops fall at their
      absolute `step`, so a long run can be split into chunks without recompiling.

    **Returns:** the final `WaterState`; with `save_every`, `(state, frames)` where `frames` is
    `(steps // k, N, N)`: the heights after updates `k, 2k, …`.

    Differentiable in `state`, the drops' centres, radii and strengths (`jaxcaustics.
    water_adjoint`): reverse mode runs the adjoint scheme backwards through the same fused
    kernel (about one forward run, memory independent of `steps`), forward mode the tangent
    scheme. Cotangents of `params` (`k`, `λ`) need the forward trajectory and take block-
    checkpointed autodiff instead (`O(sqrt(steps))` stored states: ~100 MB for 10 000 steps at
    256²), only when `params` is differentiated. `drops.step` is an integer (not
    differentiable).
    """
    check_state(state)
    params = _check_params(params)
    steps = check_int("steps", steps, minimum=0, maximum=MAX_STEPS)
    if save_every is not None:
        save_every = check_int("save_every", save_every, minimum=1)
    if drops is not None and not isinstance(drops, Drops):
        raise TypeError(f"drops must be a Drops schedule, got {type(drops).__name__}")
    start = _check_start(start)
    return _simulate_jit(state, params, drops, start, steps, save_every)


MAX_STEPS = 2**31 - 1
"""Largest `steps` of one `simulate` call (step indices are int32)."""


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


def energy(state: WaterState, params: WaterParams | None = None) -> jnp.ndarray:
    """Discrete wave energy, kinetic + potential, summed over the grid (scalar).

    `E = ½ Σ v² + ½ k Σ_edges ∇h · ∇h_prev` with `h_prev = h − v` the height before the last
    update. This is the leapfrog scheme's exact invariant: for `λ = 1` it is conserved to
    rounding, and inside the stable region it is positive definite (it bounds the state). With
    `λ < 1` it decays (each step removes `(1 − λ)` of the velocity).
    """
    check_state(state)
    params = _check_params(params)
    h, v = state.height, state.velocity
    k = params.coupling.astype(h.dtype)
    return 0.5 * jnp.sum(v * v) + 0.5 * k * _edge_products(h, h - v, params.boundary)
