"""`jaxcaustics bench render`: per-pass and per-frame time of the whole picture.

The default scene (the paper's Fig. 1: tiled pool, floating ball, slanting sun) at 512×512 with
256² water and 256² light maps, float32, one water step per frame. Every time is the median of
repeats after warm-up (`block_until_ready`), compile times reported apart. Rows:

- the frame's passes one by one: water step, caustic maps, the static pass (per camera: the
  scene's and the mirrored G-buffers with their fixed shading terms; cached across frames),
  the scene's lighting by the light maps, the water's heightfield ray-cast, and all per-frame
  passes after the light maps together,
- whole frames (`Renderer`, one jit per plan) with the planner on and off, on moving and on
  flat water, with and without chromatic aberration, refraction by constant distance and by
  depth march, and from below the surface.

Frames per second count the water step, the caustic maps and every per-frame pass (the static
pass runs once per camera: a moving camera adds its row).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path

REPEATS, QUICK_REPEATS = 7, 3


def _median_ms(fn, repeats):
    import jax

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def _timed(fn, repeats):
    """`(compile_s, median_ms)` of a thunk: its first call (compilation) timed apart."""
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    return time.perf_counter() - t0, _median_ms(fn, repeats)


def main(args) -> int:
    import jax
    import jax.numpy as jnp
    import numpy as np

    import jaxcaustics as jc
    from jaxcaustics.drops import default_drops
    from jaxcaustics.files import write_json
    from jaxcaustics.image import write_image
    from jaxcaustics.scene import default_scene

    from . import frame, heightfield, static
    from .output import display_image

    quick = bool(args.quick)
    size, n = (256, 128) if quick else (512, 256)
    repeats = QUICK_REPEATS if quick else REPEATS
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    params = jc.WaterParams()
    state = jc.simulate(jc.rest_state(n), params, 120, drops=default_drops(3, None, 120))
    h = state.height
    scene = default_scene()
    print(f"render benchmark: default scene, {size}×{size} image, {n}² water, {n}² light maps, "
          f"float32, {jax.devices()[0].platform}; median of {repeats} after warm-up")

    rows = []

    def row(name, compile_s, ms, **extra):
        rows.append(dict(name=name, compile_s=compile_s, ms=ms, **extra))
        print(f"  {name:<58} {ms:8.1f} ms   (compile {compile_s:5.1f} s)", flush=True)

    # -- the passes one by one ---------------------------------------------------------------
    r = frame.Renderer(scene, frame.default_camera("above", size, size), caustic_resolution=n)
    r(h)
    plan = r.plan(h)
    cam = r.camera
    iors = tuple(jnp.asarray(i, h.dtype) for i in r.iors)
    sun = jnp.stack(r._frame.l)
    step = jax.jit(lambda s: jc.step(s, params))
    row("water step", *_timed(lambda: step(state), repeats))
    row("caustic maps (3 channels)", *_timed(lambda: r.light_maps(h, plan), repeats))
    maps = r.light_maps(h, plan)
    maps_shape = (int(scene.n_receivers), r.resolution)
    static_run = lambda: static.static_pass(cam, scene, r.mesh, r.above, r._frame, maps_shape, view="above",
                                       reflection=plan.reflection, budgets=r._budgets, water=n)
    row("static: G-buffers, lighting terms, reflection (per camera)", *_timed(static_run, repeats))
    st = r.static(plan, n)  # with the water's rays compacted to the pixels that can see water
    light = jax.jit(static.light_scene)
    row("scene lighting (light maps × fixed terms)", *_timed(lambda: light(st.light, maps, r._t_flat), repeats))
    cast = jax.jit(heightfield.intersect)
    row("water ray-cast (heightfield hits)", *_timed(lambda: cast(h, st.rays.origin, st.rays.direction), repeats))
    per_frame = lambda: frame.frame_pass(h, maps, st, cam, iors, r._t_flat, sun, plan=plan)
    row("per frame: lighting, water, refraction ×3, composite", *_timed(per_frame, repeats))

    # -- whole frames ------------------------------------------------------------------------
    flat = jnp.zeros_like(h)
    variants = [
        ("frame, planner on", dict(), h),
        ("frame, planner off", dict(skip=False), h),
        ("frame, flat water, planner on", dict(), flat),
        ("frame, flat water, planner off", dict(skip=False), flat),
        ("frame, no chromatic aberration", dict(chromatic=False), h),
        ("frame, refraction by depth march", dict(refraction="march"), h),
        ("frame from below", dict(view="below"), h),
    ]
    image = None
    for name, kw, heights in variants:
        view = kw.get("view", "above")
        rr = frame.Renderer(scene, frame.default_camera(view, size, size), caustic_resolution=n, **kw)
        compile_s, ms = _timed(lambda: rr(heights), repeats)
        total = ms + rows[0]["ms"]  # one water step per frame
        row(name, compile_s, ms, passes=list(rr.last_plan.passes), frame_with_step_ms=total,
            fps=1e3 / total)
        if image is None:
            image = np.asarray(rr(heights))
    default = rows[-len(variants)]
    print(f"\nwhole frame (water step + caustics + every pass), planner on: "
          f"{default['frame_with_step_ms']:.1f} ms = {default['fps']:.1f} frames/s")
    write_image(out / "render.png", display_image(image))
    result = dict(quick=quick, size=size, water=n, light_maps=n, repeats=repeats,
                  device=str(jax.devices()[0]), dtype="float32", rows=rows,
                  wall_s=time.perf_counter() - started)
    write_json(out / "render.json", result)
    print(f"wrote {out / 'render.json'} and {out / 'render.png'} ({result['wall_s']:.0f} s)")
    return 0
