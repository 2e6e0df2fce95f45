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
4. **water** — each pixel's ray meets the water's heightfield (`render.heightfield`: a few
   regula falsi steps, no triangles); per pixel the surface normal, the Fresnel reflectance,
   and the refraction: three refracted rays (chromatic aberration) sampling the scene image
   where they meet the scene, under the paper's constant-distance assumption (`"constant"`: the
   distance to the scene behind the pixel) or by marching the scene's depth buffer
   (`"march"`). From below, total internal reflection beyond the critical angle and the sky
   inside Snell's window.
5. **composite** — water where it is nearer than the scene, the scene elsewhere, the sky behind.

Only the water changes per frame. `static_pass` (`render.static`, one jit) computes once per
camera what the scene, the light and the camera fix: both G-buffers (rasterised), the
scene's shading split into fixed terms that the light maps scale (`SceneLight`: Phong is linear
in the light), the reflection texture from above (lit by the sun directly), the pixel rays, and
the list of pixels that can see water. `frame_pass` (one jit per plan) runs the per-frame passes on top of it.
`Renderer` caches the static pass until the camera changes, and the flat-water light map, and
counts the passes it runs (`render.planner`). `render_frame` is the one-call form. Output:
linear RGB `(H, W, 3)`; tone mapping and sRGB happen only when writing 8-bit images
(`render.output`).
"""

from __future__ import annotations

import collections
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import jaxcaustics as jc
from jaxcaustics.optics import DEFAULT_IOR, check_ior, flat_transmittance
from jaxcaustics.scene import Scene, caustic_map, default_scene, light_frame

from . import heightfield, shade
from ._once import once
from .camera import Camera, clip_to_pixels, linear_depth, look_at, mirror, project
from .geometry import RIM, scene_mesh
from .planner import REFRACTIONS, VIEWS, Plan, plan_frame
from .static import AMBIENT, SUN, WATER_BOUND, StaticPass, _bucket, compact_rays, light_scene, static_pass

DISPERSION = (1.331, 1.333, 1.338)
"""Water's index of refraction for red, green and blue light (chromatic aberration)."""

MARCH_STEPS = 16
"""Screen-space steps of the `"march"` refraction (then two secant refinements)."""


def default_camera(view: str = "above", width: int = 512, height: int = 512) -> Camera:
    """The paper's Fig. 1 view from above the pool (or Fig. 10's from below the surface)."""
    if view == "above":
        return look_at((0.0, 2.3, 2.0), (0.0, -0.55, -0.3), fov_y_deg=45.0, width=width, height=height)
    return look_at((0.0, -0.6, 0.9), (0.0, -0.15, -0.6), fov_y_deg=75.0, width=width, height=height)




def _refract_sample(camera, depth_texels, surface, direction, distance, refraction: str):
    """Where refracted rays from the water `surface` meet the scene, as pixel coordinates, and
    the distance travelled in water. `"constant"`: at `distance` along the ray (the paper's
    constant-distance assumption, here the distance to the scene behind the pixel);
    `"march"`: the first crossing of the scene's linear depth (`depth_texels` `(H·W, 1)`) by a
    screen-space march over `[0, 2·distance]`, refined by two secant steps."""
    if refraction == "constant":
        q = _project_pixels(camera, surface + direction * distance[..., None])
        return q[..., 0], q[..., 1], distance
    w, h = camera.width, camera.height

    def gap(s):  # > 0 while the ray is in front of the scene
        q = _project_pixels(camera, surface + direction * s[..., None])
        taps = once(lambda a, b: shade.bilinear_taps(w, h, a, b)[:3], q[..., 0], q[..., 1])
        scene = shade.sample_taps(depth_texels, (*taps, int(w > 1), w * int(h > 1)))[..., 0]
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

    def secant(_, c):
        lo, hi = c
        glo, ghi = gap(lo)[0], gap(hi)[0]
        mid = lo + (hi - lo) * glo / jnp.where(glo - ghi != 0, glo - ghi, 1.0)
        mid = jnp.clip(mid, lo, hi)
        behind = gap(mid)[0] <= 0
        return jnp.where(behind, lo, mid), jnp.where(behind, mid, hi)

    lo, hi = jax.lax.fori_loop(0, 2, secant, (lo, hi))
    s = jnp.where(found, hi, distance)
    q = _project_pixels(camera, surface + direction * s[..., None])
    return q[..., 0], q[..., 1], s


def _project_pixels(camera: Camera, points):
    return clip_to_pixels(camera, project(camera, points))


