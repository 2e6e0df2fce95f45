"""render.shade: Fresnel limits, total internal reflection, Phong, tint, sky, texture sampling,
and gradients of the shading path."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from render import output, shade
from helpers import check_grads64

IOR = 1.333


def view_ray(theta):
    """Unit rays travelling down onto flat water at incidence angle `theta` (radians)."""
    return jnp.stack([jnp.sin(theta), -jnp.cos(theta), jnp.zeros_like(theta)], -1)


UP = jnp.array([0.0, 1.0, 0.0])


def test_fresnel_normal_incidence_and_grazing():
    _, t = shade.refract(view_ray(jnp.array([0.0])), UP[None], IOR)
    np.testing.assert_allclose(1 - t[0, 0], ((IOR - 1) / (IOR + 1)) ** 2, rtol=1e-12)  # ≈ 0.0204
    assert abs(float(1 - t[0, 0]) - 0.02) < 0.001
    _, t = shade.refract(view_ray(jnp.array([np.pi / 2 - 1e-4])), UP[None], IOR)
    assert float(1 - t[0, 0]) > 0.999
    theta = jnp.linspace(0.0, 1.5, 50)
    _, t = shade.refract(view_ray(theta), jnp.broadcast_to(UP, (50, 3)), IOR)
    assert np.all(np.diff(np.asarray(1 - t[:, 0])) > 0)  # reflectance rises with incidence


def test_total_internal_reflection_from_below():
    critical = np.arcsin(1 / IOR)
    theta = jnp.array([critical - 0.01, critical + 0.01, 1.2])
    up_rays = jnp.stack([jnp.sin(theta), jnp.cos(theta), jnp.zeros_like(theta)], -1)
    down = jnp.broadcast_to(-UP, (3, 3))  # the normal facing the ray, which comes from below
    t_dir, t = shade.refract(up_rays, down, 1 / IOR)
    assert float(t[0, 0]) > 0.3  # inside Snell's window: light gets out
    np.testing.assert_array_equal(np.asarray(t[1:, 0]), 0.0)  # beyond it: all reflected
    # Inside the window the refracted ray obeys Snell's law going out.
    np.testing.assert_allclose(float(t_dir[0, 0]), IOR * np.sin(critical - 0.01), rtol=1e-10)
    g = jax.grad(lambda a: shade.refract(jnp.array([[jnp.sin(a), jnp.cos(a), 0.0]]), -UP[None], 1 / IOR)[1].sum())
    assert np.isfinite(g(1.2)) and np.isfinite(g(0.3))


def test_phong_diffuse_and_highlight():
    n = jnp.array([[0.0, 1.0, 0.0]])
    l = jnp.array([[0.0, 1.0, 0.0]])
    out = shade.phong(jnp.array([[0.5, 0.4, 0.3]]), n, l, l, specular=0.2, shininess=10.0)
    np.testing.assert_allclose(out, [[0.7, 0.6, 0.5]], rtol=1e-12)
    behind = shade.phong(jnp.ones((1, 3)), n, -l, l, specular=1.0)
    np.testing.assert_array_equal(behind, 0.0)
    tilted = jnp.array([[np.sin(0.5), np.cos(0.5), 0.0]])
    out = shade.phong(jnp.ones((1, 3)), n, tilted, jnp.array([[0.0, 0.0, 1.0]]))
    np.testing.assert_allclose(out, np.cos(0.5), rtol=1e-12)


def test_water_tint_identity_and_depth():
    c = jnp.array([0.8, 0.7, 0.6])
    np.testing.assert_allclose(shade.water_tint(c, 0.0), c)
    deep = shade.water_tint(c, 1e3)
    np.testing.assert_allclose(deep, shade.WATER_COLOR, atol=1e-12)
    mid = shade.water_tint(c, 1.0)
    assert mid[0] < c[0] and mid[2] < c[2] and (c[0] - mid[0]) > (c[2] - mid[2])  # red fades first


def test_sky_sun_disc_and_ground():
    sun = jnp.array([0.3, -1.0, 0.2])
    to_sun = -sun / jnp.linalg.norm(sun)
    assert float(shade.sky(to_sun[None], sun)[0].mean()) > 10
    assert float(shade.sky(jnp.array([[0.0, 1.0, 0.0]]), sun)[0].max()) < 1
    np.testing.assert_allclose(shade.sky(jnp.array([[0.0, -1.0, 0.0]]), sun)[0], [0.30, 0.28, 0.25])


def test_sample_bilinear_is_exact_on_linear_images():
    h, w = 6, 9
    y, x = np.mgrid[0:h, 0:w] + 0.5
    image = jnp.asarray(np.stack([2 * x - y, x + 3 * y], -1))
    px = jnp.array([0.5, 1.3, 4.75, 8.5])
    py = jnp.array([0.5, 2.2, 3.9, 5.5])
    np.testing.assert_allclose(shade.sample_bilinear(image, px, py), np.stack([2 * px - py, px + 3 * py], -1), rtol=1e-12)
    # Clamped outside.
    np.testing.assert_allclose(shade.sample_bilinear(image, jnp.array([-5.0]), jnp.array([0.5])), image[0, :1])


def test_shading_gradients_against_finite_differences():
    rng = np.random.default_rng(0)
    n = shade.normalize(jnp.asarray(rng.normal(size=(4, 3)) * 0.2 + [0, 1, 0]))
    albedo = jnp.asarray(rng.uniform(0.2, 0.8, size=(4, 3)))
    l = jnp.array([0.3, 0.9, 0.2])
    v = shade.normalize(jnp.array([0.1, 0.8, -0.4]))

    def f(n, albedo, l):
        return shade.phong(albedo, shade.normalize(n), shade.normalize(l), v, specular=0.3, shininess=8.0)

    check_grads64(jax.jit(f), (n, albedo, l), modes=("fwd", "rev"))

    def g(n):
        d = jnp.broadcast_to(-v, n.shape)
        t, tr = shade.refract(d, shade.normalize(n), IOR)
        return shade.water_tint(tr * t, 0.5)

    check_grads64(jax.jit(g), (n,), modes=("fwd", "rev"))


def test_output_encoding():
    rgb = np.array([[[0.0, 0.18, 100.0]]])
    d = output.display_image(rgb)
    assert d.dtype == np.float32 and 0 <= d.min() and d.max() <= 1
    assert d[0, 0, 0] == 0 and d[0, 0, 2] > 0.99
    np.testing.assert_allclose(output.srgb_encode(0.5), 0.7353569, rtol=1e-6)
    assert output.image_for("a.exr", rgb).max() == 100.0
    assert output.image_for("a.png", rgb).max() == 1.0
    np.testing.assert_allclose(output.tone_map(np.array([0.01, 4.0])), [0.01 * 1.000625 / 1.01, 1.0])
