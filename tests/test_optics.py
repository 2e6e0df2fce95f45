"""The shared optical primitives (refraction, Fresnel weight, floor hit) and the physical
limits that the caustic maps refuse: indices below 1, troughs below the floor, overflowing
heights, suns low enough for the waves to shadow themselves."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcaustics as jc
from jaxcaustics import optics, reference, surface
from jaxcaustics.scene.intersect import horizontal_plane


def bump(n, amplitude=0.05, width=0.25):
    x, z = jc.mesh(n, jnp.float64)
    return amplitude * jnp.exp(-(x**2 + z**2) / (2 * width**2))


# --- primitives ------------------------------------------------------------------------------


def test_refract_components_is_refract_and_obeys_snell():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(50, 3))
    d[:, 1] = -np.abs(d[:, 1]) - 0.2
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    n = rng.normal(size=(50, 3)) * 0.3
    n[:, 1] = 1.0
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    t, cos_i, cos_t = optics.refract(jnp.asarray(d), jnp.asarray(n), 1.333)
    tc, ci, ct = optics.refract_components(tuple(d.T), tuple(n.T), 1.333)
    np.testing.assert_array_equal(np.stack(tc, -1), t)
    np.testing.assert_allclose(np.linalg.norm(t, axis=1), 1.0, atol=1e-12)
    # Snell: sin_i = ior · sin_t, and t lies in the plane of d and n.
    np.testing.assert_allclose(np.sqrt(1 - cos_i**2), 1.333 * np.sqrt(1 - cos_t**2), atol=1e-12)
    np.testing.assert_allclose(np.einsum("ij,ij->i", np.cross(d, n), t), 0.0, atol=1e-12)


def test_transmit_flat_water_weighs_exactly_one_and_backfacing_zero():
    l = jnp.array([0.3, -1.0, 0.2])
    lu = l / jnp.linalg.norm(l)
    d = tuple(lu[k] * jnp.ones(4) for k in range(3))
    t, w = optics.transmit(d, surface.normal_components(jnp.zeros(4), jnp.zeros(4)), 1.333,
                           light_dir=l)
    np.testing.assert_array_equal(w, 1.0)
    # A facet steeper than the sun's elevation, facing away: in its own shadow.
    gx = jnp.full(4, -4.0)  # rises towards +x, the sun shines from -x towards +x
    _, w = optics.transmit(d, surface.normal_components(gx, jnp.zeros(4)), 1.333, light_dir=l)
    np.testing.assert_array_equal(w, 0.0)
    _, raw = optics.transmit(d, surface.normal_components(jnp.zeros(4), jnp.zeros(4)), 1.333)
    np.testing.assert_allclose(raw, optics.flat_transmittance(l, 1.333), rtol=1e-14)


def test_horizontal_plane_hits_ahead_only():
    o = (jnp.zeros(3), jnp.array([0.0, 0.0, -2.0]), jnp.zeros(3))
    d = (jnp.zeros(3), jnp.array([-1.0, 1.0, -1.0]), jnp.zeros(3))
    s, hit = horizontal_plane(o, d, -1.0)
    np.testing.assert_array_equal(hit, [True, False, False])
    np.testing.assert_allclose(s[0], 1.0)


def test_floor_caustics_and_reference_share_the_primitives():
    # The fast path's corner rays and the tracer's photons, through the same flat-slope
    # point, land at the same floor point (both are refract_components + horizontal_plane).
    h = jnp.zeros((8, 8))
    l = jnp.array([0.2, -1.0, -0.1])
    xf, zf, _ = reference.floor_point(h, jnp.array(0.1), jnp.array(-0.2), light_dir=l)
    t, _, _ = optics.refract(l / jnp.linalg.norm(l), jnp.array([0.0, 1.0, 0.0]), 1.333)
    np.testing.assert_allclose([xf, zf], [0.1 + t[0] / -t[1], -0.2 + t[2] / -t[1]], rtol=1e-12)


# --- physical limits -------------------------------------------------------------------------


@pytest.mark.parametrize("fn", [jc.floor_caustics, reference.floor_caustics])
def test_ior_below_one_refused(fn):
    with pytest.raises(ValueError, match="ior must be finite and >= 1"):
        fn(bump(16), ior=0.9, resolution=16)
    with pytest.raises(ValueError, match="ior"):
        fn(bump(16), ior=jnp.array([1.33, 0.5, 1.34]), resolution=16)


@pytest.mark.parametrize("fn", [jc.floor_caustics, reference.floor_caustics])
def test_trough_below_the_floor_refused(fn):
    h = -bump(16, amplitude=0.6)
    with pytest.raises(ValueError, match="depth must exceed the deepest trough"):
        fn(h, depth=0.5, resolution=16)
    fn(h, depth=0.7, resolution=16)  # deep enough: fine


def test_overflowing_heights_refused():
    h = np.zeros((16, 16), np.float32)
    h[3, 4] = 1e38
    with pytest.raises(ValueError, match="overflows"):
        jc.floor_caustics(h)
    with pytest.raises(ValueError, match="overflows"):
        reference.floor_caustics(h)


def test_low_sun_over_waves_refused_flat_water_accepted():
    h = bump(32)
    steepest = float(np.max(np.abs(np.gradient(np.asarray(h), 2 / 32))))
    low = (1.0, -0.5 * steepest, 0.0)  # elevation slope below the steepest slope
    with pytest.raises(ValueError, match="shadows"):
        jc.floor_caustics(h, light_dir=low)
    flat = jc.floor_caustics(jnp.zeros((32, 32)), light_dir=(1.0, -0.01, 0.0))
    assert np.isfinite(flat).all() and 0.99 < float(flat.max()) <= 1.0 + 1e-12
    # A sun just higher than the steepest slope is accepted, and the map conserves flux.
    ok = (1.0, -1.5 * steepest, 0.0)
    entering, landed = jc.floor_flux(h, light_dir=ok)
    assert landed <= entering * (1 + 1e-9)


def test_self_shadowing_test_is_exact_on_the_mesh():
    # A sun exactly as steep as the steepest corner slope is refused; a hair higher passes.
    h = bump(16)
    _, gx, _ = surface.corner_slopes(h)
    m = float(np.max(-np.asarray(gx)))  # slope towards a sun shining along -x... from +x
    with pytest.raises(ValueError, match="shadows"):
        surface.check_lit_surface(h, 1.0, np.array([-1.0, -m, 0.0]))
    surface.check_lit_surface(h, 1.0, np.array([-1.0, -m * (1 + 1e-9), 0.0]))
    # A sun a subnormal hair off vertical is high above every wave: accepted, with no overflow
    # of its elevation slope (a RuntimeWarning made an error here).
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        surface.check_lit_surface(h, 1.0, np.array([5e-324, -1.0, 0.0]))


# --- transformations and types ---------------------------------------------------------------


def test_tuple_of_traced_light_components_under_grad():
    h = bump(16)

    def f(tx):
        return jnp.sum(jc.floor_caustics(h, light_dir=(tx, -1.0, 0.0)) ** 2)

    g = jax.grad(f)(0.1)
    assert np.isfinite(g) and g != 0
    g2 = jax.grad(lambda tx: reference.floor_point(h, 0.1, 0.0, light_dir=(tx, -1.0, 0.0))[0])(0.1)
    assert np.isfinite(g2) and g2 > 0


@pytest.mark.parametrize(
    "kwargs, exc, name",
    [
        ({"depth": "1.0"}, TypeError, "depth"),
        ({"depth": None}, TypeError, "depth"),
        ({"depth": [1.0, 2.0]}, ValueError, "depth"),
        ({"ior": "water"}, TypeError, "ior"),
        ({"light_dir": "down"}, TypeError, "light_dir"),
        ({"light_dir": (0.0, 1.0, 0.0)}, ValueError, "light_dir"),
        ({"fresnel": "no"}, TypeError, "fresnel"),
    ],
)
@pytest.mark.parametrize("fn", [jc.floor_caustics, reference.floor_caustics])
def test_bad_optics_arguments_name_themselves(fn, kwargs, exc, name):
    with pytest.raises(exc, match=name):
        fn(bump(8), **kwargs)


@pytest.mark.parametrize(
    "kwargs, exc, name",
    [
        ({"depth": 0.0}, ValueError, "depth"),
        ({"ior": 0.5}, ValueError, "ior"),
        ({"ior": jnp.array([1.3, 1.33, 1.34])}, ValueError, "ior"),
        ({"light_dir": (0.0, 0.0, 0.0)}, ValueError, "light_dir"),
        ({"fresnel": 1}, TypeError, "fresnel"),
    ],
)
def test_floor_point_checks_its_arguments(kwargs, exc, name):
    with pytest.raises(exc, match=name):
        reference.floor_point(bump(8), 0.0, 0.0, **kwargs)
    with pytest.raises(TypeError, match="x0"):
        reference.floor_point(bump(8), "a", 0.0)
