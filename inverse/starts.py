"""Starts of a droplet fit: drop candidates from the target's rings (circle Hough transform)
or from the space-time matched filter, and the physical starts `(S, M, 4|5)` that
`inverse.fit_drops` begins from (`init`: "auto", "rings", "matched", "random", Drops or an
array)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

import jaxcaustics as jc

from . import init as _init
from ._stages import stage_water
from .model import render_drops
from .params import check_theta
from .rings import ring_drops
from .targets import resample


START_RADIUS = 0.1
"""Drop radius (world units) of ring-detection starts (the rings do not tell it)."""

START_STRENGTH = 0.02
"""|strength| (world units) of ring-detection starts; the first start gives each drop the
sign (and fall time) that scores best (`ring_candidates`), the second flips every sign, further
ones flip signs at random."""


CANDIDATE_POOL = 4
"""Ring-detection starts score up to `M + CANDIDATE_POOL` (and at least `2M`) distinct ring
centres by `inverse.init.fall_time_scores` and keep the `M` best: interference blobs and
inner rings score low against a real drop's whole ring system."""


def ring_candidates(target, steps, n, water, optics, stage, limit, fit_time=True):
    """Drop candidates from the rings, best first: `(K, 5)` rows `(x, z, fall_time, sign,
    score)` and `(K,)` the best fall time of the other sign.

    Centres come from the circle Hough transform (`inverse.rings.ring_drops`, at most
    `limit`); fall time and sign from `inverse.init.fall_time_scores` on the water and map of
    `stage` `(R, σ, f)` (the coarse stage of the fit: `n/f` water, `steps/f` updates); with
    `fit_time=False` only the sign is scored, at the run's full age."""
    coupling = float(np.asarray(water.coupling))
    found = ring_drops(target, None, steps, n, coupling=coupling, radius=START_RADIUS)[:limit]
    k = found.shape[0]
    if k == 0:
        return np.zeros((0, 5)), np.zeros(0)
    rk, _, fk = stage
    steps_c = max(1, round(steps / fk)) if steps else 0
    t = resample(target, rk)
    (fall, sign, score), all_scores = _init.fall_time_scores(
        t, found[:, :2], steps_c, n // fk, water=stage_water(water, fk), optics=optics,
        radius=START_RADIUS, strength=START_STRENGTH)
    if all_scores.shape[1] == 0:  # no updates: nothing to score
        rows = np.column_stack([found, np.ones(k), np.zeros(k)])
        return rows, found[:, 2].copy()
    stride = steps_c // all_scores.shape[1]
    if not fit_time:  # pinned at update 0: only the full age counts
        last = all_scores[:, -1, :]
        sign = np.where(last[:, 0] >= last[:, 1], 1.0, -1.0)
        score = last.max(axis=1)
        fall = np.zeros(k)
        other = np.zeros(k)
    else:
        other_idx = np.where(sign > 0, 1, 0)
        age = (np.argmax(all_scores[np.arange(k), :, other_idx], axis=1) + 1) * stride
        other = np.clip((steps_c - age) * fk, 0, max(steps - 1, 0)).astype(np.float64)
        fall = np.clip(fall * fk, 0, max(steps - 1, 0))
    rows = np.column_stack([found[:, :2], fall, sign, score])
    order = np.argsort(-score, kind="stable")
    return rows[order], other[order]


def filter_candidates(target, steps, n, water, optics, stage, limit, fit_time=True):
    """Drop candidates from the space-time matched filter (`inverse.init.space_time_drops`
    on the water of `stage` `(R, σ, f)`, the fit's coarse stage), in the order picked:
    `(K, 6)` rows `(x, z, radius, strength, fall_time, score)`, `K ≤ limit`."""
    _, _, fk = stage
    steps_c = max(1, round(steps / fk)) if steps else 0
    rows = _init.space_time_drops(target, limit, steps_c, n // fk, water=stage_water(water, fk),
                                  optics=optics, strength=START_STRENGTH,
                                  last_age_only=not fit_time)
    if not fit_time:
        rows[:, 4] = 0.0
    rows[:, 4] = np.clip(rows[:, 4] * steps / max(steps_c, 1), 0, max(steps - 1, 0))
    return rows


