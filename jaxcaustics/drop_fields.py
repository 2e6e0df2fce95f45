"""The drops' fields on the water grid: the profiles that `simulate` adds where drops fall,
and their pullback in closed form (the adjoint's read-out, `water_adjoint`).

Each falling drop's profile is evaluated over its own `(N/4)²` window of the grid where every
drop fits, over the whole grid otherwise (`DROP_WINDOW_FRACTION`); the profile itself is
`water.drop_profile`'s, as a polynomial in the squared distance (`profile`).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from . import grid


def profile(d2, radius, strength):
    """The paper's droplet `s·cos²(π d/(2r))` for `d < r`, else 0, from the squared distances
    `d2` to its centre (world units; any shape): the values `water.drop_profile` samples."""
    u = (0.25 * jnp.pi**2) * d2 / (radius * radius)
    c = cos_sqrt(jnp.minimum(u, 0.25 * jnp.pi**2))
    return jnp.where(u < 0.25 * jnp.pi**2, strength * (c * c), 0.0)


def cos_sqrt(u, slope: bool = False):
    """`cos(√u)` for `u ∈ [0, π²/4]`: Taylor series in `u` (Horner), truncated below the
    dtype's round-off (8 terms for float32, 12 for float64: the next term is < 1e-10, 1e-19);
    with `slope`, also its derivative in `u` (the series' own derivative)."""
    terms = 12 if u.dtype.itemsize >= 8 else 8
    coef = [(-1) ** k / math.factorial(2 * k) for k in range(terms)]
    acc = jnp.full_like(u, coef[-1])
    for k in range(terms - 2, -1, -1):
        acc = acc * u + coef[k]
    if not slope:
        return acc
    d = jnp.full_like(u, (terms - 1) * coef[-1])
    for k in range(terms - 2, 0, -1):
        d = d * u + k * coef[k]
    return acc, d


def drops_at(n, when, t, center, radius, strength, dtype):
    """Sum of the profiles of the drops scheduled at step `t` (`when == t`), `(n, n)`.

    `when` `(M,)` integers, `center` `(M, 2)`, `radius`, `strength` `(M,)` (world units).
    Each profile is evaluated over its drop's window of the grid where every drop fits
    (`DROP_WINDOW_FRACTION`; a `lax.cond`), else over the whole grid: a profile is exactly 0
    outside its disk and each cell adds the drops in the same order, so the field is the
    whole-grid one up to how XLA contracts the polynomial (≤ 1 ulp of the profile). 3 drops at
    128² × 60 steps, fresh processes alternated with the whole-grid profiles: the forward run
    0.59–0.65 → 0.52–0.57 ms with the drops at steps 0, 12, 25; 0.50–0.54 → 0.43–0.45 ms with
    all at step 0."""
    return _over_windows(n, center, radius, lambda size: _drops_at_in(n, size, when, t, center, radius,
                                                                      strength, dtype))


def _drops_at_in(n, size: int, when, t, center, radius, strength, dtype):
    """`drops_at` over each drop's `(size, size)` window (`size = n`: the whole grid)."""
    falls = (when == t).astype(dtype)

    # Accumulated drop by drop in a scan (one compiled body). The vmapped profiles summed over
    # the drop axis ran ~10× slower (XLA CPU's reduction of an `(M, N, N)` array: 2.3 vs 0.11
    # ms for 3 drops at 256²). The profiles unrolled (up to 16 drops, until session 6) gave the
    # same numbers bit for bit, ran no faster with 3 drops and slower with 7 (128² × 60 steps,
    # side by side: forward 3.9 against 1.1 ms, end-to-end gradient 0.71× with the scan), and
    # made every program with drops larger (each call site held M copies: compile time).
    # Each profile is rematerialised under autodiff (`jax.checkpoint`): its polynomial's
    # intermediates would otherwise be residuals of every chunk's `lax.cond` in the
    # checkpointed time loop (that doubled the end-to-end autodiff gradient).
    i0, j0, dx, dz = _windows(n, size, center, radius, dtype)
    strength = strength.astype(dtype) * falls
    r = radius.astype(dtype)
    one_profile = jax.checkpoint(lambda dx, dz, r, s: profile(dx * dx + dz * dz, r, s))

    def one(acc, xs):
        i, j, dx, dz, r, s = xs
        window = jax.lax.dynamic_slice(acc, (i, j), (size, size)) + one_profile(dx, dz, r, s)
        return jax.lax.dynamic_update_slice(acc, window, (i, j)), None

    return jax.lax.scan(one, jnp.zeros((n, n), dtype), (i0, j0, dx, dz, r, strength))[0]


DROP_WINDOW_FRACTION = 4
"""`drops_at` and `drops_pullback` work on each drop's `(N/4)²` window of the grid where every
drop fits (radius ≤ (N/4 − 2) cells: 0.23 world units at 128²), the whole grid otherwise."""


def _over_windows(n, center, radius, fn):
    """`fn(size)` with `size` the drops' window side where every drop's disk fits its window
    (`DROP_WINDOW_FRACTION`; a `lax.cond`), else `fn(n)` (the whole grid)."""
    size = n // DROP_WINDOW_FRACTION
    if size < 16:
        return fn(n)
    # A window of `size` cells holds a drop spanning 2r/h + 1 cells from any offset.
    fits = jnp.all(2.0 * radius / grid.spacing(n) + 2.0 <= size)
    return jax.lax.cond(fits, lambda: fn(size), lambda: fn(n))


def _windows(n, size: int, center, radius, dtype):
    """Each drop's `(size, size)` window of the `(n, n)` grid, clamped onto it and starting at
    the first cell its disk can reach: first row and column `(M,)` int32 and the offsets of the
    window's cells from the centre, `dx` `(M, 1, size)` and `dz` `(M, size, 1)`."""
    h = grid.spacing(n)
    coords = grid.cell_centers(n, dtype)
    c = center.astype(dtype)
    r = radius.astype(dtype)
    first = lambda x: jnp.clip(jnp.floor((x - r + 1.0) / h - 0.5), 0, n - size).astype(jnp.int32)  # noqa: E731
    i0, j0 = first(c[:, 1]), first(c[:, 0])
    window = jnp.arange(size)
    dx = coords[j0[:, None] + window][:, None, :] - c[:, 0, None, None]
    dz = coords[i0[:, None] + window][:, :, None] - c[:, 1, None, None]
    return i0, j0, dx, dz


def drops_pullback(n, when, t, center, radius, strength, ct, dtype):
    """The pullback of `drops_at` in closed form: the cotangents `(center (M, 2), radius (M,),
    strength (M,))` of the fields added at step `t`, from their cotangent `ct` `(n, n)`.

    With `P = s·c(u)²` inside the drop (`u = (π d/2r)² < π²/4`, `c(u) = cos √u`) and `A = ct ·
    ∂P/∂u = ct · 2 s c c'`: `d s = Σ ct c²`, `d center = −(π²/2r²) Σ A (x − center)`,
    `d r = −(2/r) Σ A u`: four sums per drop, over the window of the grid around each drop
    where they all fit (`DROP_WINDOW_FRACTION`; a `lax.cond`), else over the grid. The
    pullback of `drops_at`'s scan (JAX's transposes of the recomputed profiles, over the whole
    grid) took 2.5–3× the profiles' forward run; this about 1.3× (3 drops at 128², minima in
    one process: 0.12 against 0.27 ms, the forward 0.09 ms; both over the whole grid)."""
    return _over_windows(n, center, radius, lambda size: _drops_pullback_in(n, size, when, t, center, radius,
                                                                            strength, ct, dtype))


def _drops_pullback_in(n, size: int, when, t, center, radius, strength, ct, dtype):
    """`drops_pullback` over each drop's `(size, size)` window (`size = n`: the whole grid)."""
    falls = (when == t).astype(dtype)
    r = radius.astype(dtype)
    s = strength.astype(dtype) * falls
    i0, j0, dx, dz = _windows(n, size, center, radius, dtype)
    g = jax.vmap(lambda i, j: jax.lax.dynamic_slice(ct.astype(dtype), (i, j), (size, size)))(i0, j0)
    top = 0.25 * jnp.pi**2
    u = top * (dx * dx + dz * dz) / (r * r)[:, None, None]
    cu, slope = cos_sqrt(jnp.minimum(u, top), slope=True)
    g = jnp.where(u < top, g, 0.0)
    a = g * (2.0 * s)[:, None, None] * (cu * slope)
    sums = lambda v: jnp.sum(v, axis=(1, 2))  # noqa: E731
    d_center = jnp.stack([sums(a * dx), sums(a * dz)], -1) * (-2.0 * top / (r * r))[:, None]
    d_radius = sums(a * u) * (-2.0 / r)
    d_strength = sums(g * (cu * cu)) * falls
    return d_center.astype(center.dtype), d_radius.astype(radius.dtype), d_strength.astype(strength.dtype)
