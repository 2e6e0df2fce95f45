"""Exact ray intersection with the scene's primitives, one component per array.

Rays are `origin + s · direction` with `s ≥ 0`; points and directions are `(x, y, z)` tuples
of arrays that broadcast against each other (components rather than `(…, 3)` arrays: on XLA
CPU the reductions of stacked vectors run slowly, separate components fuse).
"""

from __future__ import annotations

import jax.numpy as jnp


def horizontal_plane(origin, direction, y):
    """Where rays meet the horizontal plane at height `y` (the pool floor is `y = −depth`).

    **Arguments:** `origin`, `direction`: `(x, y, z)` tuples of arrays; `y`: the plane's height.

    **Returns:** `(s, hit)`: the ray parameter of the hit and whether the ray reaches the plane
    (it travels towards it and the hit lies ahead, `s > 0`). Where `hit` is false `s` is finite
    but meaningless.
    """
    oy, dy = origin[1], direction[1]
    towards = jnp.where(oy > y, dy < 0, dy > 0)
    s = (y - oy) / jnp.where(towards, dy, -1.0)
    return s, towards & (s > 0)
