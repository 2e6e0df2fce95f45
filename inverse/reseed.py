"""Re-seeding a drop fit out of a wrong-sign or wrong-strength local minimum.

A drop started with the wrong sign converges to the ring pattern's nearest look-alike: a dent a
few updates later mimics a bump, and the solver cannot cross the barrier between them (every
centre right, caustic error 30-50 %). After a stage's solve, `reseed` tries, for every drop on
its own, its sign flipped and its strength rescaled at fall times shifted by fractions of the
drop's radius (in cells, `RESEED_SHIFTS`), all other drops as fitted, evaluated in one batched forward pass
(`candidate_losses`); the drops whose best candidate lowers the loss are replaced and the
stage solved again, kept only where that lowers the stage's loss.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._programs import program
from .losses import residual as image_residual
from .params import host_constrain, host_unconstrain

RESEED_SHIFTS = (-1.5, -1.25, -1.0, -0.75, -0.5, -0.25, 0.0, 0.25, 0.5, 0.75, 1.0, 1.25, 1.5)
"""Fall-time shifts of a re-seeded drop, in units of its radius in water cells (the rings
travel about one cell per update at the paper's coupling). On the hard pools a wrong-sign
drop sat one radius later than the true one; the solve refines between the shifts)."""

RESEED_FLIPS = (0.5, 1.0, 2.0)
"""Strength factors of the sign-flipped candidates, each at every `RESEED_SHIFTS`."""

RESEED_SCALES = (0.5, 2.0)
"""Strength factors of the same-sign candidates (at the fitted fall time)."""

RESEED_GAIN = 0.02
"""A candidate is tried only when it lowers the stage loss by at least this fraction of the
current loss."""

RESEED_ROUNDS = 2
"""At most this many re-seed and re-solve rounds per stage."""

BATCH = 32
"""Candidates rendered together (`jax.lax.map` batches)."""


def _candidate_losses(zs, mask, target, blur_m, water, optics, bounds, level, config):
    """`(C,)` stage losses `sum(residual²)` of the `(C, M, K)` unconstrained candidates."""
    from ._stages import stage_image

    def one(z):
        img = stage_image(z, mask, blur_m, water, optics, bounds, level, config)
        r = image_residual(img, target, brightness_independent=config.brightness_independent)
        return jnp.sum(r * r)

    return jax.lax.map(one, zs, batch_size=BATCH)


candidate_losses = program("candidate_losses", _candidate_losses)
"""`_candidate_losses` compiled (one program per stage shape and candidate count; kept across
runs where JAX's persistent cache is on, `inverse._programs`)."""


def candidate_count(m: int, columns: int) -> int:
    """`C` of `candidates` for `m` drops with `columns` (4, or 5 with fall times)."""
    shifts = len(RESEED_SHIFTS) if columns == 5 else 1
    return m * (len(RESEED_FLIPS) * shifts + len(RESEED_SCALES))


def candidates(theta: np.ndarray, n: int, steps: int, bounds) -> tuple[np.ndarray, np.ndarray]:
    """Per-drop alternatives of the physical `θ` `(M, K)` (`n`² water, `steps` updates):
    `(C, M, K)` candidates, each `θ` with one drop changed, and `(C,)` the drop changed:
    per drop its sign flipped (`RESEED_FLIPS` × `RESEED_SHIFTS`; shifts only where fall times
    are fitted, `K = 5`) and its strength rescaled (`RESEED_SCALES`)."""
    m, kc = theta.shape
    shifts = RESEED_SHIFTS if kc == 5 else (0.0,)
    options = ([(-f, sh) for f in RESEED_FLIPS for sh in shifts]
               + [(f, 0.0) for f in RESEED_SCALES])
    lo, hi = (float(v) for v in np.asarray(bounds.strength))
    out, who = [], []
    for j in range(m):
        cells = theta[j, 2] * n / 2.0
        for scale, shift in options:
            t = theta.copy()
            t[j, 3] = np.clip(scale * theta[j, 3], 0.95 * lo, 0.95 * hi)
            if kc == 5:
                t[j, 4] = np.clip(theta[j, 4] + shift * cells, 0.0, max(steps - 1, 0))
            out.append(t)
            who.append(j)
    return np.asarray(out), np.asarray(who)


def reseed(p, k: int, z: np.ndarray, loss: float, solve_one, verbose: bool = False):
    """Re-seed the drops of problem `p`'s stage-`k` solution `z` (unconstrained `(M, K)`,
    loss `loss`) and solve again (`solve_one(z)` → a `Stages` outcome dict); **returns** the
    best outcome dict found, or `None` when nothing lowered the loss."""
    run, bounds, steps = p.run, p.bounds, p.steps
    best = None
    for round_ in range(RESEED_ROUNDS):
        theta = host_constrain(z, bounds, steps)
        if theta.shape[0] == 0:
            return best
        cands, who = candidates(theta, p.n, steps, bounds)
        zc = host_unconstrain(cands, bounds, steps)
        losses = run.losses(k, zc, np.ones(theta.shape[0]))
        losses = np.where(np.isfinite(losses), losses, np.inf)
        # per drop: its best candidate, kept where it lowers the loss enough
        picks = []
        for j in range(theta.shape[0]):
            idx = np.flatnonzero(who == j)
            i = idx[int(np.argmin(losses[idx]))]
            if losses[i] < (1 - RESEED_GAIN) * loss:
                picks.append((losses[i], i, j))
        if verbose:
            print(f"  reseed stage {k} round {round_}: loss {loss:.3e}, "
                  f"{len(picks)} drops improve: " + ", ".join(
                      f"drop {j} {l_:.3e}" for l_, _, j in sorted(picks)))
        if not picks:
            return best
        picks.sort()
        new = theta.copy()
        for _, i, j in picks:
            new[j] = cands[i][j]
        z_new = host_unconstrain(new, bounds, steps)
        out = solve_one(z_new)
        if len(picks) > 1:  # drops interact: also the single best change alone
            single = host_unconstrain(cands[picks[0][1]], bounds, steps)
            alone = solve_one(single)
            if alone["loss"] < out["loss"]:
                out = alone
        if verbose:
            print(f"  reseed stage {k} round {round_}: re-solved loss {out['loss']:.3e}")
        if not out["loss"] < loss:
            return best
        best, z, loss = out, out["z"], out["loss"]
    return best
