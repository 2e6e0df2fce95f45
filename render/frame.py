"""The frame: the paper's passes composed into one picture of the pool.

Per frame (Jacobson & Stenkrona, after Renou), each pass a small function of the ones before:

1. **caustics** — the scene's light-space caustic maps of the current waves
   (`jaxcaustics.scene.caustic_map`; one map per colour channel with chromatic aberration).
   They hold the shadows too: a refracted ray that meets the ball first never reaches the floor,
   so underwater shadows wobble with the waves.
2. **scene** — the pool, ball and meshes rasterised from the camera (`render.rasterize`), shaded
   with Phong: sunlight refracted by flat water (`t0`) times the caustic map at each point's
   light-space position, attenuated by the water along the light's path.
3. **reflection** — the scene above the water rendered from the camera mirrored about `y = 0`,
   sampled at the viewport position plus a normal-based offset (the paper's heuristic); the
   procedural sky where nothing is reflected. From below: the underwater scene, mirrored.
4. **water** — the water mesh rasterised; per pixel the surface normal, the Fresnel reflectance,
   and the refraction: three refracted rays (chromatic aberration) sampling the scene image
   where they meet the scene, under the paper's constant-distance assumption (`"constant"`: the
   distance to the scene behind the pixel) or by marching the scene's depth buffer
   (`"march"`). From below, total internal reflection beyond the critical angle and the sky
   inside Snell's window.
5. **composite** — water where it is nearer than the scene, the scene elsewhere, the sky behind.

`Renderer` holds what depends only on the scene, the light and the camera (the triangulated
scene, the flat-water light map) and runs the planned passes (`render.planner`) in one jit per
plan. `render_frame` is the one-call form. Output: linear RGB `(H, W, 3)`; tone mapping and
sRGB happen only when writing 8-bit images (`render.output`).
"""

from __future__ import annotations

import collections
import time
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxcaustics as jc
from jaxcaustics._kernels import materialized
from jaxcaustics.optics import DEFAULT_IOR, check_ior, flat_transmittance
from jaxcaustics.scene import Scene, caustic_map, default_scene, light_frame
from jaxcaustics.scene.light import to_pixels

from . import shade
from .camera import Camera, clip_to_pixels, linear_depth, look_at, mirror, pixel_ray, project
from .geometry import RIM, SceneMesh, scene_mesh, surface_attributes
from .mesh import grid_faces, grid_mesh, grid_vertices
from .planner import REFRACTIONS, VIEWS, Plan, plan_frame
from .raster import interpolate, rasterize

DISPERSION = (1.331, 1.333, 1.338)
"""Water's index of refraction for red, green and blue light (chromatic aberration)."""

SUN = 1.8
"""Irradiance of the sun (linear units; the sky's horizon is ~0.8)."""

AMBIENT = 0.12
"""Skylight reaching every surface, as a fraction of the sun."""

MARCH_STEPS = 16
"""Screen-space steps of the `"march"` refraction (then two secant refinements)."""


def default_camera(view: str = "above", width: int = 512, height: int = 512) -> Camera:
    """The paper's Fig. 1 view from above the pool (or Fig. 10's from below the surface)."""
    if view == "above":
        return look_at((0.0, 2.3, 2.0), (0.0, -0.55, -0.3), fov_y_deg=45.0, width=width, height=height)
    return look_at((0.0, -0.6, 0.9), (0.0, -0.15, -0.6), fov_y_deg=75.0, width=width, height=height)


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


