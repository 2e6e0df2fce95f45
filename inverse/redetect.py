"""Re-detecting a missed drop from the residual of a fit that did not match its target.

On pools with many drops and long runs the starts can miss a drop entirely: the fit then
spends one of its drops on an echo or an inner ring elsewhere (every other drop right, the
caustic error 25-40 %). What it missed is still in the residual `target − fit`: the
space-time matched filter (`inverse.init.space_time_drops`, on the coarse stage's water, the
same program as the starts') picks the `PICKS` strongest drops in `1 + target − fit`, and every
fitted drop in turn is replaced by each pick (strength × `STRENGTHS`, fall time shifted by
`SHIFTS` of the filter's age stride; or its sign flipped, `FLIP_SHIFTS`), all candidates scored in one batched forward pass (the
re-seed's program, `inverse.reseed.candidate_losses`, padded to its candidate count so
nothing new compiles). The stage is solved again from the best candidate of each sign (the
pick as found, and flipped) and the better result kept only where its loss is lower.
"""

from __future__ import annotations

import numpy as np

from .params import host_constrain, host_unconstrain

PICKS = 2
"""Residual drops tried (the matched filter's first picks)."""

STRENGTHS = (0.5, 1.0, 2.0)
"""Factors on a pick's fitted strength."""

SHIFTS = (-0.5, 0.0, 0.5)
"""Fall-time shifts of a pick, in units of the matched filter's age stride."""

FLIP_SHIFTS = (-1.5, -1.0, -0.5, 0.5, 1.0, 1.5)
"""Fall-time shifts of a pick with its sign flipped, in units of its radius in water cells:
the filter can pick a drop's look-alike of the other sign, about one radius of updates
earlier or later (`inverse.reseed`); measured on a hard pool (case 4): the re-detected drop
came out a dent 9 updates early where the true one is a bump."""


def residual_target(target: np.ndarray, image: np.ndarray) -> np.ndarray:
    """`1 + target/mean(target) − image/mean(image)` `(R, R)`: the caustic modulation the
    fit did not explain, as a mean-1 image for the matched filter."""
    t = np.asarray(target, np.float64)
    a = np.asarray(image, np.float64)
    return 1.0 + t / t.mean() - (a / a.mean() if a.mean() > 0 else a)


def replacements(theta: np.ndarray, picks: np.ndarray, n: int, steps: int, stride: float,
                 bounds) -> np.ndarray:
    """`(C, M, K)` candidates: `θ` `(M, K)` (`n`² water) with one drop replaced by one pick
    (rows `(x, z, radius, strength, fall_time, …)`), over `STRENGTHS` and (with fall times,
    `K = 5`) `SHIFTS × stride` updates, and with the pick's sign flipped at `FLIP_SHIFTS`
    radii (in cells) of updates; clipped inside `bounds`. Also **returns** `(C,)` flags: which
    candidates carry the pick with its sign flipped."""
    m, kc = theta.shape
    shifts = SHIFTS if kc == 5 else (0.0,)
    flips = FLIP_SHIFTS if kc == 5 else (0.0,)
    lo, hi = (float(v) for v in np.asarray(bounds.strength))
    rlo, rhi = (float(v) for v in np.asarray(bounds.radius))
    c = 0.95 * float(np.asarray(bounds.center))
    out, flipped = [], []
    for row in picks:
        cells = row[2] * n / 2.0
        options = ([(f, sh * stride) for f in STRENGTHS for sh in shifts]
                   + [(-1.0, sh * cells) for sh in flips])
        for j in range(m):
            for f, dt in options:
                t = theta.copy()
                t[j, :2] = np.clip(row[:2], -c, c)
                t[j, 2] = np.clip(row[2], 1.05 * rlo, 0.95 * rhi)
                t[j, 3] = np.clip(f * row[3], 0.95 * lo, 0.95 * hi)
                if kc == 5:
                    t[j, 4] = np.clip(row[4] + dt, 0.0, max(steps - 1, 0))
                out.append(t)
                flipped.append(f < 0)
    return np.asarray(out).reshape(-1, m, kc), np.asarray(flipped, bool)


def redetect(p, k: int, outcome: dict, solve_one, verbose: bool = False):
    """Try problem `p`'s stage-`k` outcome (a `Stages` dict with `z`, `image`, `loss`) with
    one drop replaced by a drop found in its residual; **returns** the re-solved outcome
    where its loss is lower, else `None`."""
    from .starts import filter_candidates
    from .init import AGE_FRAMES
    from .reseed import candidate_count

    run, bounds, steps = p.run, p.bounds, p.steps
    z = np.asarray(outcome["z"], np.float64)
    m, kc = z.shape
    if m == 0:
        return None
    target = run.stages[k]["target_np"]
    resid = residual_target(target, outcome["image"])
    picks = filter_candidates(resid, steps, p.n, p.water, p.optics, p.schedule[0], PICKS,
                              p.fit_time)
    if picks.shape[0] == 0:
        return None
    theta = host_constrain(z, bounds, steps)
    stride = max(1.0, steps / AGE_FRAMES)
    cands, flipped = replacements(theta, picks, p.n, steps, stride, bounds)
    count = candidate_count(m, kc)  # the re-seed's: the same compiled program
    cands, flipped = cands[:count], flipped[:count]
    if cands.shape[0] < count:
        cands = np.concatenate([cands, np.repeat(cands[:1], count - cands.shape[0], axis=0)])
        flipped = np.concatenate([flipped, np.repeat(flipped[:1], count - flipped.shape[0])])
    losses = run.losses(k, host_unconstrain(cands, bounds, steps), np.ones(m))
    losses = np.where(np.isfinite(losses), losses, np.inf)
    # the best candidate of each sign is solved: unsolved, a pick's wrong-sign look-alike can
    # rank first (a hard pool's dent 9 updates early for a bump), and solving decides
    best_out = None
    for group in (~flipped, flipped):
        if not np.any(group & np.isfinite(losses)):
            continue
        best = int(np.argmin(np.where(group, losses, np.inf)))
        out = solve_one(host_unconstrain(cands[best], bounds, steps))
        if verbose:
            print(f"  redetect stage {k}: loss {outcome['loss']:.3e}, best replacement "
                  f"{'flipped ' if flipped[best] else ''}{losses[best]:.3e}, re-solved "
                  f"{out['loss']:.3e}")
        if out["loss"] < (best_out or outcome)["loss"]:
            best_out = out
    return best_out