def _filter_starts(target, n_drops, count, n, steps, water, optics, stage, bounds, fit_time,
                   rng, rows=None):
    """`(count, M, 4|5)` starts from the space-time matched filter (`filter_candidates`):
    the first as picked, further ones with fall times shifted by a few updates and signs of
    the weakest picks flipped at random; drops it does not find start at random places."""
    m = n_drops
    if rows is None:
        rows = filter_candidates(target, steps, n, water, optics, stage, m, fit_time)
    base = np.zeros((m, 5))
    base[:, 2], base[:, 3] = START_RADIUS, START_STRENGTH
    k = min(m, rows.shape[0])
    base[:k] = rows[:k, :5]
    lo, hi = (float(v) for v in np.asarray(bounds.strength))
    mag = np.clip(np.abs(base[:, 3]), 0.3 * START_STRENGTH, 3 * START_STRENGTH)
    base[:, 3] = np.where(base[:, 3] < 0, -mag, mag)
    if k < m:
        base[k:, :2] = rng.uniform(-0.6, 0.6, (m - k, 2))
        base[k:, 4] = 0.25 * steps
    out = np.repeat(base[None], count, axis=0)
    spread = max(1.0, steps / (2.0 * _init.AGE_FRAMES))
    for s in range(1, count):
        out[s, :, 4] += rng.normal(0, 2 * spread, m)
        out[s, :, :2] += rng.normal(0, 0.01, (m, 2))
        flip = rng.uniform(size=m) < 0.25
        out[s, flip, 3] *= -1
    c = 0.9 * float(bounds.center)
    out[..., :2] = np.clip(out[..., :2], -c, c)
    out[..., 2] = np.clip(out[..., 2], 1.05 * float(bounds.radius[0]), 0.95 * float(bounds.radius[1]))
    out[..., 3] = np.clip(out[..., 3], 0.95 * lo, 0.95 * hi)
    out[..., 4] = np.clip(out[..., 4], 0.0, max(steps - 1, 0))
    return out if fit_time else out[..., :4]


def _ring_starts(target, n_drops, count, n, steps, water, optics, stage, bounds, fit_time, rng,
                 candidates=None):
    """`(count, M, 4|5)` starts from the rings (`ring_candidates`): the first with each
    drop's best sign and fall time, the second with every sign flipped (and that sign's best
    fall time), further ones mixing the two at random; drops the rings miss start at random
    places."""
    m = n_drops
    if candidates is None:
        candidates = ring_candidates(target, steps, n, water, optics, stage,
                                     max(2 * m, m + CANDIDATE_POOL), fit_time)
    rows, other = candidates
    base = np.zeros((m, 5))
    base[:, 2], base[:, 3] = START_RADIUS, START_STRENGTH
    k = min(m, rows.shape[0])
    base[:k, [0, 1, 4]] = rows[:k, :3]
    base[:k, 3] = rows[:k, 3] * START_STRENGTH
    alt = base[:, 4].copy()
    alt[:k] = other[:k]
    if k < m:
        base[k:, :2] = rng.uniform(-0.6, 0.6, (m - k, 2))
        base[k:, 4] = 0.25 * steps
    out = np.repeat(base[None], count, axis=0)
    for s in range(1, count):
        flip = np.ones(m, bool) if s == 1 else rng.uniform(size=m) < 0.5
        out[s, flip, 3] *= -1
        out[s, flip, 4] = alt[flip]
        if s > 1:
            out[s, :, :2] += rng.normal(0, 0.01, (m, 2))
    c = 0.9 * float(bounds.center)
    out[..., :2] = np.clip(out[..., :2], -c, c)
    out[..., 4] = np.clip(out[..., 4], 0.0, max(steps - 1, 0))
    return out if fit_time else out[..., :4]


def _init_thetas(init, target, n_drops, count, n, steps, water, optics, bounds, fit_time, rng,
                 dtype, stage):
    """Physical starts `(S, M, 4|5)` from `init` ("auto", "rings", "matched", "random", Drops
    or an array)."""
    k = 5 if fit_time else 4
    if isinstance(init, str):
        if init == "auto":
            return _filter_starts(target, n_drops, count, n, steps, water, optics, stage, bounds,
                                  fit_time, rng)
        if init == "rings":
            return _ring_starts(target, n_drops, count, n, steps, water, optics, stage, bounds,
                                fit_time, rng)
        if init == "random":
            theta = _init.random_drops(n_drops, bounds, rng, steps=steps if fit_time else None)
            return _init.jitter(theta, count, bounds, rng)
        # "matched": today's matched filter (drops at step 0)
        r = target.shape[0]
        templates = {}
        for radius in _init.TEMPLATE_RADII:
            if not float(bounds.radius[0]) <= radius <= float(bounds.radius[1]):
                continue
            th = jnp.asarray([[0.0, 0.0, radius, _init.TEMPLATE_STRENGTH]], dtype)
            img = np.asarray(render_drops(th, n, steps, water, optics, r), np.float64)
            templates[radius] = (img - img.mean()) / _init.TEMPLATE_STRENGTH
        theta = _init.matched_drops(target, templates, n_drops, bounds)
        if fit_time:
            theta = np.concatenate([theta, np.zeros((n_drops, 1))], axis=1)
        return _init.jitter(theta, count, bounds, rng)
    if isinstance(init, jc.Drops):
        cols = [np.asarray(init.center), np.asarray(init.radius)[:, None],
                np.asarray(init.strength)[:, None]]
        if fit_time:
            cols.append(np.asarray(init.step, np.float64)[:, None])
        theta = np.concatenate(cols, axis=1)
    else:
        theta = np.asarray(init, np.float64)
        if theta.ndim == 2 and theta.shape[1] == 4 and fit_time:
            theta = np.concatenate([theta, np.zeros((theta.shape[0], 1))], axis=1)
    theta = check_theta("init", theta, bounds, steps)
    if theta.shape != (n_drops, k):
        raise ValueError(f"init must describe n_drops={n_drops} drops, shape ({n_drops}, {k}), "
                         f"got {theta.shape}")
    return _init.jitter(theta, count, bounds, rng)


INITS = ("auto", "rings", "matched", "random")