def _sample_maps(maps, receiver, u, v):
    """Bilinear samples of the per-receiver light maps `(K, R, R[, C])` at light-space `(u, v)`:
    `(…, C)`."""
    if maps.ndim == 3:
        maps = maps[..., None]
    k, r = maps.shape[0], maps.shape[1]
    px, py = to_pixels(u, v, r)
    inside = (px > -0.5) & (px < r - 0.5) & (py > -0.5) & (py < r - 0.5)
    x0 = jnp.clip(jnp.floor(px), 0, r - 2).astype(jnp.int32)
    y0 = jnp.clip(jnp.floor(py), 0, r - 2).astype(jnp.int32)
    fx = jnp.clip(px - x0, 0.0, 1.0)[..., None]
    fy = jnp.clip(py - y0, 0.0, 1.0)[..., None]
    kk = jnp.clip(receiver, 0, k - 1)
    top = maps[kk, y0, x0] * (1 - fx) + maps[kk, y0, x0 + 1] * fx
    bottom = maps[kk, y0 + 1, x0] * (1 - fx) + maps[kk, y0 + 1, x0 + 1] * fx
    return jnp.where(inside[..., None], top * (1 - fy) + bottom * fy, 0.0)


def shade_scene(g: GBuffer, camera: Camera, scene: Scene, frame, maps, t_flat):
    """Phong-lit scene colours `(H, W, 3)` (no water in front): under water lit by the sun
    refracted through flat water (`frame.t0`) times the caustic/shadow maps and attenuated along
    the light's path in water; above water lit by the sun directly."""
    p = g.point
    to_eye = _to_eye(camera, p)
    n = g.normal * jnp.where(shade.dot(g.normal, to_eye) < 0, -1.0, 1.0)
    under = p[..., 1:2] < 0
    t0 = jnp.stack(frame.t0)
    l = jnp.stack(frame.l)
    to_light = jnp.where(under, -t0, -l)
    u_b, v_b, d_b = frame.below((p[..., 0], p[..., 1], p[..., 2]))
    # Above the water the sun shines directly (shadows between objects above the water are not
    # modelled); under it, through the water: the maps hold caustics and shadows.
    below = t_flat if maps is None else t_flat * _sample_maps(maps, g.receiver, u_b, v_b)
    factor = jnp.where(under, below, 1.0)

    absorbed = jnp.exp(-jnp.asarray(shade.WATER_ABSORPTION) * jnp.maximum(d_b, 0.0)[..., None])
    light = SUN * factor * jnp.where(under, absorbed, 1.0)
    rgb = shade.phong(g.albedo, n, to_light, to_eye, light=light, specular=g.specular,
                      shininess=g.shininess, ambient=AMBIENT * SUN * jnp.where(under, absorbed, 1.0))
    return jnp.where(g.covered[..., None], rgb, 0.0)


def _project_pixels(camera: Camera, points):
    return clip_to_pixels(camera, project(camera, points))


def _refract_sample(camera, image, g_depth, surface, direction, distance, refraction: str):
    """Where refracted rays from the water `surface` meet the scene, as pixel coordinates, and
    the distance travelled in water. `"constant"`: at `distance` along the ray (the paper's
    constant-distance assumption, here the distance to the scene behind the pixel);
    `"march"`: the first crossing of the scene's depth buffer by a screen-space march over
    `[0, 2·distance]`, refined by two secant steps."""
    if refraction == "constant":
        q = _project_pixels(camera, surface + direction * distance[..., None])
        return q[..., 0], q[..., 1], distance
    lin = linear_depth(camera, jnp.where(jnp.isfinite(g_depth), g_depth, 1.0))
    lin = jnp.where(jnp.isfinite(g_depth), lin, camera.far)[..., None]

    def gap(s):  # > 0 while the ray is in front of the scene
        q = _project_pixels(camera, surface + direction * s[..., None])
        scene = shade.sample_bilinear(lin, q[..., 0], q[..., 1])[..., 0]
        return scene - linear_depth(camera, q[..., 2]), q

    top = 2.0 * distance
    def body(k, c):
        lo, hi, found = c
        s = top * (k + 1) / MARCH_STEPS
        behind = gap(s)[0] <= 0
        new = behind & ~found
        return jnp.where(new, s - top / MARCH_STEPS, lo), jnp.where(new, s, hi), found | behind

    zero = jnp.zeros_like(distance)
    lo, hi, found = jax.lax.fori_loop(0, MARCH_STEPS, body, (zero, zero + top, zero > 1))
    for _ in range(2):
        glo, ghi = gap(lo)[0], gap(hi)[0]
        mid = lo + (hi - lo) * glo / jnp.where(glo - ghi != 0, glo - ghi, 1.0)
        mid = jnp.clip(mid, lo, hi)
        behind = gap(mid)[0] <= 0
        lo, hi = jnp.where(behind, lo, mid), jnp.where(behind, mid, hi)
    s = jnp.where(found, hi, distance)
    q = gap(s)[1]
    return q[..., 0], q[..., 1], s


