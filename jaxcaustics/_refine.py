"""Refinement of a sampled heightfield by its cubic B-spline interpolant (for `floor_caustics`).

The water is an `(N, N)` grid of samples at cell centres; the smooth surface they stand for is
their C² cubic B-spline interpolant with half-sample symmetric (mirrored) extension about the
pool edge (`analytic.Interpolated`, what the reference tracer traces for sampled heights).
`refine(h, f)` evaluates that interpolant at the cell centres of the `(f·N, f·N)` grid over
the same square, so that the caustic kernels see the curvature between the samples instead of
the bilinear mesh through them.

The interpolant's prefilter (the inverse of `(1, 4, 1) / 6`) decays as `(√3 − 2)^|k|`; it is
truncated at `TAPS` samples a side (`0.268^12 ≈ 1.4e-7` relative), so each output phase is a
fixed FIR filter of `2·TAPS + 4` taps. Mirrored and assembled, the filters are one
`(f·N, N)` matrix `W` (numpy, cached per shape), and the refinement is `W · h · Wᵀ`: two
matrix products, linear in both modes of differentiation (the jvp and the transpose are
matrix products too), at full float32 precision on every backend. Flat water (zeros) stays
exactly flat, and each row of `W` sums to 1 (constants stay constant).

Measured against the FIR filters as sums of shifted slices with a hand-written transpose
(the previous version, reverse mode only), 2 CPU cores: forward 0.45 vs 1.06 ms at 128²
and 7.9 vs 11.9 ms at 256², the gradient no slower, and it compiles in 0.1-0.2 s instead of
1.1-1.5 s.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

TAPS = 12
"""Prefilter taps kept on each side of a sample."""


def _bspline(x):
    x = abs(x)
    if x < 1:
        return (4 - 6 * x * x + 3 * x**3) / 6
    if x < 2:
        return (2 - x) ** 3 / 6
    return 0.0


@functools.lru_cache(maxsize=None)
def filters(factor: int) -> tuple[tuple[int, tuple[float, ...]], ...]:
    """Per output phase `q = 0 … factor − 1` (fine sample `factor·k + q` of coarse sample `k`):
    `(first, weights)`, the weights of coarse samples `k + first … k + first + len − 1`,
    normalised to sum to exactly 1 in float64."""
    z = math.sqrt(3.0) - 2.0
    inverse = {d: math.sqrt(3.0) * z ** abs(d) for d in range(-TAPS, TAPS + 1)}
    out = []
    for q in range(factor):
        offset = (q + 0.5) / factor - 0.5  # fine centre, in coarse samples from sample k
        weights = {}
        for j in range(-2, 3):
            b = _bspline(offset - j)
            if b == 0.0:
                continue
            for d, c in inverse.items():  # c_{k+j} = Σ_d inverse[d] · h_{k+j−d}
                weights[j - d] = weights.get(j - d, 0.0) + b * c
        first, last = min(weights), max(weights)
        w = np.array([weights.get(e, 0.0) for e in range(first, last + 1)])
        out.append((first, tuple(w / w.sum())))
    return tuple(out)


@functools.lru_cache(maxsize=None)
def matrix(n: int, factor: int) -> np.ndarray:
    """`(factor·n, n)` float64 weights: row `factor·k + q` holds the filter of phase `q` at
    coarse sample `k` (`filters`), its taps past the edges mirrored back (half-sample
    symmetric, as often as needed for tiny grids)."""
    w = np.zeros((factor * n, n))
    k = np.arange(n)[:, None]
    for q, (first, weights) in enumerate(filters(factor)):
        m = (k + first + np.arange(len(weights))) % (2 * n)
        np.add.at(w, (factor * k + q, np.where(m < n, m, 2 * n - 1 - m)), np.asarray(weights))
    return w


def refine(height, factor: int):
    """`(N, N)` cell-centre heights → `(factor·N, factor·N)` heights of their cubic B-spline
    interpolant (mirrored at the pool edge) at the finer grid's cell centres; world units.
    `factor` is a static integer ≥ 1 (1 returns `height` itself). Differentiable in both
    modes (linear: two matrix products)."""
    if factor == 1:
        return height
    w = jnp.asarray(matrix(height.shape[-1], factor), height.dtype)
    precision = jax.lax.Precision.HIGHEST
    return jnp.matmul(jnp.matmul(w, height, precision=precision), w.T, precision=precision)
