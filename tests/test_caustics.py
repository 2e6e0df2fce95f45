"""floor_caustics: exactness on flat water, flux conservation, paraxial intensity, gradients,
stress, dtype agreement, batching and bad input."""

import functools

import equinox as eqx
import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import jaxcaustics as jc
from jaxcaustics import caustics
from jax.test_util import check_grads
from helpers import GRAD_TOL, check_grads64, random_surface


def gaussian_heights(n, amplitude, width=0.25, center=(0.0, 0.0), dtype=jnp.float64):
    x, z = jc.mesh(n, dtype)
    return amplitude * jnp.exp(-((x - center[0]) ** 2 + (z - center[1]) ** 2) / (2 * width**2))


def caustic_error(a, b):
    return float(jc.metrics.caustic_error(a, b))


# --- flat water ------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["box", "points"])
@pytest.mark.parametrize("n,r", [(16, 16), (16, 32), (16, 64), (32, 16), (24, 48), (16, 8)])
def test_flat_water_is_exactly_one(n, r, method):
    image = jc.floor_caustics(jnp.zeros((n, n)), resolution=r, method=method)
    assert image.shape == (r, r)
    np.testing.assert_allclose(np.asarray(image), 1.0, rtol=0, atol=1e-12)


@pytest.mark.parametrize("depth", [0.5, 1.0, 3.0])
def test_flat_water_tilted_light_lights_a_shifted_square(depth):
    n = r = 32
    light = jnp.array([0.3, -1.0, 0.0])
    image = np.asarray(jc.floor_caustics(jnp.zeros((n, n)), resolution=r, light_dir=light, depth=depth))
    l = light / jnp.linalg.norm(light)
    t, _, _ = jc.optics.refract(l, jnp.array([0.0, 1.0, 0.0]), jc.optics.DEFAULT_IOR)
    shift = float(depth * t[0] / -t[1])  # world units along +x
    x = np.asarray(jc.cell_centers(r))
    pixel = 2.0 / r
    lit = x - pixel > -1 + shift  # pixels entirely on the lit side (with a pixel's margin)
    dark = x + pixel < -1 + shift
    np.testing.assert_allclose(image[:, lit], 1.0, atol=1e-12)
    assert np.all(image[:, dark] == 0)
    entering, landed = jc.floor_flux(jnp.zeros((n, n)), light_dir=light, depth=depth)
    np.testing.assert_allclose(float(entering), 4.0, rtol=1e-12)
    np.testing.assert_allclose(float(landed), 4.0 - 2.0 * shift, rtol=1e-12)
    # The tent-splatted points lose flux in whole points: at most one column (2 × 2/N) off.
    points = jc.floor_flux(jnp.zeros((n, n)), light_dir=light, depth=depth, method="points")[1]
    assert abs(float(points) - (4.0 - 2.0 * shift)) <= 2.0 * (2.0 / n) + 1e-12


# --- flux --------------------------------------------------------------------------------------


@pytest.mark.parametrize("fresnel", [True, False])
@pytest.mark.parametrize("n,r,samples", [(32, 32, None), (32, 64, None), (32, 32, 3)])
def test_flux_is_conserved_when_nothing_leaves(fresnel, n, r, samples):
    h = gaussian_heights(n, 0.05, width=0.2) + 0.004 * random_surface(n, 1)
    kw = dict(resolution=r, fresnel=fresnel, samples=samples)
    entering, landed = jc.floor_flux(h, **kw)
    image = jc.floor_caustics(h, **kw)
    np.testing.assert_allclose(float(landed), float(entering), rtol=1e-12)
    np.testing.assert_allclose(float(jnp.sum(image) * (2.0 / r) ** 2), float(entering), rtol=1e-12)
    if not fresnel:
        np.testing.assert_allclose(float(entering), 4.0, rtol=1e-12)  # the pool square
    else:
        assert 3.9 < float(entering) <= 4.0 + 1e-9  # tilted facets transmit a little less


