"""The frame pipeline: the planner really skips, skipped passes change nothing, determinism,
caustics only where the water moves, views from above and below, gradients, bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxcaustics as jc
import render
from jaxcaustics.scene import Scene, default_scene
from render import frame, output
from render.frame import Renderer, default_camera, render_frame

SIZE = 48  # image side (pixels)
N = 24  # water grid
R = 24  # light maps


def waves(n=N, amplitude=0.01):
    x, z = jc.mesh(n, jnp.float64)
    return amplitude * jnp.cos(6 * x + 1.0) * jnp.cos(5 * z)


def bare_pool(**kw):
    return Scene(light_dir=(0.0, -1.0, 0.0), **kw)


def renderer(scene=None, view="above", **kw):
    return Renderer(scene, default_camera(view, SIZE, SIZE), caustic_resolution=R, **kw)


def test_planner_skips_what_cannot_change_the_picture():
    flat = jnp.zeros((N, N))
    # A bare pool, vertical sun, walls not above the water, flat water: no caustic, shadow or
    # reflection pass; one refraction sample without chromatic aberration.
    r = renderer(bare_pool(), rim=0.0, chromatic=False)
    r(flat)
    assert r.last_plan.passes == ("scene", "water", "refraction ×1", "composite")
    r(waves())
    assert r.last_plan.caustics and not r.last_plan.reflection
    assert r.passes_run["caustics"] == 1 and r.passes_run["scene"] == 2 and r.passes_run["reflection"] == 0
    # The default scene: a floating ball (reflected), a slanting sun (shadows): flat water
    # uses the cached shadow map, waves the caustic map.
    d = renderer()
    d(flat)
    assert d.last_plan.passes[0] == "shadows (cached)" and d.last_plan.reflection
    d(flat)
    d(waves())
    assert d.passes_run["shadows (cached)"] == 2 and d.passes_run["caustics"] == 1
    assert d.last_plan.channels == 3


def test_skipped_passes_had_no_effect():
    flat = jnp.zeros((N, N))
    for scene, rim in ((bare_pool(), 0.0), (default_scene(), 0.1)):
        fast = renderer(scene, rim=rim)(flat)
        full = renderer(scene, rim=rim, skip=False)(flat)
        np.testing.assert_allclose(np.asarray(fast), np.asarray(full), rtol=1e-6, atol=1e-6)


def test_deterministic_and_finite():
    h = waves()
    a = np.asarray(render_frame(h, None, default_camera("above", SIZE, SIZE), caustic_resolution=R))
    b = np.asarray(render_frame(h, None, default_camera("above", SIZE, SIZE), caustic_resolution=R))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (SIZE, SIZE, 3) and np.isfinite(a).all() and a.min() >= 0


def test_flat_water_shows_no_caustic_modulation_waves_do():
    # Seen from straight above through flat water, the bare pool's untextured floor is lit
    # uniformly: the picture varies only smoothly (view-dependent Fresnel, highlight, tint), its
    # second differences are tiny. Waves throw caustics: they are not.
    scene = bare_pool(floor_texture=np.ones((4, 4, 3)))
    # (Obliquely: the sun's glint on flat water lies below the eye, out of the crop.)
    cam = render.look_at((0.0, 3.0, 1.5), (0.0, -1.0, 0.0), fov_y_deg=30.0, width=SIZE, height=SIZE)
    centre = slice(SIZE // 2 - 8, SIZE // 2 + 8)
    flat = np.asarray(Renderer(scene, cam, caustic_resolution=R, chromatic=False)(jnp.zeros((N, N))))
    wavy = np.asarray(Renderer(scene, cam, caustic_resolution=R, chromatic=False)(waves(amplitude=0.02)))
    def roughness(img):
        g = img[centre, centre, 1]
        lap = g[2:, 1:-1] + g[:-2, 1:-1] + g[1:-1, 2:] + g[1:-1, :-2] - 4 * g[1:-1, 1:-1]
        return float(np.abs(lap).mean() / g.mean())

    assert roughness(flat) < 2e-3
    assert roughness(wavy) > 20 * roughness(flat)


def test_view_from_below_has_snells_window_and_total_internal_reflection():
    r = renderer(bare_pool(), view="below", chromatic=False)
    rgb = np.asarray(r(jnp.zeros((N, N))))
    assert np.isfinite(rgb).all()
    # The sky seen through Snell's window is brighter than the mirrored pool beyond it.
    cam = r.camera
    vertices, faces = render.grid_mesh(jnp.zeros((N, N)))
    frags = render.rasterize(cam, vertices, faces)
    assert bool(frags.covered.any())
    surface = np.asarray(render.interpolate(vertices, faces, frags))
    to_surface = surface - np.asarray(cam.eye)
    cos = to_surface[..., 1] / np.linalg.norm(to_surface, axis=-1)
    critical = np.cos(np.arcsin(1 / 1.333))
    inside = np.asarray(frags.covered) & (cos > critical + 0.05)
    beyond = np.asarray(frags.covered) & (cos < critical - 0.05)
    assert inside.sum() > 5 and beyond.sum() > 5
    assert rgb[inside].mean() > 2 * rgb[beyond].mean()


def test_shading_gradients_against_finite_differences():
    # The shading path (lighting, materials) is smooth: check it against finite differences.
    scene = default_scene()
    r = renderer(scene, chromatic=False)
    g, _ = frame.gbuffer(r.camera, r.mesh, scene)
    fr = jc.scene.light_frame(scene.light_dir, 1.333)
    maps = jnp.ones((scene.n_receivers, R, R)) * 1.1

    def f(albedo, maps):
        s = scene
        g2 = frame.GBuffer(g.point, g.normal, g.receiver, albedo, g.specular, g.shininess, g.depth)
        return frame.shade_scene(g2, r.camera, s, fr, maps, 0.98)[10:30:4, 10:30:4]

    check_grads(jax.jit(f), (g.albedo, maps), order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-5, rtol=1e-5)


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


def test_bad_frames_and_cameras():
    with pytest.raises(ValueError, match="below"):
        Renderer(None, default_camera("above", SIZE, SIZE), view="below")
    with pytest.raises(ValueError, match="inside the pool"):
        Renderer(None, render.look_at((3.0, -0.5, 0.0), (0.0, -0.5, 0.0), width=8, height=8))
    r = renderer()
    with pytest.raises(ValueError, match="height"):
        r(jnp.zeros((4, 5)))
    with pytest.raises(ValueError, match="deepest trough|floor"):
        r(jnp.full((N, N), -2.0))


def test_output_encoding_of_frames():
    rgb = np.asarray(renderer(chromatic=False)(waves()))
    png = output.image_for("f.png", rgb)
    assert png.min() >= 0 and png.max() <= 1 and png.dtype == np.float32
    np.testing.assert_array_equal(output.image_for("f.exr", rgb), rgb.astype(np.float32))