def _sample(texels, camera, px, py):
    """Bilinear samples `(…, C)` of an image's `texels` `(H·W, C)`; the taps are materialised
    once (XLA CPU would recompute them into each of the four gathers)."""
    w, h = camera.width, camera.height
    taps = once(lambda a, b: shade.bilinear_taps(w, h, a, b)[:3], px, py)
    return shade.sample_taps(texels, (*taps, int(w > 1), w * int(h > 1)))


def _water(camera, height, iors, scene_texels, st: StaticPass, reflection, plan: Plan, sun_dir):
    """The water surface's colour `(…, 3)` and where it is the nearest thing seen `(…)`, at the
    pixels of `st.rays` (`(H, W)` or `(M,)`).

    Each pixel's ray meets the heightfield (`render.heightfield`: no triangles); its normal
    from the heights' interpolated slopes; `reflection` the premultiplied texture `(H·W, 4)`."""
    n_grid = height.shape[0]
    rays = st.rays

    def geometry(height, origin, direction, span):
        t, hit = heightfield.intersect(height, origin, direction, span=span)
        surface = origin + t[..., None] * direction
        n_up = heightfield.surface_normal(heightfield.slope_table(height), n_grid, surface[..., 0], surface[..., 2])
        return t, hit, surface, n_up

    # Each stage's result is materialised once: XLA CPU would fuse (and repeat) the gathers
    # behind it into every consumer.
    t, hit, surface, n_up = once(geometry, height, rays.origin, rays.direction, rays.span)
    visible = hit & (t < rays.t_scene)
    view = rays.direction
    dist_scene = jnp.where(jnp.isfinite(rays.t_scene), shade.norm(rays.point - surface)[..., 0], 2.0)
    mid = iors[len(iors) // 2]
    # Reflection: at the viewport position pushed along the normal (the paper's heuristic).
    pix = _project_pixels(camera, surface)
    offset = 0.08 * camera.width
    rx, ry = pix[..., 0] + offset * n_up[..., 0], pix[..., 1] + offset * n_up[..., 2]
    if plan.view == "above":
        n = n_up
        _, trans = shade.refract(view, n, mid)
        sky = shade.sky(shade.reflect(view, n), sun_dir)
        if reflection is None:
            reflected = sky
        else:
            r = once(lambda a, b: _sample(reflection, camera, a, b), rx, ry)
            reflected = r[..., :3] + sky * (1 - r[..., 3:])
        depth_texels = st.depth.reshape(-1, 1)
        channels = []
        for c, ior in enumerate(iors):
            t_dir, _ = shade.refract(view, n, ior)
            px, py, travelled = _refract_sample(camera, depth_texels, surface, t_dir, dist_scene, plan.refraction)
            sample = once(lambda a, b: _sample(scene_texels, camera, a, b), px, py)
            sample = sample if len(iors) == 1 else sample[..., c:c + 1]
            keep = jnp.exp(-jnp.asarray(shade.WATER_ABSORPTION) * travelled[..., None])
            if len(iors) > 1:
                keep = keep[..., c:c + 1]
            channels.append((sample, keep))
        sample = channels[0][0] if len(iors) == 1 else jnp.concatenate([a for a, _ in channels], -1)
        keep = channels[0][1] if len(iors) == 1 else jnp.concatenate([b for _, b in channels], -1)
        refracted = sample * keep + jnp.asarray(shade.WATER_COLOR) * (1.0 - keep)  # `shade.water_tint`
        rgb = (1 - trans) * reflected + trans * refracted
    else:
        n = -n_up  # facing the camera below
        t_out, trans = shade.refract(view, n, 1.0 / mid)  # exactly 0 beyond the critical angle
        window = shade.sky(t_out, sun_dir)
        r = once(lambda a, b: _sample(reflection, camera, a, b), rx, ry)
        under = jnp.asarray(shade.WATER_COLOR) * SUN * AMBIENT
        reflected = r[..., :3] + under * (1 - r[..., 3:])
        rgb = (1 - trans) * reflected + trans * window
        rgb = shade.water_tint(rgb, t[..., None])
    return rgb, visible


def _frame(height, maps, st: StaticPass, camera, iors, t_flat, sun_dir, plan: Plan):
    """The planned per-frame passes on top of the camera's `StaticPass`: `(H, W, 3)` linear RGB."""
    scene_rgb = light_scene(st.light, maps, t_flat)
    scene_rgb = jnp.where(st.covered[..., None], scene_rgb, st.background)
    # Materialise what later passes sample (XLA CPU would otherwise fuse the whole shading into
    # every bilinear tap that reads it; see `render._once`).
    scene_rgb = once(lambda x: x, scene_rgb)
    reflection = st.reflection
    if plan.reflection and plan.view == "below":
        terms, seen = st.reflection
        rgb = light_scene(terms, maps, t_flat) * seen
        reflection = once(lambda a: a, jnp.concatenate([rgb, seen], -1).reshape(-1, 4))
    if not plan.reflection:
        reflection = None
    flat = scene_rgb.reshape(-1, 3)
    water_rgb, visible = _water(camera, height, iors, flat, st, reflection, plan, sun_dir)
    pixels = st.rays.pixels
    if pixels is None:
        return jnp.where(visible[..., None], water_rgb, scene_rgb)
    # Only the candidate pixels can show water (padding repeats one of them: same values).
    return flat.at[pixels].set(jnp.where(visible[..., None], water_rgb, flat[pixels])).reshape(scene_rgb.shape)


frame_pass = jax.jit(_frame, static_argnames=("plan",))
"""`frame_pass(height, maps, static, camera, iors, t_flat, sun_dir, plan)` → `(H, W, 3)`: the
per-frame passes (scene lighting, reflection from below, water, refraction, composite)."""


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
    """Renders frames of one scene seen by one camera; caches what only the scene, the light and
    the camera determine (the triangulated scene, the flat-water light map, the `StaticPass`)
    and counts the passes it runs.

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
        self._static = None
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

    def _work(self):
        """Rasteriser budgets `(scene, mirrored)` for the current camera."""
        from .raster import work_needed

        def need(camera, vertices, faces):
            return _budget(work_needed(project(camera, vertices), faces, width=camera.width,
                                       height=camera.height))

        mirrored = mirror(self.camera)
        reflected = self.above if self.view == "above" else self.mesh
        return (need(self.camera, self.mesh.vertices, self.mesh.faces),
                need(mirrored, reflected.vertices, reflected.faces))

    def _camera_key(self):
        c = self.camera
        return (c.kind, c.width, c.height) + tuple(np.asarray(a).tobytes() for a in (c.eye, c.rotation, c.scale, c.near, c.far))

    def static(self, plan: Plan, water: int, timings: dict | None = None, *, bounded: bool = True) -> StaticPass:
        """The camera's `StaticPass` for an `(water, water)` grid (cached until the camera
        changes; its rasteriser budgets re-measured when outgrown). `bounded`: for water within
        `|h| ≤ WATER_BOUND`, whose pass traces only the pixels that can see such water."""
        key = (self._camera_key(), plan.reflection, water)
        if self._static is None or self._static[0] != key:
            self._static = (key, self._static_pass(plan, water, timings))
        return self._static[1][1 if bounded else 0]

    def _static_pass(self, plan: Plan, water: int, timings: dict | None):
        t0 = time.perf_counter()
        if self._budgets is None:
            self._budgets = self._work()
        maps_shape = (int(self.scene.n_receivers), self.resolution)
        args = (self.camera, self.scene, self.mesh, self.above, self._frame, maps_shape)
        kw = dict(view=self.view, reflection=plan.reflection, water=int(water))
        st = static_pass(*args, **kw, budgets=self._budgets)
        if int(st.overflow):  # the camera moved beyond the budgets: measure, redo
            self._budgets = self._work()
            st = static_pass(*args, **kw, budgets=self._budgets)
            assert not int(st.overflow), "rasteriser budgets from work_needed overflowed"
        # The water pass traces only the pixels that can see water (a static list per camera,
        # padded to a bucket size by repeating one of them).
        pixels = np.flatnonzero(np.asarray(st.candidate))
        pixels = np.resize(pixels if pixels.size else np.zeros(1, np.int64), _bucket(pixels.size))
        compact = eqx.tree_at(lambda s: s.rays, st, compact_rays(st.rays, jnp.asarray(pixels, jnp.int32)))
        st = (st, compact)
        if timings is not None:
            jax.block_until_ready(st)
            timings["static"] = 1e3 * (time.perf_counter() - t0)
        self.passes_run.update(["static (per camera)"])
        return st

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
        wall times (milliseconds) are stored in it: `"caustics"` (the light maps), `"static"`
        (only when the camera changed: G-buffers and their fixed shading, `StaticPass`) and
        `"frame"` (everything per frame after the light maps)."""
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
        bounded = float(np.max(np.abs(np.asarray(height)))) <= WATER_BOUND
        st = self.static(plan, height.shape[0], timings, bounded=bounded)
        t1 = time.perf_counter()
        iors = tuple(jnp.asarray(i, height.dtype) for i in self.iors)
        rgb = frame_pass(height, maps, st, self.camera, iors, self._t_flat, jnp.stack(self._frame.l), plan=plan)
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
