"""Refinement of a sampled heightfield by its cubic B-spline interpolant (for `floor_caustics`).

The water is an `(N, N)` grid of samples at cell centres; the smooth surface they stand for is
their C² cubic B-spline interpolant with half-sample symmetric (mirrored) extension about the
pool edge (`analytic.Interpolated`, what the reference tracer traces for sampled heights).
`refine(h, f)` evaluates that interpolant at the cell centres of the `(f·N, f·N)` grid over
the same square, so that the caustic kernels see the curvature between the samples instead of
the bilinear mesh through them.

The interpolant's prefilter (the inverse of `(1, 4, 1) / 6`) decays as `(√3 − 2)^|k|`; it is
truncated at `TAPS` samples a side (`0.268^12 ≈ 1.4e-7` relative), so each output phase is a
fixed FIR filter of `2·TAPS + 4` taps, applied separably on the mirrored samples as sums
of shifted slices: linear, with a hand-written transpose (cheap reverse mode; no forward
mode), and flat water (zeros) stays exactly flat.
"""

from __future__ import annotations

import functools
import math

import jax.numpy as jnp
import numpy as np
import jax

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
def _kernel(factor: int):
    """`(factor, taps)` FIR weights (numpy), phase by phase over a common tap range, and the
    range's first and last offsets."""
    phases = filters(factor)
    first = min(f for f, _ in phases)
    last = max(f + len(w) - 1 for f, w in phases)
    k = np.zeros((factor, last - first + 1))
    for q, (f, w) in enumerate(phases):
        k[q, f - first:f - first + len(w)] = w
    return k, first, last


def _extend(h, before: int, after: int):
    """`h` extended along its last axis by `before` and `after` samples, half-sample
    symmetrically (mirrored about the edges, as often as needed for tiny grids)."""
    n = h.shape[-1]
    ext = h
    while ext.shape[-1] < n + 2 * max(before, after):
        ext = jnp.concatenate([jnp.flip(ext, -1), ext, jnp.flip(ext, -1)], -1)
    start = (ext.shape[-1] - n) // 2
    return ext[:, start - before:start + n + after]


def _correlate(ext, kernel, n: int):
    """`out[q][:, k] = Σ_e kernel[q, e] · ext[:, k + e]`, `k < n`: sums of shifted slices (one
    fused loop per phase)."""
    return [sum(float(c) * ext[:, e:e + n] for e, c in enumerate(row) if c != 0.0) for row in kernel]


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def _refine_rows(h, factor: int):
    """Refine along the last axis: `(M, N)` → `(M, factor·N)`; each phase an FIR filter
    (`_kernel`) over the mirrored samples. Custom VJP: the transpose is the flipped filter
    over the zero-padded cotangent, then the mirror folded back (XLA's own transpose of the
    shifted slices, pads fused into pads, compiled for minutes and ran slowly)."""
    n = h.shape[-1]
    kernel, first, last = _kernel(factor)
    phases = _correlate(_extend(h, -first, last), kernel, n)
    return jnp.stack(phases, -1).reshape(h.shape[0], n * factor)


def _refine_rows_fwd(h, factor):
    return _refine_rows(h, factor), h


def _refine_rows_bwd(factor, h, g):
    n = h.shape[-1]
    kernel, first, last = _kernel(factor)
    taps = kernel.shape[1]
    g = g.reshape(h.shape[0], n, factor)
    # ct_ext[:, j] = Σ_q Σ_e kernel[q, e] · g_q[:, j − e]
    ct_ext = 0.0
    for q in range(factor):
        padded = jnp.pad(g[..., q], ((0, 0), (taps - 1, taps - 1)))
        width = n + taps - 1
        ct_ext = ct_ext + sum(float(c) * padded[:, taps - 1 - e:taps - 1 - e + width]
                              for e, c in enumerate(kernel[q]) if c != 0.0)
    _, fold = jax.vjp(lambda x: _extend(x, -first, last), h)
    return fold(ct_ext.astype(h.dtype))


_refine_rows.defvjp(_refine_rows_fwd, _refine_rows_bwd)


def refine(height, factor: int):
    """`(N, N)` cell-centre heights → `(factor·N, factor·N)` heights of their cubic B-spline
    interpolant (mirrored at the pool edge) at the finer grid's cell centres; world units.
    `factor` is a static integer ≥ 1 (1 returns `height` itself)."""
    if factor == 1:
        return height
    return _refine_rows(_refine_rows(height, factor).T, factor).T
