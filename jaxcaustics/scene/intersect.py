"""Exact ray intersection with the scene's primitives, one component per array.

Rays are `origin + s · direction` with `s ≥ 0`; points and directions are `(x, y, z)` tuples
of arrays that broadcast against each other (components rather than `(…, 3)` arrays: on XLA
CPU the reductions of stacked vectors run slowly, separate components fuse).

Every primitive returns `(s, hit, …)`: the ray parameter of its nearest hit ahead (`s > 0`)
and whether there is one; where `hit` is false `s` is finite but meaningless. All are
differentiable where the hit exists (the iterative heightfield search ends in one Newton step
with live gradients at the converged root, so its derivative is the implicit one).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

FAR = 1e30
"""Ray parameter standing for "no hit" in the nearest-hit reductions."""


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _sub(a, b):
    return (a[0] - b[0], a[1] - b[1], a[2] - b[2])


def _point(origin, direction, s):
    return tuple(o + s * d for o, d in zip(origin, direction))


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


def box_walls(origin, direction, half=1.0):
    """Where rays from inside the open box `|x|, |z| < half` leave it through its four walls.

    **Returns:** `(s_x, wall_x, s_z, wall_z)`: the parameter of the hit with the wall
    perpendicular to x (`wall_x` = 0 for `x = −half`, 1 for `x = +half`, int32) and likewise
    for z. A ray parallel to a wall pair gets `s = FAR` there. Walls have no height limit:
    they are meant to be reduced with the floor by nearest hit.
    """
    out = []
    for k in (0, 2):
        o, d = origin[k], direction[k]
        plus = d > 0
        moving = jnp.abs(d) > 1e-12  # (rounding noise in a ray along a wall is not "moving")
        target = jnp.where(plus, half, -half)
        s = jnp.where(moving, (target - o) / jnp.where(moving, d, 1.0), FAR)
        out += [jnp.where(s >= 0, s, FAR), plus.astype(jnp.int32)]
    return tuple(out)


def sphere(origin, direction, center, radius):
    """Nearest hit ahead with the sphere `|p − center| = radius` (unit `direction`).

    From outside: the entry root; from inside: the exit root. **Returns:** `(s, hit)`.
    """
    oc = _sub(origin, center)
    b = _dot(oc, direction)
    c = _dot(oc, oc) - radius * radius
    disc = b * b - c
    ok = disc > 0
    root = jnp.sqrt(jnp.where(ok, disc, 1.0))
    near, far = -b - root, -b + root
    s = jnp.where(near > 0, near, far)
    return s, ok & (s > 0)


def triangle(origin, direction, v0, v1, v2, eps=1e-12):
    """Möller–Trumbore: hit of rays with the triangle `(v0, v1, v2)` (each an `(x, y, z)`).

    **Returns:** `(s, hit, u, v)`: the barycentric coordinates `(u, v)` of the hit (the point
    is `(1 − u − v)·v0 + u·v1 + v·v2`), both faces count.
    """
    e1, e2 = _sub(v1, v0), _sub(v2, v0)
    p = _cross(direction, e2)
    det = _dot(e1, p)
    ok = jnp.abs(det) > eps
    inv = 1.0 / jnp.where(ok, det, 1.0)
    tv = _sub(origin, v0)
    u = _dot(tv, p) * inv
    q = _cross(tv, e1)
    v = _dot(direction, q) * inv
    s = _dot(e2, q) * inv
    return s, ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (s > 0), u, v


def triangles(origin, direction, tris):
    """Nearest hit with a triangle soup, brute force: a `lax.scan` over the `T` triangles.

    Cost `O(rays × T)` time and, under reverse mode, `O(rays × T)` memory for the scan's
    residuals: meant for small static meshes (a few hundred triangles at 256² rays).

    **Arguments:** `tris`: `(T, 3, 3)`, vertex `k` of triangle `t` is `tris[t, k]`.

    **Returns:** `(s, hit, index, u, v)`: the nearest triangle's index (int32) and barycentrics.
    """
    zero = jnp.zeros(jnp.broadcast_shapes(*(jnp.shape(a) for a in origin + direction)),
                     jnp.result_type(*origin, *direction, tris))

    def body(carry, xs):
        best, index, bu, bv = carry
        t, k = xs
        v0, v1, v2 = (tuple(t[m, c] for c in range(3)) for m in range(3))
        s, hit, u, v = triangle(origin, direction, v0, v1, v2)
        closer = hit & (s < best)
        return (jnp.where(closer, s, best), jnp.where(closer, k, index),
                jnp.where(closer, u, bu), jnp.where(closer, v, bv)), None

    init = (zero + FAR, jnp.zeros(zero.shape, jnp.int32) - 1, zero, zero)
    if tris.shape[0] == 0:
        best, index, u, v = init
    else:
        (best, index, u, v), _ = jax.lax.scan(body, init, (tris, jnp.arange(tris.shape[0], dtype=jnp.int32)))
    return best, index >= 0, index, u, v


def bilinear(field, x, z):
    """Bilinear interpolation of `field` `(M, M)` (cell centres over the pool square, row along
    z), clamped at the edges: values `(…)` and slopes `(∂/∂x, ∂/∂z)` at world `(x, z)`."""
    m = field.shape[-1]
    cell = 2.0 / m
    fx = jnp.clip((x + 1.0) / cell - 0.5, 0.0, m - 1.0)
    fz = jnp.clip((z + 1.0) / cell - 0.5, 0.0, m - 1.0)
    j = jnp.clip(jnp.floor(fx), 0, m - 2).astype(jnp.int32)
    i = jnp.clip(jnp.floor(fz), 0, m - 2).astype(jnp.int32)
    a, b = fx - j, fz - i
    f00, f01 = field[i, j], field[i, j + 1]
    f10, f11 = field[i + 1, j], field[i + 1, j + 1]
    top = f00 + a * (f01 - f00)
    bottom = f10 + a * (f11 - f10)
    value = top + b * (bottom - top)
    inside_x = (x + 1.0) / cell - 0.5
    inside_z = (z + 1.0) / cell - 0.5
    gx = jnp.where((inside_x > 0) & (inside_x < m - 1), (1 - b) * (f01 - f00) + b * (f11 - f10), 0.0) / cell
    gz = jnp.where((inside_z > 0) & (inside_z < m - 1), bottom - top, 0.0) / cell
    return value, gx, gz


def heightfield(origin, direction, base, relief, march: int = 16, newton: int = 16):
    """First hit from above with the floor `y = base + relief(x, z)` (`relief`: `(M, M)`,
    bilinear, see `bilinear`).

    Safeguarded search in `lax.fori_loop`s: the ray's span between the relief's top and bottom
    planes is marched in `march` steps to the first sign change of `g(s) = y(s) − floor(s)`,
    then `newton` Newton steps kept inside the bracket (bisection where a step leaves it);
    the converged root gets one more Newton step with live gradients (implicit derivative).

    **Returns:** `(s, hit, (gx, gz))`: also the floor's slopes at the hit.
    """
    ox, oy, oz = origin
    dx, dy, dz = direction
    top = base + jnp.max(relief)
    bottom = base + jnp.min(relief)
    down = dy < 0
    safe_dy = jnp.where(down, dy, -1.0)
    s0 = jnp.maximum((top - oy) / safe_dy, 0.0)
    s1 = jnp.maximum((bottom - oy) / safe_dy, 0.0) * (1 + 1e-9) + 1e-9

    def g(s):
        v, gx, gz = bilinear(relief, ox + s * dx, oz + s * dz)
        return oy + s * dy - base - v, dy - gx * dx - gz * dz

    sg = jax.lax.stop_gradient
    s0c, s1c = sg(s0), sg(s1)
    step = (s1c - s0c) / march

    def march_body(k, c):
        lo, hi, found = c
        s = s0c + (k + 1) * step
        below = sg(g(s)[0]) <= 0
        new = below & ~found
        return jnp.where(new, s - step, lo), jnp.where(new, s, hi), found | below

    lo, hi, found = jax.lax.fori_loop(0, march, march_body, (s0c, s1c, jnp.zeros(s0.shape, bool)))

    def newton_body(_, c):
        lo, hi, s = c
        f, df = (sg(a) for a in g(s))
        lo = jnp.where(f > 0, s, lo)
        hi = jnp.where(f <= 0, s, hi)
        sn = s - f / jnp.where(df < 0, df, -1.0)
        ok = (df < 0) & (sn > lo) & (sn < hi)
        return lo, hi, jnp.where(ok, sn, 0.5 * (lo + hi))

    _, _, s = jax.lax.fori_loop(0, newton, newton_body, (lo, hi, 0.5 * (lo + hi)))
    s = sg(s)
    f, df = g(s)
    s = s - f / jnp.where(sg(df) < 0, sg(df), -1.0)
    _, gx, gz = bilinear(relief, ox + s * dx, oz + s * dz)
    return s, down & found & (s > 0), (gx, gz)


class Hit(eqx.Module):
    """The nearest hit of a batch of rays, every field shaped like the rays.

    - `s`: ray parameter (world units for unit directions); `point`, `normal`: `(x, y, z)`
      tuples (unit normal facing the ray); `receiver`: int32 receiver index
      (`Scene.receiver_names()`), `-1` for no hit; `uv`: `(u, v)` surface coordinates (floor:
      `((x+1)/2, (z+1)/2)`; walls: along the wall and `−y/depth`; spheres: longitude/2π and
      colatitude/π; triangles: barycentrics); `hit`: whether anything was hit.
    """

    s: jax.Array
    point: tuple
    normal: tuple
    receiver: jax.Array
    uv: tuple
    hit: jax.Array


def _select(cond, a, b):
    return tuple(jnp.where(cond, x, y) for x, y in zip(a, b))


def intersect(scene, origin, direction, *, objects_only: bool = False) -> Hit:
    """Nearest hit of rays with the scene (floor, walls, spheres, meshes), exactly.

    **Arguments:** `scene`: a `Scene`; `origin`, `direction`: `(x, y, z)` tuples of arrays
    (unit directions), broadcast together; `objects_only` (static): spheres and meshes only
    (the pool's floor and walls left out: light travelling above the water).

    **Returns:** a `Hit`. Differentiable in the rays and the scene's geometry where the hit
    receiver does not change.
    """
    shape = jnp.broadcast_shapes(*(jnp.shape(a) for a in tuple(origin) + tuple(direction)))
    dtype = jnp.result_type(*origin, *direction, scene.depth)
    origin = tuple(jnp.broadcast_to(jnp.asarray(a, dtype), shape) for a in origin)
    direction = tuple(jnp.broadcast_to(jnp.asarray(a, dtype), shape) for a in direction)
    zero = jnp.zeros(shape, dtype)
    best = zero + FAR
    receiver = jnp.full(shape, -1, jnp.int32)
    normal = (zero, zero, zero)
    uv = (zero, zero)
    depth = scene.depth
    if scene.pool and not objects_only:
        if scene.floor_relief is None:
            s, hit = horizontal_plane(origin, direction, -depth)
            floor_normal = (zero, zero + 1.0, zero)
        else:
            s, hit, (gx, gz) = heightfield(origin, direction, -depth, scene.floor_relief)
            inv = 1.0 / jnp.sqrt(1.0 + gx * gx + gz * gz)
            floor_normal = (-gx * inv, inv, -gz * inv)
        p = _point(origin, direction, s)
        hit = hit & (jnp.abs(p[0]) <= 1.0) & (jnp.abs(p[2]) <= 1.0)
        take = hit & (s < best)
        best = jnp.where(take, s, best)
        receiver = jnp.where(take, 0, receiver)
        normal = _select(take, floor_normal, normal)
        uv = _select(take, (0.5 * (p[0] + 1.0), 0.5 * (p[2] + 1.0)), uv)
        sx, wx, sz, wz = box_walls(origin, direction)
        for s, w, axis in ((sx, wx, 0), (sz, wz, 2)):
            take = (s < best)
            best = jnp.where(take, s, best)
            receiver = jnp.where(take, 1 + (axis // 2) * 2 + w, receiver)
            sign = jnp.where(w == 1, -1.0, 1.0)  # facing into the pool
            n = tuple(sign if k == axis else zero for k in range(3))
            n = tuple(zero + c for c in n)
            normal = _select(take, n, normal)
            p = _point(origin, direction, s)
            along = p[2 - axis]
            uv = _select(take, (0.5 * (along + 1.0), -p[1] / depth), uv)
    offset = scene.object_offset
    for k in range(scene.sphere_radii.shape[0]):
        c = tuple(scene.sphere_centers[k, m] for m in range(3))
        r = scene.sphere_radii[k]
        s, hit = sphere(origin, direction, c, r)
        take = hit & (s < best)
        best = jnp.where(take, s, best)
        receiver = jnp.where(take, offset + k, receiver)
        p = _point(origin, direction, s)
        n = tuple((p[m] - c[m]) / r for m in range(3))
        facing = jnp.where(_dot(n, direction) > 0, -1.0, 1.0)
        normal = _select(take, tuple(facing * a for a in n), normal)
        lon = jnp.arctan2(n[2], n[0]) / (2 * jnp.pi) + 0.5
        lat = jnp.arccos(jnp.clip(n[1], -1.0, 1.0)) / jnp.pi
        uv = _select(take, (lon, lat), uv)
    tris = scene.triangles
    if tris.shape[0]:
        s, hit, index, u, v = triangles(origin, direction, tris)
        take = hit & (s < best)
        best = jnp.where(take, s, best)
        safe = jnp.maximum(index, 0)
        receiver = jnp.where(take, offset + scene.sphere_radii.shape[0] + scene.triangle_mesh[safe], receiver)
        t = tris[safe]
        e1 = tuple(t[..., 1, m] - t[..., 0, m] for m in range(3))
        e2 = tuple(t[..., 2, m] - t[..., 0, m] for m in range(3))
        n = _cross(e1, e2)
        inv = 1.0 / jnp.sqrt(jnp.maximum(_dot(n, n), 1e-300))
        facing = jnp.where(_dot(n, direction) > 0, -inv, inv)
        normal = _select(take, tuple(facing * a for a in n), normal)
        uv = _select(take, (u, v), uv)
    hit = receiver >= 0
    s = jnp.where(hit, best, 0.0)
    return Hit(s, _point(origin, direction, s), normal, receiver, uv, hit)