def test_flux_leaving_the_floor_is_accounted_for():
    n = 32
    h = gaussian_heights(n, 0.04, width=0.2)
    light = jnp.array([0.5, -1.0, 0.2])
    entering, landed = jc.floor_flux(h, light_dir=light, depth=2.0, fresnel=False)
    image = jc.floor_caustics(h, light_dir=light, depth=2.0, fresnel=False)
    assert float(landed) < 0.8 * float(entering)
    np.testing.assert_allclose(float(jnp.sum(image)) * (2.0 / n) ** 2, float(landed), rtol=1e-12)


# --- paraxial intensity ------------------------------------------------------------------------


def exact_floor_point(surface, depth, ior):
    """Floor hit of the vertical sun ray entering at (x, z) through `surface` (analytic)."""

    def hit(p):
        x, z = p
        gx, gz = jax.grad(surface, argnums=(0, 1))(x, z)
        n = jnp.array([-gx, 1.0, -gz]) / jnp.sqrt(1 + gx * gx + gz * gz)
        t, _, _ = jc.optics.refract(jnp.array([0.0, -1.0, 0.0]), n, ior)
        s = (-depth - surface(x, z)) / t[1]
        return jnp.array([x + s * t[0], z + s * t[2]])

    return hit


def test_small_bump_matches_paraxial_intensity():
    """Away from folds, intensity at the floor image of a point is 1/|det J| of the map."""
    amp, width, depth, ior = 0.03, 0.3, 1.0, 1.333

    def surface(x, z):
        return amp * jnp.exp(-(x * x + z * z) / (2 * width**2))

    hit = exact_floor_point(surface, depth, ior)
    n = r = 128
    image = np.asarray(jc.floor_caustics(gaussian_heights(n, amp, width), resolution=r, fresnel=False))
    # The bump is centred: the floor point under the centre maps to itself by symmetry, and
    # ring points along the x axis map along the x axis. Compare along the central row.
    xs = jnp.linspace(-0.6, 0.6, 25)
    pts = jnp.stack([xs, jnp.zeros_like(xs)], -1)
    floor = jax.vmap(hit)(pts)
    intensity = 1.0 / jnp.abs(jax.vmap(lambda p: jnp.linalg.det(jax.jacfwd(hit)(p)))(pts))
    assert float(intensity.max()) > 1.1  # a visible caustic, not flat water
    # Sample the map at the floor points (bilinear over the mean of the two central rows).
    centres = np.asarray(jc.cell_centers(r))
    row = 0.5 * (image[r // 2 - 1] + image[r // 2])
    predicted = np.asarray(intensity)
    measured = np.interp(np.asarray(floor[:, 0]), centres, row)
    np.testing.assert_allclose(measured, predicted, rtol=0, atol=0.01 * float(predicted.max() - predicted.min()) + 2e-3)


def test_error_falls_with_resolution():
    """Against a much finer run of the same analytic surface the error falls ~2nd order."""
    amp, width = 0.01, 0.25
    fine = jc.floor_caustics(gaussian_heights(512, amp, width), resolution=32, samples=4)
    errors = []
    for n in (32, 64, 128):
        image = jc.floor_caustics(gaussian_heights(n, amp, width), resolution=32)
        errors.append(caustic_error(image, fine))
    order = np.log2(errors[0] / errors[1]), np.log2(errors[1] / errors[2])
    assert errors[2] < errors[1] < errors[0]
    assert min(order) > 1.5, (errors, order)


# --- gradients ---------------------------------------------------------------------------------


def _fold_amplitude(n, width=0.2, depth=1.0, ior=1.333):
    """Amplitude of a Gaussian bump whose focus lies just at the floor (a caustic fold)."""
    # Paraxial focal length of a Gaussian's tip: f = width² / (amp · (1 - 1/ior)).
    return width**2 / (depth * (1 - 1 / ior))


def _map_8(h):
    return caustics._floor_caustics(h, 1.0, 1.333, jnp.array([0.1, -1.0, 0.05]), 8, 1, True)[0]


@functools.partial(jax.jit, static_argnums=4)
def _optics_map(h, depth, ior, light, r):
    return caustics._floor_caustics(h, depth, ior, light, r, 2, True)[0]


def check_grads_compiled(f, args, modes):
    """`check_grads` with the suite's settings on `f` itself, not `jax.jit(f)` as in
    `check_grads64`: for an `f` that passes captured arrays to a compiled program as arguments
    (jitting `f` would fold them into the program as constants)."""
    assert jnp.zeros(()).dtype == jnp.float64, "gradient checks run in float64 (conftest)"
    check_grads(f, args, order=1, modes=modes, **GRAD_TOL)


@pytest.mark.parametrize("case", ["smooth", "near_fold"])
def test_grads_wrt_heights(case):
    n = 8
    amp = 0.01 if case == "smooth" else 0.95 * _fold_amplitude(n)
    h = gaussian_heights(n, amp, width=0.2, center=(0.07, -0.03)) + 0.002 * random_surface(n, 3)
    check_grads64(_map_8, (h,), modes=("fwd", "rev"))  # one function for both cases: one compile


@pytest.mark.parametrize("case", ["smooth", "near_fold"])
def test_grads_wrt_optics(case):
    n, r = 8, 16
    amp = 0.02 if case == "smooth" else 0.9 * _fold_amplitude(n)
    h = gaussian_heights(n, amp, width=0.2, center=(0.05, 0.02)) + 0.002 * random_surface(n, 4)

    # The heights enter as an argument of the compiled program, shared by both cases.
    f = lambda depth, ior, light: _optics_map(h, depth, ior, light, r)  # noqa: E731
    args = (jnp.asarray(1.0), jnp.asarray(1.333), jnp.array([0.15, -1.0, 0.1]))
    check_grads_compiled(f, args, modes=("fwd", "rev"))


@pytest.mark.parametrize("amp, light, depth, fresnel", [
    (0.0, (0.0, -1.0, 0.0), 1.0, True),  # flat water under a vertical sun: the clamps' ties
    (0.05, (0.3, -1.0, 0.2), 0.7, True),
    (0.05, (0.3, -1.0, 0.2), 0.7, False),
    (0.3, (0.1, -1.0, -0.2), 0.05, True),  # a shallow floor: some rays miss it
])
def test_closed_form_refraction_pullback_is_jaxs(amp, light, depth, fresnel):
    """`caustics._rays_cotangent` (the reverse mode of the per-corner refraction in the
    heights) equals JAX's own pullback of `_corner_rays` to float64 round-off."""
    from jaxcaustics import surface
    from jaxcaustics.optics import unit

    n = 24
    rng = np.random.default_rng(1)
    slopes = surface.corner_slopes(jnp.asarray(amp * rng.standard_normal((n, n))))
    optics = (jnp.float64(depth), jnp.float64(1.333), unit(jnp.asarray(light)))
    cts = tuple(jnp.asarray(rng.standard_normal((n + 1, n + 1))) for _ in range(6))
    rays = lambda *s: caustics._corner_rays(*s, *optics, 32, fresnel)  # noqa: E731
    if amp == 0.3:
        assert np.any(np.asarray(rays(*slopes)[3]) == 0)  # the case has missed hits
    ours = caustics._rays_cotangent(*slopes, *optics, 32, fresnel, cts)
    for a, b in zip(ours, jax.vjp(rays, *slopes)[1](cts)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(b))))