def _water(camera, height, faces, iors, scene_rgb, g, reflection, plan: Plan, sun_dir, budget):
    """The water surface's colour `(H, W, 3)`, where it is the nearest thing seen, and the
    rasteriser's overflow count. `faces`: the water mesh's `(2(N−1)², 3)` triangles (an
    argument, not a constant: large constants slow XLA's compilation down)."""
    vertices = grid_vertices(height)
    normals = jc.normals(height).reshape(-1, 3)
    frags = rasterize(camera, vertices, faces, max_rows=budget[0], max_fragments=budget[1])
    surface = interpolate(vertices, faces, frags)
    n_up = shade.normalize(interpolate(normals, faces, frags))
    visible = frags.covered & (frags.depth < g.depth)
    view = -_to_eye(camera, surface)
    dist_scene = jnp.linalg.norm(g.point - surface, axis=-1)
    dist_scene = jnp.where(g.covered, dist_scene, 2.0)
    dist_eye = jnp.linalg.norm(surface - camera.eye, axis=-1)[..., None]
    mid = iors[len(iors) // 2]
    # Reflection: at the viewport position pushed along the normal (the paper's heuristic).
    w = camera.width
    pix = _project_pixels(camera, surface)
    offset = 0.08 * w
    rx, ry = pix[..., 0] + offset * n_up[..., 0], pix[..., 1] + offset * n_up[..., 2]
    if plan.view == "above":
        n = n_up
        _, trans = shade.refract(view, n, mid)
        sky = shade.sky(shade.reflect(view, n), sun_dir)
        if reflection is None:
            reflected = sky
        else:
            rgb, mask = reflection
            seen = shade.sample_bilinear(mask[..., None].astype(rgb.dtype), rx, ry)
            reflected = shade.sample_bilinear(rgb, rx, ry) * seen + sky * (1 - seen)
        channels = []
        for c, ior in enumerate(iors):
            t, _ = shade.refract(view, n, ior)
            px, py, travelled = _refract_sample(camera, scene_rgb, g.depth, surface, t, dist_scene,
                                                plan.refraction)
            sample = shade.sample_bilinear(scene_rgb, px, py)
            sample = shade.water_tint(sample, travelled[..., None])
            channels.append(sample if len(iors) == 1 else sample[..., c:c + 1])
        refracted = channels[0] if len(iors) == 1 else jnp.concatenate(channels, -1)
        rgb = (1 - trans) * reflected + trans * refracted
    else:
        n = -n_up  # facing the camera below
        t_out, trans = shade.refract(view, n, 1.0 / mid)  # exactly 0 beyond the critical angle
        window = shade.sky(t_out, sun_dir)
        rgb_r, mask = reflection
        seen = shade.sample_bilinear(mask[..., None].astype(rgb_r.dtype), rx, ry)
        under = jnp.asarray(shade.WATER_COLOR) * SUN * AMBIENT
        reflected = shade.sample_bilinear(rgb_r, rx, ry) * seen + under * (1 - seen)
        rgb = (1 - trans) * reflected + trans * window
        rgb = shade.water_tint(rgb, dist_eye)
    return rgb, visible, frags.overflow


def _frame(height, faces, scene, camera, mesh, above, maps, iors, t_flat, frame, plan: Plan, budgets):
    """The planned passes; `budgets` (static): rasteriser budgets of the scene, mirrored and
    water passes. **Returns:** `(rgb, overflow)`, overflow > 0 when a budget was too small."""
    g, overflow = gbuffer(camera, mesh, scene, budgets[0])
    scene_rgb = shade_scene(g, camera, scene, frame, maps, t_flat)
    sun_dir = jnp.stack(frame.l)
    # The sky behind everything (from below: the deep water colour).
    jj, ii = jnp.meshgrid(jnp.arange(camera.width) + 0.5, jnp.arange(camera.height) + 0.5)
    _, rays = pixel_ray(camera, jj, ii)
    if plan.view == "above":
        background = shade.sky(rays, sun_dir)
        scene_rgb = jnp.where(g.covered[..., None], scene_rgb, background)
    else:
        dist = jnp.linalg.norm(g.point - camera.eye, axis=-1)[..., None]
        deep = jnp.asarray(shade.WATER_COLOR) * SUN * AMBIENT
        scene_rgb = jnp.where(g.covered[..., None], shade.water_tint(scene_rgb, dist), deep)
    # Materialise what later passes sample (XLA CPU would otherwise fuse the whole shading into
    # every bilinear tap that reads it, recomputing it a dozen times; see `jaxcaustics._kernels`).
    valid = jnp.isfinite(height[0, 0])
    scene_rgb = materialized(lambda x: x, valid, scene_rgb)
    reflection = None
    if plan.reflection:
        mirrored = mirror(camera)
        gm, over = gbuffer(mirrored, above if plan.view == "above" else mesh, scene, budgets[1])
        overflow = overflow + over
        keep = gm.covered & ((gm.point[..., 1] > 0) if plan.view == "above" else (gm.point[..., 1] < 0))
        rgb = shade_scene(gm, mirrored, scene, frame, maps, t_flat)
        reflection = materialized(lambda a, b: (a, b), valid, rgb, keep)
    water_rgb, visible, over = _water(camera, height, faces, iors, scene_rgb, g, reflection, plan, sun_dir, budgets[2])
    return jnp.where(visible[..., None], water_rgb, scene_rgb), overflow + over


_frame_jit = jax.jit(_frame, static_argnames=("plan", "budgets"))


def _budget(needed: tuple[int, int]) -> tuple[int, int]:
    """Static rasteriser budgets for work `needed` = `(rows, fragments)`: 15 % headroom, rounded
    up on a grid of ratio √2 so that moving water or a slowly orbiting camera rarely changes
    them (each change compiles the frame once more)."""
    def up(x):
        x = max(int(1.15 * x), 64)
        k = int(np.ceil(2 * np.log2(x)))
        return int(np.ceil(2 ** (k / 2)))

    return up(needed[0]), up(needed[1])


class Renderer:
    """Renders frames of one scene seen by one camera; caches what only the scene and the light
    determine (the triangulated scene, the flat-water light map) and counts the passes it runs.

    **Arguments:**

    - `scene`: a `jaxcaustics.scene.Scene` (default: `default_scene()`, the paper's Fig. 1).
    - `camera`: a `render.Camera` (default: `default_camera(view)` at 512×512).
    - `view`: `"above"` or `"below"` the water surface; default from the camera's height.
    - `chromatic`: three indices of refraction (`DISPERSION`: chromatic aberration of the
      refraction and coloured caustics) or one (`ior`).
    - `ior`: water's index without chromatic aberration (default 1.333).
    - `caustic_resolution`: R of the `(R, R)` light maps (default 256).
    - `refraction`: `"constant"` (the paper's constant-distance assumption, fast) or `"march"`
      (screen-space march of the scene's depth buffer).
    - `rim`: height of the pool's walls (and the deck around it) above the water, ≥ 0.
    - `skip`: plan away passes that cannot change the picture (`False`: run them all).
    """

    def __init__(self, scene: Scene | None = None, camera: Camera | None = None, *, view: str | None = None,
                 chromatic: bool = True, ior=DEFAULT_IOR, caustic_resolution: int = 256,
                 refraction: str = "constant", rim: float = RIM, skip: bool = True):
        self.scene = default_scene() if scene is None else scene
        if not isinstance(self.scene, Scene):
            raise TypeError(f"scene must be a jaxcaustics.scene.Scene, got {type(self.scene).__name__}")
        if camera is not None and not isinstance(camera, Camera):
            raise TypeError(f"camera must be a render.Camera, got {type(camera).__name__}")
        if view is None:
            view = "above" if camera is None or float(camera.eye[1]) > 0 else "below"
        if view not in VIEWS:
            raise ValueError(f"view must be one of {VIEWS}, got {view!r}")
        if refraction not in REFRACTIONS:
            raise ValueError(f"refraction must be one of {REFRACTIONS}, got {refraction!r}")
        if not isinstance(chromatic, (bool, np.bool_)) or not isinstance(skip, (bool, np.bool_)):
            raise TypeError("chromatic and skip must be bools")
        self._camera = default_camera(view) if camera is None else camera
        self._budgets = None
        self._faces: dict = {}
        eye_y = float(self.camera.eye[1])
        if (view == "above") != (eye_y > 0):
            raise ValueError(f"view={view!r} needs the camera {'above' if view == 'above' else 'below'} "
                             f"the water plane y = 0, but its eye is at y = {eye_y:.3g}")
        if self.scene.pool and view == "below" and not (
                np.all(np.abs(np.asarray(self.camera.eye)[[0, 2]]) < 1) and eye_y > -float(self.scene.depth)):
            raise ValueError(f"a camera below the water must be inside the pool, got eye {np.asarray(self.camera.eye)}")
        check_ior(ior)
        if np.ndim(ior) != 0:
            raise ValueError("ior must be a scalar here; chromatic=True uses render.DISPERSION")
        if isinstance(caustic_resolution, bool) or int(caustic_resolution) != caustic_resolution or caustic_resolution < 2:
            raise ValueError(f"caustic_resolution must be an integer >= 2, got {caustic_resolution!r}")
        self.view, self.chromatic, self.refraction, self.skip = view, bool(chromatic), refraction, bool(skip)
        self.resolution = int(caustic_resolution)
        self.iors = tuple(DISPERSION) if chromatic else (float(ior),)
        if not (isinstance(rim, (int, float)) and np.isfinite(rim) and rim >= 0):
            raise ValueError(f"rim must be a finite height >= 0, got {rim!r}")
        self.mesh = scene_mesh(self.scene, rim=float(rim))
        self.above = scene_mesh(self.scene, rim=float(rim), above_water_only=True)
        light = self.scene.light_dir
        self._frame = light_frame(light, self.iors[len(self.iors) // 2])
        self._t_flat = flat_transmittance(light, self.iors[len(self.iors) // 2])
        self._flat_maps = None
        self.passes_run: collections.Counter = collections.Counter()
        self.last_plan: Plan | None = None

    def _ior_arg(self):
        return jnp.asarray(self.iors if self.chromatic else self.iors[0])

    def _water_faces(self, n: int) -> jnp.ndarray:
        """The `(n, n)` water mesh's triangles, built once per grid size."""
        if n not in self._faces:
            self._faces[n] = jnp.asarray(grid_faces(n))
        return self._faces[n]

    def _work(self, height):
        """Budgets `(scene, mirrored, water)` for the current camera and water."""
        from .raster import work_needed

        def need(camera, vertices, faces):
            return _budget(work_needed(project(camera, vertices), faces, width=camera.width,
                                       height=camera.height))

        vertices, faces = grid_mesh(height)
        mirrored = mirror(self.camera)
        reflected = self.above if self.view == "above" else self.mesh
        return (need(self.camera, self.mesh.vertices, self.mesh.faces),
                need(mirrored, reflected.vertices, reflected.faces),
                need(self.camera, vertices, faces))

    @property
    def camera(self) -> Camera:
        return self._camera

    @camera.setter
    def camera(self, camera: Camera) -> None:
        """A new camera (same image size: no recompile unless the raster work outgrows the
        budgets, re-measured then)."""
        if not isinstance(camera, Camera):
            raise TypeError(f"camera must be a render.Camera, got {type(camera).__name__}")
        self._camera = camera

    def plan(self, height) -> Plan:
        """The passes that frame `height` needs (see `render.planner`)."""
        return plan_frame(height, self.scene, view=self.view, chromatic=self.chromatic,
                          refraction=self.refraction, geometry_above_water=not self.above.empty,
                          skip=self.skip)

    def light_maps(self, height, plan: Plan):
        """The light maps the plan needs: the waves' caustic maps, the cached flat-water maps
        (shadows only), or `None` (uniform light)."""
        if plan.caustics:
            return caustic_map(height, self.scene, ior=self._ior_arg(), resolution=self.resolution)
        if plan.shadows:
            if self._flat_maps is None:
                self._flat_maps = caustic_map(jnp.zeros_like(jnp.asarray(height)), self.scene,
                                              ior=self._ior_arg(), resolution=self.resolution)
            return self._flat_maps
        return None

    def __call__(self, height, timings: dict | None = None) -> jnp.ndarray:
        """Render the water `height` `(N, N)` (world units): linear RGB `(H, W, 3)`.

        With a `timings` dict, the passes are run one after the other to completion and their
        wall times (milliseconds: `"caustics"`, `"frame"`) are stored in it."""
        jc.surface.check_lit_surface(height, self.scene.floor_clearance() if self.scene.pool else None,
                                     np.asarray(self.scene.light_dir))
        height = jnp.asarray(height)
        if height.ndim != 2 or height.shape[0] != height.shape[1] or height.shape[0] < 2:
            raise ValueError(f"height must be a square (N, N) array with N >= 2, got shape {height.shape}")
        # One float type for the water and the scene (a float64 scene renders float32 water).
        height = height.astype(jnp.result_type(height.dtype, self.scene.depth.dtype, float))
        plan = self.plan(height)
        t0 = time.perf_counter()
        maps = self.light_maps(height, plan)
        if timings is not None:
            jax.block_until_ready(maps)
            timings["caustics"] = 1e3 * (time.perf_counter() - t0)
        t1 = time.perf_counter()
        iors = tuple(jnp.asarray(i, height.dtype) for i in self.iors)
        faces = self._water_faces(height.shape[0])
        args = (height, faces, self.scene, self.camera, self.mesh, self.above, maps, iors, self._t_flat,
                self._frame)
        if self._budgets is None:
            self._budgets = self._work(height)
        rgb, overflow = _frame_jit(*args, plan=plan, budgets=self._budgets)
        if int(overflow):  # the camera or the waves moved beyond the budgets: measure, redo
            self._budgets = self._work(height)
            rgb, overflow = _frame_jit(*args, plan=plan, budgets=self._budgets)
            assert not int(overflow), "rasteriser budgets from work_needed overflowed"
        if timings is not None:
            rgb.block_until_ready()
            timings["frame"] = 1e3 * (time.perf_counter() - t1)
        self.passes_run.update(plan.passes)
        self.last_plan = plan
        return rgb


def render_frame(height, scene: Scene | None = None, camera: Camera | None = None, **options) -> jnp.ndarray:
    """Render one frame of the pool: linear RGB `(H, W, 3)`.

    `height` `(N, N)` water heights (world units); `scene` (default: the paper's Fig. 1 pool and
    ball), `camera` (default: `default_camera`), and the `Renderer` options (`view`,
    `chromatic`, `ior`, `caustic_resolution`, `refraction`, `skip`). For animations build one
    `Renderer` and call it per frame: it caches the static passes.
    """
    return Renderer(scene, camera, **options)(height)
