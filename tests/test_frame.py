"""The frame pipeline: the planner really skips, skipped passes change nothing, determinism,
caustics only where the water moves, views from above and below, gradients, bad input.

Every compiled frame costs seconds, so the tests share a few renderers (one per plan they
need) through module-scoped fixtures, on a tiny image, and without chromatic aberration except
where it is the point.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import check_grads64

import jaxcaustics as jc
import render
from jaxcaustics.scene import Scene, tile_texture
from render import output, static
from render.frame import Renderer, default_camera, render_frame

SIZE = 32  # image side (pixels)
N = 16  # water grid
R = 16  # light maps
FLAT = jnp.zeros((N, N))


def waves(amplitude=0.01):
    x, z = jc.mesh(N, jnp.float64)
    return amplitude * jnp.cos(6 * x + 1.0) * jnp.cos(5 * z)


def bare_pool():
    """The pool alone under a vertical sun, untextured (plain white tiles)."""
    return Scene(light_dir=(0.0, -1.0, 0.0), floor_texture=np.ones_like(tile_texture()))


def renderer(scene=None, view="above", camera=None, **kw):
    camera = default_camera(view, SIZE, SIZE) if camera is None else camera
    return Renderer(scene, camera, view=view, caustic_resolution=R, **kw)


@pytest.fixture(scope="module")
def bare():
    """Bare pool, walls not above the water, one refraction sample; its plans are compiled once."""
    return renderer(bare_pool(), rim=0.0, chromatic=False)


@pytest.fixture(scope="module")
def pool():
    """The default scene (floating ball, slanting sun), one refraction sample."""
    return renderer(chromatic=False)


def test_planner_skips_what_cannot_change_the_picture(bare, pool):
    # Bare pool, vertical sun, nothing above the water, flat water: no caustic, shadow or
    # reflection pass; one refraction sample without chromatic aberration.
    before = dict(bare.passes_run)
    bare(FLAT)
    assert bare.last_plan.passes == ("scene", "water", "refraction ×1", "composite")
    bare(waves())
    assert bare.last_plan.caustics and not bare.last_plan.reflection
    ran = {k: bare.passes_run[k] - before.get(k, 0) for k in bare.passes_run}
    assert ran.get("caustics") == 1 and ran["scene"] == 2 and ran.get("reflection", 0) == 0
    # The default scene: a floating ball (reflected), a slanting sun (shadows): flat water
    # uses the cached shadow map, computed once; waves the caustic map.
    before = dict(pool.passes_run)
    pool(FLAT)
    assert pool.last_plan.passes[0] == "shadows (cached)" and pool.last_plan.reflection
    cached = pool._flat_maps
    pool(FLAT)
    assert pool._flat_maps is cached
    pool(waves())
    ran = {k: pool.passes_run[k] - before.get(k, 0) for k in pool.passes_run}
    assert ran["shadows (cached)"] == 2 and ran["caustics"] == 1
    # Chromatic aberration: three refraction samples (planned without compiling anything).
    assert renderer().plan(FLAT).channels == 3


def test_skipped_passes_had_no_effect(bare, pool):
    for fast in (bare, pool):
        full = renderer(fast.scene, rim=0.0 if fast is bare else 0.1, chromatic=False, skip=False)
        a, b = np.asarray(fast(FLAT)), np.asarray(full(FLAT))
        assert full.last_plan.caustics and full.last_plan.reflection
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)


def test_deterministic_and_finite(pool):
    h = waves()
    a, b = np.asarray(pool(h)), np.asarray(pool(h))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (SIZE, SIZE, 3) and np.isfinite(a).all() and a.min() >= 0
    png = output.image_for("f.png", a)
    assert png.min() >= 0 and png.max() <= 1 and png.dtype == np.float32
    np.testing.assert_array_equal(output.image_for("f.exr", a), a.astype(np.float32))


def test_flat_water_shows_no_caustic_modulation_waves_do(bare):
    # Seen through flat water, the untextured floor of the bare pool is lit uniformly: the
    # picture varies only smoothly (view-dependent Fresnel, highlight, tint) and its second
    # differences are tiny. Waves throw caustics: they are not. (Looking down obliquely at the
    # floor's middle: the sun's glint on flat water lies below the eye, out of the crop.)
    r = renderer(bare.scene, rim=0.0, chromatic=False,
                 camera=render.look_at((0.0, 3.0, 1.5), (0.0, -1.0, 0.0), fov_y_deg=30.0, width=SIZE, height=SIZE))
    centre = slice(SIZE // 2 - 6, SIZE // 2 + 6)

    def roughness(img):
        g = np.asarray(img)[centre, centre, 1]
        lap = g[2:, 1:-1] + g[:-2, 1:-1] + g[1:-1, 2:] + g[1:-1, :-2] - 4 * g[1:-1, 1:-1]
        return float(np.abs(lap).mean() / g.mean())

    flat, wavy = roughness(r(FLAT)), roughness(r(waves(0.02)))
    assert flat < 3e-3
    assert wavy > 10 * flat


def test_view_from_below_has_snells_window_and_total_internal_reflection(bare):
    # The bare pool as the fixture builds it (walls not above the water): its mesh, whose
    # rasteriser-budget programs are compiled already.
    r = renderer(bare.scene, view="below", rim=0.0, chromatic=False)
    rgb = np.asarray(r(FLAT))
    assert np.isfinite(rgb).all()
    # The sky seen through Snell's window is brighter than the mirrored pool beyond it. Where
    # each pixel's ray meets the (flat) surface, its angle to the vertical:
    cam = r.camera
    jj, ii = np.meshgrid(np.arange(SIZE) + 0.5, np.arange(SIZE) + 0.5)
    point, hit = render.unproject_to_plane(cam, jj, ii, 0.0)
    point, hit = np.asarray(point), np.asarray(hit)
    on_water = hit & (np.abs(point[..., 0]) < 0.95) & (np.abs(point[..., 2]) < 0.95)
    to_surface = np.where(on_water[..., None], point - np.asarray(cam.eye), 1.0)
    cos = to_surface[..., 1] / np.linalg.norm(to_surface, axis=-1)
    critical = np.cos(np.arcsin(1 / 1.333))
    inside = on_water & (cos > critical + 0.05)
    beyond = on_water & (cos < critical - 0.05)
    assert inside.sum() > 5 and beyond.sum() > 5
    assert rgb[inside].mean() > 2 * rgb[beyond].mean()


def test_shading_gradients_against_finite_differences(pool):
    # The shading path (lighting, materials, light maps) is smooth: finite differences agree.
    scene = pool.scene
    g, _ = static.gbuffer(pool.camera, pool.mesh, scene)
    light = jc.scene.light_frame(scene.light_dir, 1.333)
    maps = jnp.ones((scene.n_receivers, R, R)) * 1.1

    def f(albedo, maps):
        g2 = static.GBuffer(g.point, g.normal, g.receiver, albedo, g.specular, g.shininess, g.depth)
        return static.shade_scene(g2, pool.camera, scene, light, maps, 0.98)[8:24:4, 8:24:4]

    check_grads64(jax.jit(f), (g.albedo, maps))


def test_static_pass_runs_once_per_camera(pool):
    # What only the scene, light and camera fix (G-buffers, their shading terms, the reflection
    # from above) is computed once per camera; a new camera recomputes it and changes the picture.
    key = "static (per camera)"
    pool(waves())
    runs = pool.passes_run[key]
    a = np.asarray(pool(waves(0.02)))
    pool.camera = default_camera("above", SIZE, SIZE)  # equal values: still cached
    pool(waves())
    assert pool.passes_run[key] == runs
    original = pool.camera
    pool.camera = render.look_at((0.4, 2.0, 2.1), (0.0, -0.5, -0.3), fov_y_deg=45.0, width=SIZE, height=SIZE)
    try:
        b = np.asarray(pool(waves(0.02)))
        assert pool.passes_run[key] == runs + 1
        assert np.abs(a - b).mean() > 0.01
    finally:
        pool.camera = original
    np.testing.assert_array_equal(np.asarray(pool(waves(0.02))), a)


def test_render_frame_is_the_renderer():
    # The one-call form with chromatic aberration (three samples) on the default scene.
    rgb = np.asarray(render_frame(waves(), None, default_camera("above", SIZE, SIZE), caustic_resolution=R))
    assert rgb.shape == (SIZE, SIZE, 3) and np.isfinite(rgb).all()


@pytest.mark.parametrize(
    "kwargs, exc, name",
    [
        ({"view": "sideways"}, ValueError, "view"),
        ({"refraction": "exact"}, ValueError, "refraction"),
        ({"caustic_resolution": 0}, ValueError, "caustic_resolution"),
        ({"rim": -1.0}, ValueError, "rim"),
        ({"ior": 0.5}, ValueError, "ior"),
        ({"scene": "pool"}, TypeError, "scene"),
        ({"camera": "front"}, TypeError, "camera"),
    ],
)
def test_bad_renderer_arguments(kwargs, exc, name):
    with pytest.raises(exc, match=name):
        Renderer(**kwargs)


def test_bad_frames_and_cameras(pool):
    with pytest.raises(ValueError, match="below"):
        Renderer(None, default_camera("above", SIZE, SIZE), view="below")
    with pytest.raises(ValueError, match="inside the pool"):
        Renderer(None, render.look_at((3.0, -0.5, 0.0), (0.0, -0.5, 0.0), width=8, height=8))
    with pytest.raises(ValueError, match="height"):
        pool(jnp.zeros((4, 5)))
    with pytest.raises(ValueError, match="deepest trough|floor"):
        pool(jnp.full((N, N), -2.0))