def test_differentiated_map_is_the_forward_map_bitwise():
    """The primal of `vjp` and `jvp` (the custom rules' own forward runs) is the plain map, bit
    for bit (float32, folds included)."""
    h = (gaussian_heights(16, 0.9 * _fold_amplitude(16), width=0.2, center=(0.05, -0.02))
         + 0.002 * random_surface(16, 7)).astype(jnp.float32)
    f = lambda h: jc.floor_caustics(h, resolution=32, light_dir=(0.1, -1.0, 0.05))  # noqa: E731
    plain = np.asarray(jax.jit(f)(h))
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda h: jax.vjp(f, h)[0])(h)), plain)
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda h: jax.jvp(f, (h,), (h,))[0])(h)), plain)


def test_forward_only_tangents_are_plain_code_with_the_same_numbers():
    """Inside `_kernels.forward_only` (the droplet fits' forward-mode Jacobians) the custom
    rules' tangents run as plain JAX code: the same Jacobian, and no `linear_call` primitive
    left in the program."""
    from jaxcaustics._kernels import forward_only

    h = gaussian_heights(8, 0.02, center=(0.05, -0.02)) + 0.002 * random_surface(8, 3)
    f = lambda h: jc.floor_caustics(h, resolution=16, light_dir=(0.1, -1.0, 0.05))  # noqa: E731

    def plain(transform):
        def g(h):
            with forward_only():
                return transform(h)

        return g

    jvp = lambda h: jax.jvp(f, (h,), (jnp.cos(7 * h),))[1]  # noqa: E731
    assert "jaxcaustics_linear" in str(jax.make_jaxpr(jvp)(h))
    assert "jaxcaustics_linear" not in str(jax.make_jaxpr(plain(jvp))(h))
    for transform in (jvp, jax.jacfwd(f)):
        np.testing.assert_array_equal(np.asarray(jax.jit(plain(transform))(h)), np.asarray(jax.jit(transform)(h)))


