"""Ray-marching refracted rays against the environment map (the paper's hit method, refined).

A refracted ray `q(s) = corner + s·t` is under the scene's first surface once its light-space
depth exceeds the environment map's: `f(s) = d(q(s)) − D(u(q(s)), v(q(s))) ≥ 0`, with `D` the
`EnvironmentMap.depth` interpolated bilinearly. The ray's span `[0, s_max]` down to the
scene's lowest point is sampled to the first sample with `f ≥ 0`:

- `refine = 0`: `steps` equal steps, and that sample is the hit (Renou's / the paper's
  fixed-step march: 50 steps);
- `refine > 0`: bracketing, then `refine` safeguarded secant steps (regula falsi; bisection
  where a secant step leaves the bracket) in the bracket between that sample and the one
  before, and the root gets one Newton step with live gradients (its implicit derivative).
  The pool's depth is continuous over light space (every light line meets the convex box
  once), so over the pool alone a secant search from any bracket converges; only the objects
  (spheres, meshes) make the silhouettes that a coarse step can jump. The coarse samples
  therefore cover the objects' range of light-space depths in the environment map
  (`steps − 1` samples, from its shallowest to its deepest object texel), and one last
  sample the rest of the span (`s_max`). On the default scene this range is 0–0.38 of the
  1.03 deep span: 8 + 2 samples match the naive 50-step march's error.

The receiver is the environment map's at the hit's nearest texel. Under flat water a ray runs
along its light line, so `(u, v)` is its corner's exactly, as with exact intersection.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .intersect import bilinear
from .light import ray_chart, to_pixels


def _nearest(field, u, v):
    r = field.shape[-1]
    pj, pi = to_pixels(u, v, r)
    j = jnp.clip(jnp.round(pj), 0, r - 1).astype(jnp.int32)
    i = jnp.clip(jnp.round(pi), 0, r - 1).astype(jnp.int32)
    return field[i, j]


def _closest_depth(receiver, depth, u, v, d):
    """The receiver of whichever of the 2×2 texels around `(u, v)` (those the bilinear depth
    interpolates) lies nearest in light-space depth to the hit's `d` (ties: the nearer surface): at silhouettes the hit
    belongs to the surface whose depth it matched, not to the nearest texel."""
    r = depth.shape[-1]
    pj, pi = to_pixels(u, v, r)
    j0 = jnp.clip(jnp.floor(pj), 0, r - 2).astype(jnp.int32)
    i0 = jnp.clip(jnp.floor(pi), 0, r - 2).astype(jnp.int32)
    best_gap = jnp.full(jnp.shape(d), jnp.inf, depth.dtype)
    best = jnp.full(jnp.shape(d), -1, receiver.dtype)
    for di in (0, 1):
        for dj in (0, 1):
            i, j = i0 + di, j0 + dj
            gap = jnp.where(receiver[i, j] >= 0, jnp.abs(depth[i, j] - d), jnp.inf)
            closer = (gap < best_gap) | ((gap == best_gap) & (depth[i, j] < d))
            best_gap = jnp.where(closer, gap, best_gap)
            best = jnp.where(closer, receiver[i, j], best)
    return best


def _object_span(env, scene, corner, t, t0, s_max):
    """Ray parameters `(lo, hi)` where each ray's light-space depth enters and leaves the
    range of depths of the objects' (spheres', meshes') texels in `env` (clipped to
    `[0, s_max]`; both 0 without objects)."""
    sg = jax.lax.stop_gradient
    is_object = env.receiver >= scene.object_offset
    d_lo = sg(jnp.min(jnp.where(is_object, env.depth, jnp.inf)))
    d_hi = sg(jnp.max(jnp.where(is_object, env.depth, -jnp.inf)))
    any_object = jnp.isfinite(d_lo)
    # d(s) = (corner_y + s·t_y)/t0_y, increasing in s for downward rays.
    rate = jnp.where(t[1] < 0, t[1] / t0[1], 1.0)

    def at(d):
        return jnp.clip((jnp.where(any_object, d, 0.0) - corner[1] / t0[1]) / rate, 0.0, s_max)

    return at(d_lo), at(d_hi)


def march(env, scene, corner, t, entry, steps: int, refine: int):
    """March the rays `corner + s·t` (`(x, y, z)` tuples, `(N+1, N+1)`) against `env`.

    **Returns:** `(blocked_by, u, v, receiver, lands)`: the receiver blocking each corner's
    sun line above the water (shadow layer at its `entry` point, `−1` if none), the hit's
    light-space `(u, v)`, its receiver and whether the ray hit within the scene's depth.
    """
    frame = env.frame
    t0, l = frame.t0, frame.l
    ex, ez = entry
    shadow_receiver = _nearest(env.shadow_receiver, ex, ez)
    shadow_depth = _nearest(env.shadow_depth, ex, ez)
    blocked_by = jnp.where((shadow_receiver >= 0) & (shadow_depth < corner[1] / l[1]), shadow_receiver, -1)

    found_any = env.receiver >= 0
    deepest = jnp.max(jnp.where(found_any, env.depth, 0.0))
    depth_map = jnp.where(found_any, env.depth, 2.0 * deepest + 1.0)
    lowest = jnp.min(jnp.where(found_any, env.position[1], 0.0))
    sg = jax.lax.stop_gradient
    down = t[1] < 0
    s_max = sg(jnp.where(down, (corner[1] - lowest) / jnp.where(down, -t[1], 1.0), 0.0) * 1.02 + 1e-6)

    def f(s):
        u, v, d = ray_chart(corner, t, s, t0)
        depth, du, dv = bilinear(depth_map, u, v)
        return d - depth, (u, v, du, dv)

    if refine == 0:
        # The paper's march: `steps` equal steps over the whole span.
        def sample(k):
            return (k + 1).astype(s_max.dtype) * (s_max / steps)
    else:
        # Bracketing: only the objects can make a root that a secant search from a wide
        # bracket misses (the pool's depth is continuous in light space), so the coarse
        # samples cover the objects' depth range and one last sample the rest of the span.
        lo_s, hi_s = _object_span(env, scene, corner, t, t0, s_max)

        def sample(k):
            last = k == steps - 1
            frac = k.astype(s_max.dtype) / max(steps - 2, 1)
            return jnp.where(last, s_max, lo_s + frac * (hi_s - lo_s))

    # Loop carries are single arrays: with several outputs XLA CPU recomputes the texture
    # lookups once per output (measured 5× slower per step).
    def coarse(k, first):
        return jnp.minimum(first, jnp.where(sg(f(sample(k))[0]) >= 0, k, steps))

    first = jax.lax.fori_loop(0, steps, coarse, jnp.full(jnp.shape(s_max), steps, jnp.int32))
    found = first < steps
    k_hit = jnp.minimum(first, steps - 1)
    hi = sample(k_hit)
    lo = jnp.where(k_hit > 0, sample(jnp.maximum(k_hit - 1, 0)), 0.0)
    if refine == 0:
        s = hi
    else:
        live = s_max.ravel()[0] == s_max.ravel()[0]  # true, and not a constant XLA could fold
        def secant(_, c):
            lo, hi, flo, fhi = c
            denom = fhi - flo
            sn = lo - flo * (hi - lo) / jnp.where(denom > 0, denom, 1.0)
            ok = (denom > 0) & (sn > lo) & (sn < hi)
            sn = jnp.where(ok, sn, 0.5 * (lo + hi))
            # Evaluated once into a buffer (a conditional XLA does not fuse across), not once
            # per consumer below.
            fn = jax.lax.cond(live, lambda x: sg(f(x)[0]), jnp.zeros_like, sn)
            above = fn < 0
            return jnp.stack([jnp.where(above, sn, lo), jnp.where(above, hi, sn), jnp.where(above, fn, flo),
                              jnp.where(above, fhi, fn)])

        init = jnp.stack([lo, hi, sg(f(lo)[0]), sg(f(hi)[0])])
        lo, hi, flo, fhi = jax.lax.fori_loop(0, refine, secant, init)
        denom = fhi - flo
        s_star = jnp.where(denom > 0, lo - flo * (hi - lo) / jnp.where(denom > 0, denom, 1.0), hi)
        s_star = sg(jnp.clip(s_star, lo, hi))
        fs, (u, v, du, dv) = f(s_star)
        # df/ds at the root (frozen): d(light depth)/ds − ∇D · d(u, v)/ds.
        r = t[1] / t0[1]
        slope = sg(r - du * (t[0] - t0[0] * r) - dv * (t[2] - t0[2] * r))
        s = s_star - fs / jnp.where(jnp.abs(slope) > 1e-12, slope, 1.0)
    u, v, d = ray_chart(corner, t, s, t0)
    receiver = _closest_depth(env.receiver, env.depth, u, v, sg(d))
    return blocked_by, u, v, receiver, found & down & (receiver >= 0)
