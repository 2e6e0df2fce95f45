"""Starting points for drop fits: a matched filter on the target's caustic modulation.

For small drops the caustic is nearly linear in the heights and, away from the walls, nearly
translation-invariant: `target − 1 ≈ Σ_m s_m · T_r(x − c_m)` with `T_r` the modulation of a
unit-strength drop of radius `r` at the pool's centre. Greedy matching pursuit over a few
template radii (FFT cross-correlation, numpy/scipy, no tracing) picks centre, sign and
strength of one drop at a time and subtracts its template. The fits then refine these.
"""

from __future__ import annotations

import numpy as np

TEMPLATE_RADII = (0.06, 0.12, 0.2)
"""Template drop radii, world units."""

TEMPLATE_STRENGTH = 0.01
"""Strength of the template drop (small: the linear regime), world units."""


def _place(template: np.ndarray, di: int, dj: int) -> np.ndarray:
    """`template` shifted by `(di, dj)` pixels, zero-filled."""
    r = template.shape[0]
    out = np.zeros_like(template)
    si, sj = slice(max(0, di), min(r, r + di)), slice(max(0, dj), min(r, r + dj))
    ti, tj = slice(max(0, -di), min(r, r - di)), slice(max(0, -dj), min(r, r - dj))
    out[si, sj] = template[ti, tj]
    return out


def matched_drops(target: np.ndarray, templates: dict, n_drops: int, bounds, *,
                  center_limit: float = 0.85, separation: float = 0.15) -> np.ndarray:
    """Greedy matching pursuit: `(n_drops, 4)` rows `(x, z, radius, strength)`.

    **Arguments:** `target`, `(R, R)` with mean 1; `templates`, `{radius: (R, R) modulation per
    unit strength of a drop at the pool centre}`; `bounds`, an `inverse.Bounds`;
    `separation`, world units: a new pick keeps this far from earlier ones (the subtraction is
    only linear, so a strong drop leaves residue at its own place).
    """
    from scipy.signal import fftconvolve

    r = target.shape[0]
    resid = np.asarray(target, np.float64) - 1.0
    pix = 2.0 / r
    centers = -1 + (np.arange(r) + 0.5) * pix
    mask = np.abs(centers) <= center_limit
    mask = mask[:, None] & mask[None, :]
    zz, xx = np.meshgrid(centers, centers, indexing="ij")
    # The template's drop sits at world (0, 0): pixel r/2 - 0.5.
    c0 = r / 2 - 0.5
    rows = []
    for _ in range(n_drops):
        best = None
        for radius, t in templates.items():
            energy = float(np.sum(t * t))
            if energy <= 0:
                continue
            corr = fftconvolve(resid, t[::-1, ::-1], mode="same")
            # fftconvolve 'same' centres the kernel at index r // 2.
            score = np.where(mask, corr * corr / energy, -np.inf)
            k = int(np.argmax(score))
            i, j = divmod(k, r)
            if best is None or score[i, j] > best[0]:
                best = (score[i, j], i, j, radius, corr[i, j] / energy)
        if best is None:
            rows.append((0.0, 0.0, TEMPLATE_RADII[1], 0.0))
            continue
        _, i, j, radius, amp = best
        # Shift from the template's centre pixel to (i, j) (half-pixel offsets for even R).
        x, z = -1 + (j - (r // 2) + c0 + 0.5) * pix, -1 + (i - (r // 2) + c0 + 0.5) * pix
        lo, hi = (float(v) for v in np.asarray(bounds.strength))
        s = float(np.clip(amp, 0.9 * lo, 0.9 * hi))
        rows.append((x, z, radius, s))
        mask = mask & ((xx - x) ** 2 + (zz - z) ** 2 > separation**2)
        resid = resid - amp * _place(templates[radius], i - r // 2, j - r // 2)
    return np.asarray(rows, np.float64)


def jitter(theta: np.ndarray, count: int, bounds, rng: np.random.Generator, *,
           center: float = 0.04, radius: float = 0.25, strength: float = 0.2) -> np.ndarray:
    """`count` perturbed copies `(count, M, K)` of `theta` (the first is `theta` itself)."""
    out = np.repeat(theta[None], count, axis=0).astype(np.float64)
    if count > 1:
        m = theta.shape[0]
        out[1:, :, :2] += rng.normal(0, center, (count - 1, m, 2))
        out[1:, :, 2] *= np.exp(rng.normal(0, radius, (count - 1, m)))
        out[1:, :, 3] *= np.exp(rng.normal(0, strength, (count - 1, m)))
    c = float(bounds.center)
    out[..., :2] = np.clip(out[..., :2], -0.9 * c, 0.9 * c)
    lo, hi = (float(v) for v in np.asarray(bounds.radius))
    out[..., 2] = np.clip(out[..., 2], lo * 1.05, hi * 0.95)
    lo, hi = (float(v) for v in np.asarray(bounds.strength))
    out[..., 3] = np.clip(out[..., 3], 0.95 * lo, 0.95 * hi)
    return out


def random_drops(n_drops: int, bounds, rng: np.random.Generator, *, steps: int | None = None):
    """Random drops `(M, 4)` (or `(M, 5)` with fall times in `[0, steps)`): centres in ±0.7."""
    m = n_drops
    rows = np.stack(
        [
            rng.uniform(-0.7, 0.7, m),
            rng.uniform(-0.7, 0.7, m),
            np.full(m, np.sqrt(float(bounds.radius[0]) * float(bounds.radius[1]))),
            rng.choice([-1.0, 1.0], m) * 0.25 * float(np.max(np.abs(np.asarray(bounds.strength)))),
        ],
        axis=1,
    )
    if steps is not None:
        rows = np.concatenate([rows, rng.uniform(0, max(steps - 1, 0), (m, 1))], axis=1)
    return rows