def test_reverse_mode_of_vmap_over_heights():
    """A batch of heights: each member's gradient (the hand-written transposes mapped), through
    the chromatic `vmap` inside too."""
    hs = jnp.stack([gaussian_heights(8, 0.02, center=(0.1 * k, -0.05)) + 0.002 * random_surface(8, k)
                    for k in range(2)])
    ior = jnp.array([1.33, 1.335, 1.34])
    grad = jax.grad(lambda h: jnp.sum(jnp.sin(3 * jc.floor_caustics(h, ior=ior, resolution=8))))
    batched = jax.jit(jax.vmap(grad))(hs)
    single = jax.jit(grad)
    for k in range(2):
        np.testing.assert_allclose(np.asarray(batched[k]), np.asarray(single(hs[k])), rtol=1e-12, atol=1e-12)


def test_grads_chromatic_and_public_entry_point():
    h = gaussian_heights(8, 0.02, center=(0.03, 0.01)) + 0.002 * random_surface(8, 5)
    f = lambda h, ior: jc.floor_caustics(h, ior=ior, resolution=8, light_dir=(0.1, -1.0, 0.0))  # noqa: E731
    check_grads64(f, (h, jnp.array([1.33, 1.335, 1.34])), modes=("rev",))


# --- stress ------------------------------------------------------------------------------------


@settings(deadline=None, max_examples=25)
@given(
    seed=st.integers(0, 2**31 - 1),
    slope=st.floats(0.0, 1.0),
    light=hnp.arrays(np.float64, 3, elements=st.floats(-1.0, 1.0)),
    depth=st.floats(0.05, 5.0),
    samples=st.sampled_from([1, 2]),
)
def test_stress_random_surfaces_stay_finite_and_conserve_flux(seed, slope, light, depth, samples):
    light = np.array([light[0], -0.05 - abs(light[1]), light[2]])
    n = 16
    rng = np.random.default_rng(seed)
    # Random field with the requested maximal slope (amplitudes past several folds).
    raw = rng.normal(size=(n, n))
    gx, gz = jc.height_gradient(jnp.asarray(raw))
    h = raw * slope / max(float(jnp.max(jnp.hypot(gx, gz))), 1e-12)
    # Inside the physical domain (outside it `floor_caustics` refuses, see test_optics.py):
    # the floor below the deepest trough, the sun above the steepest slope that faces it.
    depth = depth + max(0.0, -float(np.min(h)))
    _, cgx, cgz = jc.surface.corner_slopes(jnp.asarray(h))
    towards_sun = max(0.0, float(jnp.max(-(light[0] * cgx + light[2] * cgz))))
    light[1] = min(light[1], -1.01 * towards_sun - 1e-3)
    image = jc.floor_caustics(h, depth=depth, light_dir=light, samples=samples)
    entering, landed = jc.floor_flux(h, depth=depth, light_dir=light, samples=samples)
    assert np.all(np.isfinite(np.asarray(image))) and float(jnp.min(image)) >= 0
    assert np.isfinite(float(entering)) and float(landed) <= float(entering) * (1 + 1e-9) + 1e-12
    np.testing.assert_allclose(float(jnp.sum(image)) * (2.0 / n) ** 2, float(landed), rtol=1e-9, atol=1e-12)
    # Vertical light: every beam ray enters, so what enters is the transmitted pool square.
    if abs(light[0]) < 1e-9 and abs(light[2]) < 1e-9:
        assert 0 < float(entering) <= 4.0 + 1e-9


