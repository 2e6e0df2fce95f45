"""What one camera fixes of a frame: the static pass (once per camera, cached by `Renderer`).

Rasterised G-buffers of the scene and of the camera mirrored about the water plane, the scene's
Phong shading split into fixed terms that the per-frame light maps scale (`SceneLight`: Phong is
linear in the light), the reflection texture from above (lit by the sun directly), the pixel
rays of the water pass and the pixels that can see water (`StaticPass`). The per-frame passes
that run on top of it are in `render.frame`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from jaxcaustics.scene import Scene
from jaxcaustics.scene.light import to_pixels

from . import heightfield, shade
from .camera import Camera, linear_depth, mirror, pixel_ray
from .geometry import SceneMesh, surface_attributes
from .raster import interpolate, rasterize


SUN = 1.8
"""Irradiance of the sun (linear units; the sky's horizon is ~0.8)."""

AMBIENT = 0.12
"""Skylight reaching every surface, as a fraction of the sun."""

WATER_BOUND = 0.25
"""Heights (world units) within which the water pass traces only the pixels that can see water
of `|h| ≤ WATER_BOUND` (a list fixed per camera); higher waves trace every pixel."""


class GBuffer(eqx.Module):
    """What the camera sees of the scene, per pixel (`(H, W, …)`)."""

    point: jnp.ndarray
    normal: jnp.ndarray
    receiver: jnp.ndarray
    albedo: jnp.ndarray
    specular: jnp.ndarray
    shininess: jnp.ndarray
    depth: jnp.ndarray  # NDC depth, +inf where nothing

    @property
    def covered(self):
        return self.receiver != -1


def _face_normals(vertices, faces):
    v = vertices[faces]
    n = jnp.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    return shade.normalize(n)


def gbuffer(camera: Camera, mesh: SceneMesh, scene: Scene, budget=(None, None)) -> tuple[GBuffer, jnp.ndarray]:
    """Rasterise the scene's triangles and read exact surface attributes at every pixel.

    `budget`: the rasteriser's static `(max_rows, max_fragments)` (`None`: its defaults).
    **Returns:** the `GBuffer` and the rasteriser's overflow count (0: complete)."""
    frags = rasterize(camera, mesh.vertices, mesh.faces, max_rows=budget[0], max_fragments=budget[1])
    tri = jnp.maximum(frags.triangle_id, 0)
    covered = frags.covered
    point = interpolate(mesh.vertices, mesh.faces, frags)
    receiver = jnp.where(covered, mesh.receiver[tri], -1)  # (DECK = −2 is seen, but lit directly)
    face_n = _face_normals(mesh.vertices, mesh.faces)[tri]
    normal, albedo, spec, shin = surface_attributes(scene, receiver, point, face_n)
    return GBuffer(point, normal, receiver, albedo, spec, shin, frags.depth), frags.overflow


def _to_eye(camera: Camera, point):
    if camera.kind == "perspective":
        return shade.normalize(camera.eye - point)
    return jnp.broadcast_to(-camera.forward, point.shape)


class SceneLight(eqx.Module):
    """A G-buffer's shading, split into what the scene, light and camera fix and what the
    light maps change per frame: `rgb = base + gain · light`, where `light` `(H, W, C)` is 1
    above the water and `t_flat · maps(u, v)` under it (the light maps' bilinear sample at the
    point's light-space position: texel `index` `(H, W, 4)` int32 into the flattened maps
    `(K·R·R, C)`, `weight` `(H, W, 4)`, zero outside the maps; `t_flat` alone without maps).
    Phong is linear in the light's irradiance, so this is exactly `shade_scene`."""

    base: jnp.ndarray
    gain: jnp.ndarray
    under: jnp.ndarray
    index: jnp.ndarray
    weight: jnp.ndarray


def _map_taps(receiver, u, v, k: int, r: int):
    """Bilinear taps of the per-receiver light maps `(K, R, R[, C])` at light-space `(u, v)`."""
    px, py = to_pixels(u, v, r)
    inside = (px > -0.5) & (px < r - 0.5) & (py > -0.5) & (py < r - 0.5)
    x0 = jnp.clip(jnp.floor(px), 0, r - 2).astype(jnp.int32)
    y0 = jnp.clip(jnp.floor(py), 0, r - 2).astype(jnp.int32)
    fx = jnp.clip(px - x0, 0.0, 1.0)
    fy = jnp.clip(py - y0, 0.0, 1.0)
    base = (jnp.clip(receiver, 0, k - 1) * r + y0) * r + x0
    index = jnp.stack([base, base + 1, base + r, base + r + 1], -1)
    weight = jnp.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    return index, weight * inside[..., None]


def scene_light(g: GBuffer, camera: Camera, scene: Scene, frame, maps_shape) -> SceneLight:
    """The `SceneLight` terms of the G-buffer `g`; `maps_shape` `(K, R, …)` of the light maps
    it will be lit with (static; `None`: uniform light only). Under water the sun arrives refracted
    through flat water (`frame.t0`), attenuated along its path in water; above it directly."""
    p = g.point
    to_eye = _to_eye(camera, p)
    n = g.normal * jnp.where(shade.dot(g.normal, to_eye) < 0, -1.0, 1.0)
    under = p[..., 1:2] < 0
    t0 = jnp.stack(frame.t0)
    l = jnp.stack(frame.l)
    to_light = jnp.where(under, -t0, -l)
    u_b, v_b, d_b = frame.below((p[..., 0], p[..., 1], p[..., 2]))
    absorbed = jnp.where(under, jnp.exp(-jnp.asarray(shade.WATER_ABSORPTION) * jnp.maximum(d_b, 0.0)[..., None]), 1.0)
    # Phong with a unit sun gives the lit part; the ambient part does not see the maps.
    lit = shade.phong(g.albedo, n, to_light, to_eye, light=1.0, specular=g.specular, shininess=g.shininess)
    covered = g.covered[..., None]
    base = jnp.where(covered, g.albedo * (AMBIENT * SUN * absorbed), 0.0)
    gain = jnp.where(covered, lit * (SUN * absorbed), 0.0)
    if maps_shape is None:
        index = jnp.zeros(p.shape[:-1] + (4,), jnp.int32)
        weight = jnp.zeros(p.shape[:-1] + (4,), p.dtype)
    else:
        index, weight = _map_taps(g.receiver, u_b, v_b, maps_shape[0], maps_shape[1])
    return SceneLight(base, gain, under, index, weight)


def light_scene(terms: SceneLight, maps, t_flat):
    """Scene colours `(H, W, 3)` from the `SceneLight` terms and the light maps `(K, R, R[, C])`
    (or `None`: uniform light through flat water)."""
    if maps is None:
        light = t_flat
    else:
        flat = maps.reshape(-1, 1 if maps.ndim == 3 else maps.shape[-1])
        light = t_flat * sum(terms.weight[..., c, None] * flat[terms.index[..., c]] for c in range(4))
    return terms.base + terms.gain * jnp.where(terms.under, light, 1.0)


def shade_scene(g: GBuffer, camera: Camera, scene: Scene, frame, maps, t_flat):
    """Phong-lit scene colours `(H, W, 3)` (no water in front): under water lit by the sun
    refracted through flat water (`frame.t0`) times the caustic/shadow maps and attenuated along
    the light's path in water; above water lit by the sun directly. (`scene_light` then
    `light_scene`: the frame computes the first once per camera.)"""
    terms = scene_light(g, camera, scene, frame, None if maps is None else maps.shape)
    return light_scene(terms, maps, t_flat)


class WaterRays(eqx.Module):
    """The pixel rays the water pass traces: all `(H, W)` pixels (`pixels=None`), or the `(M,)`
    flat pixel indices `pixels` that can see water (`compact_rays`) with `(M, …)` fields.

    - `origin`, `direction`: the rays (unit directions); `span`: where they cross the prism
      over the water's square (`heightfield.square_span`).
    - `point`, `t_scene`: the scene point each ray meets and its ray distance (`inf`: none).
    """

    pixels: object
    origin: jnp.ndarray
    direction: jnp.ndarray
    span: tuple
    point: jnp.ndarray
    t_scene: jnp.ndarray


class StaticPass(eqx.Module):
    """What a frame needs that only the scene, the light and the camera determine (computed
    once per camera by `static_pass`; `(H, W, …)` per pixel).

    - `rays`: the `WaterRays` of the water pass; `candidate` `(H, W)` bool: the pixels whose
      ray crosses the box over the water's square, `|y| ≤ WATER_BOUND`, before meeting the
      scene (no other pixel can show water that stays within the bound).
    - `covered`: `(H, W)` bool, where the scene is seen.
    - `depth`: the scene's linear depth along the view axis (`camera.far` where none).
    - `light`: the scene's `SceneLight` (from below with the water's tint folded in).
    - `background`: the sky (from above) or the deep water's colour (from below).
    - `reflection`: from above the premultiplied reflection texture `(H·W, 4)` (rgb · seen,
      seen); from below the mirrored underwater scene's `SceneLight` and where it is seen
      `(H, W, 1)` (lit per frame); `None` without a reflection pass.
    - `overflow`: `()` rasteriser work beyond the budgets (0: complete).
    """

    rays: WaterRays
    candidate: jnp.ndarray
    covered: jnp.ndarray
    depth: jnp.ndarray
    light: SceneLight
    background: jnp.ndarray
    reflection: object
    overflow: jnp.ndarray


def _tinted(terms: SceneLight, distance) -> SceneLight:
    """`terms` seen through `distance` `(H, W, 1)` of water (`shade.water_tint` is affine)."""
    keep = jnp.exp(-jnp.asarray(shade.WATER_ABSORPTION) * distance)
    base = terms.base * keep + jnp.asarray(shade.WATER_COLOR) * (1.0 - keep)
    return SceneLight(base, terms.gain * keep, terms.under, terms.index, terms.weight)


def _static_pass(camera, scene, mesh, above, frame, maps_shape, view: str, reflection: bool, budgets, water: int):
    g, overflow = gbuffer(camera, mesh, scene, budgets[0])
    jj, ii = jnp.meshgrid(jnp.arange(camera.width) + 0.5, jnp.arange(camera.height) + 0.5)
    origin, direction = pixel_ray(camera, jj, ii)
    t_scene = jnp.where(g.covered, shade.dot(g.point - origin, direction)[..., 0], jnp.inf)
    lin = linear_depth(camera, jnp.where(jnp.isfinite(g.depth), g.depth, 1.0))
    lin = jnp.where(jnp.isfinite(g.depth), lin, camera.far)
    terms = scene_light(g, camera, scene, frame, maps_shape)
    sun_dir = jnp.stack(frame.l)
    if view == "above":
        background = shade.sky(direction, sun_dir)
    else:  # the camera is under water: the scene is seen through it
        terms = _tinted(terms, shade.norm(g.point - camera.eye))
        background = jnp.broadcast_to(jnp.asarray(shade.WATER_COLOR, origin.dtype) * SUN * AMBIENT, origin.shape)
    mirrored_light = None
    if reflection:
        mirrored = mirror(camera)
        gm, over = gbuffer(mirrored, above if view == "above" else mesh, scene, budgets[1])
        overflow = overflow + over
        seen = gm.covered & ((gm.point[..., 1] > 0) if view == "above" else (gm.point[..., 1] < 0))
        terms_m = scene_light(gm, mirrored, scene, frame, maps_shape)
        if view == "above":  # lit by the sun directly: no light maps, the whole texture is fixed
            rgb = light_scene(terms_m, None, 1.0)
            mirrored_light = jnp.concatenate([rgb, jnp.ones_like(rgb[..., :1])], -1) * seen[..., None]
            mirrored_light = mirrored_light.reshape(-1, 4)
        else:  # the underwater scene, lit by the light maps per frame
            mirrored_light = (terms_m, seen[..., None].astype(origin.dtype))
    span = heightfield.square_span(water, origin, direction)
    below, above_ = heightfield.slab_span(origin, direction, -WATER_BOUND, WATER_BOUND)
    enter, leave = jnp.maximum(span[0], below), jnp.minimum(span[1], above_)
    candidate = (leave > enter) & (t_scene > enter)
    rays = WaterRays(None, origin, direction, span, g.point, t_scene)
    return StaticPass(rays, candidate, g.covered, lin, terms, background, mirrored_light, overflow)


@jax.jit
def compact_rays(rays: WaterRays, pixels) -> WaterRays:
    """The `WaterRays` of the flat pixel indices `pixels` `(M,)` int32 only."""
    take = lambda a: a.reshape((-1,) + a.shape[2:])[pixels]
    return WaterRays(pixels, take(rays.origin), take(rays.direction), tuple(take(a) for a in rays.span),
                     take(rays.point), take(rays.t_scene))


def _bucket(m: int) -> int:
    """`m` rounded up on a grid of ratio 2^(1/4) (shapes that rarely change as a camera moves)."""
    return max(64, int(np.ceil(2 ** (np.ceil(4 * np.log2(max(m, 1))) / 4))))


static_pass = jax.jit(_static_pass, static_argnames=("maps_shape", "view", "reflection", "budgets", "water"))
"""`static_pass(camera, scene, mesh, above, frame, maps_shape, view, reflection, budgets, water)` →
`StaticPass`: the scene's G-buffer (and the mirrored one) and their fixed shading terms, for
an `(water, water)` water grid."""
