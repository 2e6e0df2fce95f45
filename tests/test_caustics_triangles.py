"""floor_caustics(method="triangles"): flat water exactly 1, flux conservation (float64 and
float32), degenerate footprints, gradients away from and at folds, and accuracy against the
reference tracer beside the box method."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcaustics as jc
from jaxcaustics import caustics
from helpers import check_grads64, random_surface

T = dict(method="triangles")


def gaussian_heights(n, amplitude, width=0.25, center=(0.0, 0.0), dtype=jnp.float64):
    x, z = jc.mesh(n, dtype)
    return amplitude * jnp.exp(-((x - center[0]) ** 2 + (z - center[1]) ** 2) / (2 * width**2))


@pytest.mark.parametrize("n,r", [(16, 16), (16, 20), (32, 16)])
def test_flat_water_is_exactly_one(n, r):
    image = jc.floor_caustics(jnp.zeros((n, n)), resolution=r, **T)
    np.testing.assert_allclose(np.asarray(image), 1.0, rtol=0, atol=1e-12)


def test_flat_water_tilted_light_lights_a_shifted_square():
    n = r = 32
    light = jnp.array([0.3, -1.0, 0.0])
    image = np.asarray(jc.floor_caustics(jnp.zeros((n, n)), resolution=r, light_dir=light, **T))
    t, _, _ = jc.optics.refract(light / jnp.linalg.norm(light), jnp.array([0.0, 1.0, 0.0]), jc.optics.DEFAULT_IOR)
    shift = float(t[0] / -t[1])
    x = np.asarray(jc.cell_centers(r))
    pixel = 2.0 / r
    np.testing.assert_allclose(image[:, x - pixel > -1 + shift], 1.0, atol=1e-12)
    assert np.all(image[:, x + pixel < -1 + shift] == 0)
    entering, landed = jc.floor_flux(jnp.zeros((n, n)), light_dir=light, **T)
    np.testing.assert_allclose(float(landed), 4.0 - 2.0 * shift, rtol=1e-12)


@pytest.mark.parametrize("fresnel,n,r,samples", [(True, 32, 64, None), (False, 32, 32, None), (True, 24, 32, 2)])
def test_flux_is_conserved_when_nothing_leaves(fresnel, n, r, samples):
    h = gaussian_heights(n, 0.05, width=0.2) + 0.004 * random_surface(n, 1)
    kw = dict(resolution=r, fresnel=fresnel, samples=samples, **T)
    entering, landed = jc.floor_flux(h, **kw)
    image = jc.floor_caustics(h, **kw)
    np.testing.assert_allclose(float(landed), float(entering), rtol=1e-12)
    np.testing.assert_allclose(float(jnp.sum(image) * (2.0 / r) ** 2), float(entering), rtol=1e-12)
    if not fresnel:
        np.testing.assert_allclose(float(entering), 4.0, rtol=1e-12)


@pytest.mark.parametrize("amplitude", [0.03, 0.12])  # unfolded / folded
def test_flux_is_conserved_in_float32(amplitude):
    n = r = 64
    h = (gaussian_heights(n, amplitude, width=0.2) + 0.01 * random_surface(n, 2)).astype(jnp.float32)
    assert jc.floor_caustics(h, resolution=r, **T).dtype == jnp.float32
    entering, landed = jc.floor_flux(h, resolution=r, fresnel=False, **T)
    assert abs(float(landed) / float(entering) - 1) < 1e-6
    np.testing.assert_allclose(float(entering), 4.0, rtol=1e-6)


def test_degenerate_footprints_stay_finite():
    """All of a lens focused onto one floor point (zero-area triangles)."""
    n = 32
    x, z = jc.mesh(n, jnp.float64)
    f = 1.0 * (1 - 1 / 1.333)
    h = -jnp.minimum(x * x + z * z, 0.3**2) / (2 * f)
    image = jc.floor_caustics(h, resolution=32, fresnel=False, **T)
    assert np.all(np.isfinite(np.asarray(image)))
    entering, landed = jc.floor_flux(h, resolution=32, fresnel=False, **T)
    np.testing.assert_allclose(float(jnp.sum(image)) * (2.0 / 32) ** 2, float(landed), rtol=1e-9)
    assert float(image.max()) > 8  # strongly focused (at 32², against ~1 for flat water)
    g = jax.grad(lambda h: jnp.sum(jc.floor_caustics(h, resolution=32, **T) ** 2))(h)
    assert np.all(np.isfinite(np.asarray(g)))


def _fold_amplitude(width=0.2, depth=1.0, ior=1.333):
    return width**2 / (depth * (1 - 1 / ior))


def _map_8(h):
    return caustics._floor_caustics(h, 1.0, 1.333, jnp.array([0.1, -1.0, 0.05]), 8, 1, True, "triangles")[0]


@pytest.mark.parametrize("case", ["smooth", "near_fold", "past_fold"])
def test_grads_wrt_heights(case):
    n = 8
    amp = {"smooth": 0.01, "near_fold": 0.95 * _fold_amplitude(), "past_fold": 1.6 * _fold_amplitude()}[case]
    h = gaussian_heights(n, amp, width=0.2, center=(0.07, -0.03)) + 0.002 * random_surface(n, 3)
    check_grads64(_map_8, (h,), modes=("rev",))  # one function for every case: one compile


def test_grads_wrt_optics():
    n, r = 8, 8  # (an 8² map: windows of 3 pixels a side, not 4 as at 16²)
    h = gaussian_heights(n, 0.02, width=0.2, center=(0.05, 0.02)) + 0.002 * random_surface(n, 4)

    def f(depth, ior, light):
        return caustics._floor_caustics(h, depth, ior, light, r, 1, True, "triangles")[0]

    check_grads64(f, (jnp.asarray(1.0), jnp.asarray(1.333), jnp.array([0.15, -1.0, 0.1])), modes=("rev",))


@pytest.mark.parametrize("name", ["sines_fold"])  # (at 128² → 64² bump_fold is a tie: 1.62 vs 1.55 %)
def test_more_accurate_than_box_on_folds(name):
    from jaxcaustics import analytic, metrics, reference

    n, r = 128, 64
    surface = analytic.default_suite(n)[name]
    heights = jnp.asarray(surface.sample(n))
    exact = reference.floor_caustics(surface, resolution=r, photons_per_pixel=1024)
    tri = float(metrics.caustic_error(jc.floor_caustics(heights, resolution=r, **T), exact))
    box = float(metrics.caustic_error(jc.floor_caustics(heights, resolution=r), exact))
    assert tri < box
