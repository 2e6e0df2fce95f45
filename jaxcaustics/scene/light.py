"""Light space: the sun's orthographic frame, bent at the water's rest plane.

Above the water the sun's light travels along `l` (the unit sun direction); under flat water
along `t0`, `l` refracted through the flat surface (normal `(0, 1, 0)`). A *light line* is the
sun line down to `y = 0`, continued along `t0` below it; every light line crosses the entry
plane `y = 0` once, and that crossing `(u, 0, v)` is the line's light-space coordinate. The
chart of a point `p`:

- under water (`p` reached by refracted light): `u = p_x − p_y·t0_x/t0_y`,
  `v = p_z − p_y·t0_z/t0_y`, light-space depth `d = p_y/t0_y` (distance along `t0` below the
  entry plane, > 0);
- above water (`p` lit directly): the same along `l`, with `d = p_y/l_y` (< 0).

This is an orthographic frame along `t0` (resp. `l`) with a sheared basis: lines of constant
`(u, v)` are light lines, and equal `(u, v)` areas carry equal flux of the unobstructed beam
(the flux of a flat-water beam per entry-plane area is uniform). Light maps are `(R, R)` over
`u, v ∈ [−1, 1]` (the pool square through which the light enters; row along `v`, texel
centres as in `jaxcaustics.grid`). Under a vertical sun `(u, v) = (x, z)`; over a flat floor
`(u, v)` is the floor's `(x, z)` shifted by `depth·(t0_x, t0_z)/t0_y`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from .. import grid
from ..optics import refract_components


class LightFrame(eqx.Module):
    """The sun `l` and the flat-water refracted direction `t0`, each an `(x, y, z)` tuple of
    scalars (unit vectors, pointing the way light travels)."""

    l: tuple
    t0: tuple

    def below(self, p):
        """Chart `(u, v, d)` of under-water points `p` (`(x, y, z)` tuple)."""
        return chart(p, self.t0)

    def above(self, p):
        """Chart `(u, v, d)` of points lit directly by the sun."""
        return chart(p, self.l)


def light_frame(light_dir, ior) -> LightFrame:
    """`LightFrame` of a `(3,)` sun direction (any length) and a scalar `ior`."""
    light = jnp.asarray(light_dir)
    light = light / jnp.sqrt(jnp.sum(light * light))
    l = (light[0], light[1], light[2])
    one = jnp.ones_like(light[1])
    # The same arithmetic as the water corners' refraction (normal (−0, 1, −0) of zero slopes),
    # so that flat water's rays run along t0 bit for bit.
    n = (-0.0 * one, one, -0.0 * one)
    t0, _, _ = refract_components(l, n, ior)
    return LightFrame(l, t0)


def chart(p, direction):
    """`(u, v, d)`: where the line through `p` along `direction` crosses `y = 0`, and the
    signed distance `d = p_y / direction_y` from there to `p` along the line."""
    a = direction[0] / direction[1]
    b = direction[2] / direction[1]
    return p[0] - p[1] * a, p[2] - p[1] * b, p[1] / direction[1]


def ray_chart(corner, t, s, t0):
    """Chart of `corner + s·t` written so that a ray along `t0` keeps its corner's `(u, v)`
    exactly: `u = (c_x − c_y·t0_x/t0_y) + s·(t_x − t0_x·(t_y/t0_y))` (and `v` likewise)."""
    r = t[1] / t0[1]
    u = (corner[0] - corner[1] * (t0[0] / t0[1])) + s * (t[0] - t0[0] * r)
    v = (corner[2] - corner[1] * (t0[2] / t0[1])) + s * (t[2] - t0[2] * r)
    return u, v, (corner[1] + s * t[1]) / t0[1]


def texel_centers(resolution: int, dtype=jnp.float32):
    """`(u, v)` of every light-map texel centre, each `(R, R)` (`u` along columns)."""
    u, v = grid.mesh(resolution, dtype)
    return u, v


def to_pixels(u, v, resolution: int):
    """Light-space `(u, v)` in texel units: texel `(i, j)`'s centre is at `(j, i)`."""
    pixel = grid.spacing(resolution)
    return (u + 1.0) / pixel - 0.5, (v + 1.0) / pixel - 0.5


def _overlap(center, half, lo, hi):
    """Length of `[center ± half] ∩ [lo, hi]` over `2·half`."""
    return jnp.clip(jnp.minimum(center + half, hi) - jnp.maximum(center - half, lo), 0.0, None) / (2 * half)


def pool_domains(frame: LightFrame, depth, resolution: int):
    """Where each of the pool's receivers lies in light space: `(5, R, R)` texel fractions
    (floor, walls `x = −1, +1`, `z = −1, +1`) that sum to 1 over the pool square.

    Every light line from the entry square meets the inside of the (convex) pool box exactly
    once, so the five receivers' chart domains tile the square: the floor's is the floor square
    shifted by `depth·(t0_x, t0_z)/t0_y` (texel fractions exact, box-filtered), the walls'
    the sheared bands around it (each texel's remainder goes to the wall its centre's light
    line meets). A floor relief moves the floor's domain edge by `relief·t0_x/t0_y`; it is
    ignored here (the flat floor `y = −depth` is used).
    """
    from .intersect import box_walls

    u, v = texel_centers(resolution, frame.t0[1].dtype)
    half = 0.5 * grid.spacing(resolution)
    a = frame.t0[0] / frame.t0[1]
    b = frame.t0[2] / frame.t0[1]
    floor = _overlap(u, half, -1.0 + depth * a, 1.0 + depth * a) * _overlap(v, half, -1.0 + depth * b, 1.0 + depth * b)
    zero = jnp.zeros_like(u)
    sx, wx, sz, wz = box_walls((u, zero, v), tuple(zero + c for c in frame.t0))
    wall = jnp.where(sx <= sz, 1 + wx, 3 + wz)
    rest = 1.0 - floor
    return jnp.stack([floor] + [jnp.where(wall == k, rest, 0.0) for k in range(1, 5)])