def test_degenerate_footprints_stay_finite():
    """All of the pool focused onto one floor point (a zero-area footprint) is finite."""
    n = 64
    # A paraboloid lens focusing vertical light exactly on the floor (paraxially).
    x, z = jc.mesh(n, jnp.float64)
    f = 1.0 * (1 - 1 / 1.333)  # paraxial: slope deflects by (1 - 1/ior)·∇h
    h = -jnp.minimum(x * x + z * z, 0.3**2) / (2 * f)  # a lens of radius 0.3 in flat water
    for fresnel in (True, False):
        image = jc.floor_caustics(h, resolution=64, fresnel=fresnel)
        assert np.all(np.isfinite(np.asarray(image)))
        entering, landed = jc.floor_flux(h, resolution=64, fresnel=fresnel)
        # Steep outer slopes throw light past the floor; what lands is what the map holds.
        assert 0 < float(landed) <= float(entering) * (1 + 1e-12)
        np.testing.assert_allclose(float(jnp.sum(image)) * (2.0 / 64) ** 2, float(landed), rtol=1e-9)
        assert float(image.max()) > 20  # strongly focused
    g = jax.grad(lambda h: jnp.sum(jc.floor_caustics(h, resolution=64) ** 2))(h)
    assert np.all(np.isfinite(np.asarray(g)))


def test_float32_and_float64_agree():
    h64 = gaussian_heights(64, 0.05, width=0.2) + 0.01 * random_surface(64, 7)
    kw = dict(resolution=128, light_dir=(0.2, -1.0, -0.1))
    a64 = jc.floor_caustics(h64, **kw)
    a32 = jc.floor_caustics(h64.astype(jnp.float32), **kw)
    assert a32.dtype == jnp.float32 and a64.dtype == jnp.float64
    assert float(a64.max()) > 1.5
    assert caustic_error(a32.astype(jnp.float64), a64) < 1e-3


# --- API ---------------------------------------------------------------------------------------


def test_chromatic_ior_gives_rgb_channels():
    h = gaussian_heights(32, 0.03)
    rgb = jc.floor_caustics(h, ior=jnp.array([1.331, 1.333, 1.340]))
    assert rgb.shape == (32, 32, 3)
    for c, ior in enumerate([1.331, 1.333, 1.340]):
        np.testing.assert_allclose(rgb[..., c], jc.floor_caustics(h, ior=ior), rtol=1e-12, atol=1e-12)
    assert not np.allclose(rgb[..., 0], rgb[..., 2])  # dispersion


def test_vmap_over_heights_matches_loop():
    hs = jnp.stack([gaussian_heights(16, a) for a in (0.0, 0.02, 0.04)])
    batched = jax.vmap(lambda h: jc.floor_caustics(h, resolution=32))(hs)
    for k in range(3):
        np.testing.assert_allclose(batched[k], jc.floor_caustics(hs[k], resolution=32), rtol=1e-12)


def test_traced_once_per_shape():
    f = eqx.debug.assert_max_traces(caustics._floor_caustics, max_traces=1)
    jitted = jax.jit(f, static_argnames=("resolution", "samples", "fresnel"))
    h = gaussian_heights(16, 0.02)
    for depth, ior, light in [(1.0, 1.333, (0, -1, 0)), (2.0, 1.5, (0.2, -1, 0.1))]:
        jitted(h * depth, jnp.asarray(depth), jnp.asarray(ior), jnp.asarray(light, jnp.float64),
               resolution=16, samples=1, fresnel=True)


