"""Environment + shadow map: the scene's first hits along the light lines, in one pass.

For every light-map texel `(u, v)` (see `scene.light`) two exact ray casts: the sun line above
the water (from high above, along `l`, down to `(u, 0, v)`; spheres and meshes only: the
pool's walls end at the rim) and its flat-water continuation below (from `(u, 0, v)` along
`t0`). The first gives the shadow layer (what the sun lights directly, above the water), the
second the environment layer (what the light lines meet under water): position, normal,
receiver and light-space depth. The shadow map is their union: the first hit along the whole
bent line. Scene and sun static ⇒ computed once and reused across frames (it depends on the
water only through `ior`, which fixes `t0`).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from ..optics import DEFAULT_IOR, check_ior, check_light_dir
from .intersect import FAR, intersect
from .light import LightFrame, light_frame, texel_centers


class EnvironmentMap(eqx.Module):
    """Light-space first hits, every array `(R, R)` (a leading channel axis of 3 for a
    3-vector `ior`).

    - `position`, `normal`: `(x, y, z)` tuples, the first hit under water along each texel's
      `t0` line (`normal` faces the light); `receiver`: int32 receiver index, `−1` for none;
      `depth`: its light-space depth `d > 0` (distance along `t0` below `y = 0`; `FAR` for none).
    - `shadow_receiver`, `shadow_depth`: the first hit *above* the water along the sun line
      into the texel (`d < 0`: distance before `y = 0`), `−1` / `FAR` where the sun reaches the
      water unobstructed.
    - `frame`: the `LightFrame` (sun `l`, refracted `t0`).
    """

    position: tuple
    normal: tuple
    receiver: jax.Array
    depth: jax.Array
    shadow_receiver: jax.Array
    shadow_depth: jax.Array
    frame: LightFrame

    @property
    def first_depth(self):
        """The shadow map: light-space depth of the first hit along the whole bent light line."""
        return jnp.where(self.shadow_receiver >= 0, self.shadow_depth, self.depth)


def sky_distance(scene, light_y):
    """How far up along the sun line (from `y = 0`) every object lies below: traced scalar."""
    tops = [jnp.asarray(0.0)]
    if scene.sphere_radii.shape[0]:
        tops.append(jnp.max(scene.sphere_centers[:, 1] + scene.sphere_radii))
    if scene.triangles.shape[0]:
        tops.append(jnp.max(scene.triangles[..., 1]))
    top = jnp.max(jnp.stack([jnp.asarray(t, light_y.dtype) for t in tops]))
    return (jnp.maximum(top, 0.0) + 1.0) / -light_y


def above_water(scene, entry, frame: LightFrame, ceiling):
    """The first object the sun line through `entry` (`(x, y, z)` points, e.g. water corners)
    meets before reaching it: `(receiver, d)`, `−1` / `FAR` where the sun reaches `entry`.
    `ceiling` is a `sky_distance` (how far up the sun line starts)."""
    l = frame.l
    origin = tuple(p - ceiling * c for p, c in zip(entry, l))
    hit = intersect(scene, origin, l, objects_only=True)
    blocked = hit.hit & (hit.s < ceiling)
    d = hit.point[1] / l[1]
    return jnp.where(blocked, hit.receiver, -1), jnp.where(blocked, d, FAR)


def _environment(scene, light, ior, resolution: int):
    frame = light_frame(light, ior)
    u, v = texel_centers(resolution, light.dtype)
    zero = jnp.zeros_like(u)
    below = intersect(scene, (u, zero, v), frame.t0)
    depth = jnp.where(below.hit, below.s, FAR)
    shadow_receiver, shadow_depth = above_water(scene, (u, zero, v), frame, sky_distance(scene, frame.l[1]))
    return EnvironmentMap(below.point, below.normal, below.receiver, depth, shadow_receiver,
                          shadow_depth, frame)


def _environment_channels(scene, light, ior, resolution: int):
    if ior.ndim == 0:
        return _environment(scene, light, ior, resolution)
    return jax.vmap(lambda i: _environment(scene, light, i, resolution))(ior)


_environment_jit = jax.jit(_environment_channels, static_argnames=("resolution",))


def environment_map(scene, resolution: int, *, ior=DEFAULT_IOR, light_dir=None) -> EnvironmentMap:
    """The environment + shadow map of `scene` seen from its sun (see the module docstring).

    **Arguments:** `scene`: a `Scene`; `resolution`: static R of the `(R, R)` light map over
    `u, v ∈ [−1, 1]`; `ior`: water's index (scalar, or `(3,)` for one map per channel);
    `light_dir`: `(3,)` sun direction, default `scene.light_dir`.

    **Returns:** an `EnvironmentMap`.
    """
    light = scene.light_dir if light_dir is None else light_dir
    check_light_dir(light)
    check_ior(ior)
    if isinstance(resolution, bool) or int(resolution) != resolution or resolution < 2:
        raise ValueError(f"resolution must be an integer >= 2, got {resolution!r}")
    dtype = jnp.result_type(scene.depth)
    return _environment_jit(scene, jnp.asarray(light, dtype), jnp.asarray(ior, dtype), resolution=int(resolution))

