"""Refinement of a sampled heightfield by its cubic B-spline interpolant (for `floor_caustics`).

The water is an `(N, N)` grid of samples at cell centres; the smooth surface they stand for is
their C² cubic B-spline interpolant with half-sample symmetric (mirrored) extension about the
pool edge (`analytic.Interpolated`, what the reference tracer traces for sampled heights).
`refine(h, f)` evaluates that interpolant at the cell centres of the `(f·N, f·N)` grid over
the same square, so that the caustic kernels see the curvature between the samples instead of
the bilinear mesh through them.

The interpolant's prefilter (the inverse of `(1, 4, 1) / 6`) decays as `(√3 − 2)^|k|`; it is
truncated at `TAPS` samples a side (`0.268^12 ≈ 1.4e-7` relative), so each output phase is a
fixed FIR filter of `2·TAPS + 4` taps, applied separably on the mirrored samples: linear,
cheap (shifted slices XLA fuses), exact for constants (flat water stays exactly flat).
"""

from __future__ import annotations

import functools
import math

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


def _refine_axis(h, factor: int, axis: int):
    n = h.shape[axis]
    phases = filters(factor)
    pad = max(max(-f, f + len(w) - 1) for f, w in phases)
    # Half-sample symmetric extension, as many times as needed for tiny grids.
    ext = h
    while ext.shape[axis] < n + 2 * pad:
        ext = jnp.concatenate([jnp.flip(ext, axis), ext, jnp.flip(ext, axis)], axis)
    start = (ext.shape[axis] - n) // 2
    outs = []
    for first, w in phases:
        acc = 0.0
        for e, c in enumerate(w):
            lo = start + first + e
            acc = acc + c * _slice(ext, lo, n, axis)
        outs.append(acc)
    stacked = jnp.stack(outs, axis=axis + 1)  # (…, n, factor, …)
    shape = list(h.shape)
    shape[axis] = n * factor
    return stacked.reshape(shape)


def _slice(a, start: int, size: int, axis: int):
    index = [slice(None)] * a.ndim
    index[axis] = slice(start, start + size)
    return a[tuple(index)]


def refine(height, factor: int):
    """`(N, N)` cell-centre heights → `(factor·N, factor·N)` heights of their cubic B-spline
    interpolant (mirrored at the pool edge) at the finer grid's cell centres; world units.
    `factor` is a static integer ≥ 1 (1 returns `height` itself)."""
    if factor == 1:
        return height
    return _refine_axis(_refine_axis(height, factor, 1), factor, 0)
