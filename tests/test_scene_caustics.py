"""caustic_map on scenes: agreement with floor_caustics, flat water, shadows moved by the
waves, flux, dispersion, the march against the environment map, gradients."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxcaustics as jc
from jaxcaustics.metrics import caustic_error
from jaxcaustics.optics import flat_transmittance
from jaxcaustics.scene import Scene, caustic_flux, caustic_map, default_scene, environment_map, light_frame
from helpers import random_surface


def sun_with_shift(texels, resolution, depth=1.0, ior=1.333):
    """A sun whose flat-water refracted ray moves `texels` texels along +x over `depth`."""
    tan_t = texels * 2.0 / resolution / depth
    sin_i = ior * tan_t / np.sqrt(1 + tan_t**2)
    return np.array([sin_i, -np.sqrt(1 - sin_i**2), 0.0])


SUBMERGED = dict(sphere_centers=[(0.05, -0.6, -0.1)], sphere_radii=[0.25])

# --- agreement with the flat-floor path -----------------------------------------------------


@pytest.mark.parametrize("n,r", [(32, 32), (16, 32)])
def test_flat_floor_vertical_sun_is_floor_caustics(n, r):
    h = random_surface(n, 0, 0.01)
    maps = caustic_map(h, Scene(light_dir=(0, -1, 0)), resolution=r)
    floor = jc.floor_caustics(h, resolution=r)
    assert float(jnp.linalg.norm(floor - 1) / jnp.linalg.norm(floor)) > 0.05  # a real caustic
    assert float(caustic_error(maps[0], floor)) <= 1e-9
    assert float(jnp.max(jnp.abs(maps[1:]))) == 0.0  # no wall is seen by a vertical sun


def test_flat_floor_tilted_sun_is_floor_caustics_shifted():
    n = r = 32
    k = 3
    light = sun_with_shift(k, r)
    frame = light_frame(jnp.asarray(light), 1.333)
    np.testing.assert_allclose(float(frame.t0[0] / frame.t0[1]) * r / 2, -k, atol=1e-12)
    h = random_surface(n, 0, 0.01)
    maps = caustic_map(h, Scene(light_dir=light), resolution=r)
    floor = jc.floor_caustics(h, resolution=r, light_dir=light)
    # Light-space texel j holds the floor point of floor texel j + k. The last floor column
    # borders the wall x = +1, which catches some of its light (floor_caustics has no walls).
    a, b = maps[0][:, : r - k - 1], floor[:, k:-1]
    assert float(caustic_error(a, b)) <= 0.005
    assert float(jnp.sum(maps[2])) > 0  # the wall x = +1 is lit


# --- flat water: exactly 1 where lit, 0 in shadow ---------------------------------------------


def test_flat_water_vertical_sun_submerged_ball():
    n = r = 32
    scene = Scene(light_dir=(0, -1, 0), **SUBMERGED)
    maps = np.asarray(caustic_map(jnp.zeros((n, n)), scene, resolution=r))
    u, v = np.asarray(jc.mesh(r, jnp.float64)[0]), np.asarray(jc.mesh(r, jnp.float64)[1])
    dist = np.hypot(u - 0.05, v + 0.1)
    pixel = 2.0 / r
    outside, inside = dist > 0.25 + pixel, dist < 0.25 - pixel
    np.testing.assert_allclose(maps[0][outside], 1.0, atol=1e-12)
    np.testing.assert_allclose(maps[0][inside], 0.0, atol=1e-12)
    np.testing.assert_allclose(maps[5][inside], 1.0, atol=1e-12)
    np.testing.assert_allclose(maps[5][outside], 0.0, atol=1e-12)
    assert np.all(maps[1:5] == 0)


def test_flat_water_default_scene_lights_every_texel_once():
    """Tilted sun, ball through the surface: without Fresnel every texel of the pool square is
    lit on exactly one receiver (the receivers' light-space domains tile it); with Fresnel the
    ball's part above the water gets the unrefracted sun, 1/T_flat."""
    n = r = 32
    scene = default_scene()
    zero = jnp.zeros((n, n))
    plain = np.asarray(caustic_map(zero, scene, resolution=r, fresnel=False))
    np.testing.assert_allclose(plain.sum(axis=0), 1.0, atol=1e-12)
    env = environment_map(scene, r)
    maps = np.asarray(caustic_map(zero, scene, resolution=r))
    rec = np.asarray(env.receiver)
    shadow = np.asarray(env.shadow_receiver)
    # Interior texels (all 8 neighbours alike): floor lit where the floor is first, dark
    # behind the ball, whether the ball's part above or under the water blocks the light.
    first = np.where(shadow >= 0, shadow, rec)
    code = 2 * first + (shadow >= 0)  # what, and whether above the water
    pad = np.pad(code, 1, mode="edge")
    same = np.all([pad[1 + di:1 + di + r, 1 + dj:1 + dj + r] == code for di in (-1, 0, 1) for dj in (-1, 0, 1)], axis=0)
    lit_floor, behind_ball = same & (first == 0), same & (first == 5)
    assert lit_floor.sum() > 500 and behind_ball.sum() > 10
    np.testing.assert_allclose(maps[0][lit_floor], 1.0, atol=1e-12)
    np.testing.assert_allclose(maps[0][behind_ball], 0.0, atol=1e-12)
    above = behind_ball & (shadow == 5)
    assert above.sum() > 10
    direct = 1.0 / float(flat_transmittance(scene.light_dir, 1.333))
    np.testing.assert_allclose(maps[5][above], direct, atol=1e-12)
    assert np.max(maps[2]) == pytest.approx(1.0) and np.max(maps[4]) == pytest.approx(1.0)


# --- the waves move the shadows --------------------------------------------------------------


def test_waves_move_the_submerged_balls_shadow():
    n = r = 32
    scene = Scene(light_dir=(0, -1, 0), **SUBMERGED)
    flat = np.asarray(caustic_map(jnp.zeros((n, n)), scene, resolution=r))[0]
    a = np.asarray(caustic_map(random_surface(n, 1, 0.01), scene, resolution=r))[0]
    b = np.asarray(caustic_map(random_surface(n, 2, 0.01), scene, resolution=r))[0]
    geometric = flat < 0.5
    # Light bent into the geometric shadow, differently by the two wave states.
    assert a[geometric].max() > 0.2 and b[geometric].max() > 0.2
    changed = np.abs((a < 0.5).astype(int) - (b < 0.5).astype(int)).sum()
    assert changed >= 4
    assert np.abs(a - b)[np.abs(flat - 0.5) < 0.5].max() > 0.3  # along the shadow's edge


# --- flux ------------------------------------------------------------------------------------


def test_flux_is_conserved():
    n = r = 32
    # Vertical sun, walls out of reach: all that enters lands, on the floor or the ball.
    scene = Scene(light_dir=(0, -1, 0), **SUBMERGED)
    entering, landed = caustic_flux(random_surface(n, 1, 0.01), scene, resolution=r)
    assert float(landed[5]) > 0.1
    np.testing.assert_allclose(float(jnp.sum(landed)), float(entering), rtol=1e-12)
    # Tilted sun, flat water, ball through the surface: every cell lands in the chart.
    entering, landed = caustic_flux(jnp.zeros((n, n)), default_scene(), resolution=r)
    np.testing.assert_allclose(float(jnp.sum(landed)), float(entering), rtol=1e-12)


def test_three_iors_are_three_maps():
    n = r = 16
    scene = default_scene()
    h = random_surface(n, 3, 0.01)
    iors = jnp.array([1.331, 1.333, 1.337])
    maps = caustic_map(h, scene, resolution=r, ior=iors)
    assert maps.shape == (scene.n_receivers, r, r, 3)
    for c in range(3):
        np.testing.assert_allclose(maps[..., c], caustic_map(h, scene, resolution=r, ior=iors[c]), atol=1e-12)
    assert float(jnp.max(jnp.abs(maps[..., 0] - maps[..., 2]))) > 1e-3


# --- march against the environment map --------------------------------------------------------


def test_refined_march_beats_the_fixed_step_march():
    n = r = 32
    h = random_surface(n, 1, 0.02)
    scene = Scene(light_dir=(0, -1, 0))
    exact = caustic_map(h, scene, resolution=r)
    env = environment_map(scene, r)
    naive = caustic_map(h, scene, resolution=r, method="march", steps=50, refine=0, environment=env)
    refined = caustic_map(h, scene, resolution=r, method="march", steps=2, refine=1, environment=env)
    assert float(caustic_error(naive[0], exact[0])) > 0.005
    assert float(caustic_error(refined[0], exact[0])) < 1e-9  # a flat floor: secant is exact


def test_march_on_the_default_scene_is_close_to_exact():
    n = r = 32
    scene = default_scene()
    h = random_surface(n, 1, 0.02)
    exact = caustic_map(h, scene, resolution=r)
    env = environment_map(scene, 4 * r)
    refined = caustic_map(h, scene, resolution=r, method="march", environment=env)
    err = float(jnp.linalg.norm(refined - exact) / jnp.linalg.norm(exact - 1))
    assert err < 0.01
    inline = caustic_map(h, scene, resolution=r, method="march")  # environment built inside
    assert inline.shape == exact.shape


# --- gradients -------------------------------------------------------------------------------


def test_gradients_in_heights_light_and_ball():
    n = r = 16
    scene = Scene(light_dir=(0.1, -1.0, 0.05), **SUBMERGED)
    h = random_surface(n, 4, 0.01)
    light = jnp.asarray(scene.light_dir)
    center = scene.sphere_centers[0]
    weights = jax.random.normal(jax.random.PRNGKey(0), (scene.n_receivers, r, r))

    def of_height(h):
        return caustic_map(h, scene, resolution=r)

    def of_light(l):
        return caustic_map(h, scene, light_dir=l, resolution=r)

    def of_center(c):
        return caustic_map(h, eqx.tree_at(lambda s: s.sphere_centers, scene, c[None]), resolution=r)

    for f, x in ((of_height, h), (of_light, light), (of_center, center)):
        check_grads(f, (x,), order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-5, rtol=1e-5)
        g = jax.grad(lambda x: jnp.sum(weights * f(x)))(x)
        assert float(jnp.max(jnp.abs(g))) > 1e-3  # not a vacuous check