@pytest.mark.parametrize("n,r", [(16, 20), (30, 64), (64, 100)])
def test_box_method_is_exact_on_flat_water_at_any_ratio(n, r):
    np.testing.assert_allclose(np.asarray(jc.floor_caustics(jnp.zeros((n, n)), resolution=r)), 1.0, atol=1e-12)


def test_default_samples_make_flat_water_exact():
    for n, r in [(256, 512), (256, 256), (128, 512), (64, 1024), (256, 128), (48, 64)]:
        s = caustics.default_samples(n, r)
        assert (n * s) % r == 0 and s >= -(-r // n)


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(light_dir=(0.0, 1.0, 0.0)), "light_dir"),
        (dict(light_dir=(1.0, 0.0, 0.0)), "light_dir"),
        (dict(light_dir=(0.0, -1.0)), "light_dir"),
        (dict(light_dir=(np.nan, -1.0, 0.0)), "light_dir"),
        (dict(depth=0.0), "depth"),
        (dict(depth=-1.0), "depth"),
        (dict(ior=0.0), "ior"),
        (dict(ior=-1.3), "ior"),
        (dict(ior=np.ones(2)), "ior"),
        (dict(resolution=1), "resolution"),
        (dict(samples=0), "samples"),
    ],
)
def test_bad_arguments_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        jc.floor_caustics(jnp.zeros((8, 8)), **kwargs)


@pytest.mark.parametrize("kwargs,match", [(dict(resolution=2.5), "resolution"), (dict(resolution=[32]), "resolution"),
                                          (dict(samples=1.5), "samples"), (dict(fresnel="no"), "fresnel")])
def test_wrong_types_are_refused(kwargs, match):
    with pytest.raises(TypeError, match=match):
        jc.floor_caustics(jnp.zeros((8, 8)), **kwargs)


@pytest.mark.parametrize(
    "height,match",
    [
        (np.zeros((8, 9)), "square"),
        (np.zeros(8), "height must have 2 dimension"),
        (np.zeros((2, 8, 8)), "height must have 2 dimension"),
        (np.zeros((1, 1)), "2×2"),
        (np.full((8, 8), np.nan), "finite"),
        (np.full((8, 8), np.inf), "finite"),
    ],
)
def test_bad_heights_are_refused(height, match):
    with pytest.raises(ValueError, match=match):
        jc.floor_caustics(height)


# --- against the exact photon tracer -------------------------------------------------------

# Caustic error (‖a − b‖ / ‖b − 1‖) of the default method at 128² water → 64² map against the
# reference tracer (1024 photons/pixel, same samples through its bicubic interpolant). Measured
# 0.035 / 0.016 / 0.026 / 0.075 / 0.057; the bounds leave room for the reference's own noise
# (seed-to-seed ≈ 0.01–0.03 on these maps) and nothing more.
REFERENCE_BOUNDS = {"bump": 0.06, "bump_fold": 0.03, "sines_fold": 0.04, "droplet": 0.1, "droplet_fold": 0.08}


@pytest.mark.parametrize("name", sorted(REFERENCE_BOUNDS))
def test_matches_reference_tracer(name):
    from jaxcaustics import analytic, metrics, reference

    n, r = 128, 64
    surface = analytic.default_suite(n)[name]
    heights = jnp.asarray(surface.sample(n) if hasattr(surface, "sample") else surface)
    exact = reference.floor_caustics(heights, resolution=r, photons_per_pixel=1024)
    fast = jc.floor_caustics(heights, resolution=r)
    assert float(metrics.caustic_error(fast, exact)) < REFERENCE_BOUNDS[name]
    assert float(metrics.relative_error(fast, exact)) < 0.03
    # The tent-splatted points are measurably worse on the same input.
    points = jc.floor_caustics(heights, resolution=r, method="points")
    assert float(metrics.caustic_error(points, exact)) > float(metrics.caustic_error(fast, exact))
