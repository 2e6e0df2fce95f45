"""floor_caustics(refine=f): the heights resampled by their cubic B-spline interpolant before
refraction. The resampling against `analytic.Interpolated`, flat water exactly 1, flux
conservation, gradients (float64), and accuracy against the reference tracer."""

import functools

import jax.numpy as jnp
import numpy as np
import pytest

import jaxcaustics as jc
from jaxcaustics import analytic, caustics, metrics, reference
from jaxcaustics._refine import refine
from helpers import check_grads64, random_surface


@pytest.mark.parametrize("n,f", [(16, 2), (7, 3), (3, 2)])
def test_refine_is_the_bspline_interpolant(n, f):
    h = random_surface(n, 5, amplitude=0.02) + 0.01 * jnp.asarray(np.random.default_rng(n).normal(size=(n, n)))
    x, z = jc.mesh(n * f, jnp.float64)
    want = analytic.Interpolated(h).height(x, z)
    got = refine(h, f)
    assert got.shape == (n * f, n * f)
    # The prefilter is truncated at 12 taps a side (0.268^12 ≈ 1.4e-7; measured 1.5e-7 of
    # the samples' range at 16²); a wrong phase or mirror would be off by ~1e-2.
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=3e-7 * float(jnp.ptp(h)))


@pytest.mark.parametrize("method", ["box", "triangles"])
def test_flat_water_is_exactly_one(method):
    image = jc.floor_caustics(jnp.zeros((12, 12)), resolution=20, method=method, refine=2)
    np.testing.assert_allclose(np.asarray(image), 1.0, rtol=0, atol=1e-12)


@pytest.mark.parametrize("method", ["box", "triangles"])
def test_flux_is_conserved(method):
    x, z = jc.mesh(24, jnp.float64)
    h = 0.05 * jnp.exp(-(x * x + z * z) / (2 * 0.2**2)) + 0.004 * random_surface(24, 1)
    kw = dict(resolution=32, method=method, refine=2, fresnel=False)
    entering, landed = jc.floor_flux(h, **kw)
    image = jc.floor_caustics(h, **kw)
    np.testing.assert_allclose(float(entering), 4.0, rtol=1e-12)
    np.testing.assert_allclose(float(jnp.sum(image)) * (2.0 / 32) ** 2, float(landed), rtol=1e-12)
    np.testing.assert_allclose(float(landed), float(entering), rtol=1e-12)


def _refined_map(h, method):
    return caustics._floor_caustics(h, 1.0, 1.333, jnp.array([0.1, -1.0, 0.05]), 8, 1, True, method, 2)[0]


_MAPS = {m: functools.partial(_refined_map, method=m) for m in ("box", "triangles")}


@pytest.mark.parametrize("method,amplitude", [("box", 0.01), ("triangles", 0.01), ("triangles", 0.12)])
def test_grads_wrt_heights(method, amplitude):
    """Away from folds, and past one (amplitude 0.12 at width 0.2 folds at depth 1). The
    refinement is two matrix products, so `"box"` keeps both modes (the drop fits' LM
    linearises in forward mode); `"triangles"` is reverse mode only."""
    x, z = jc.mesh(6, jnp.float64)
    h = amplitude * jnp.exp(-((x - 0.07) ** 2 + (z + 0.03) ** 2) / (2 * 0.2**2)) + 0.002 * random_surface(6, 3)

    modes = ("fwd", "rev") if method == "box" else ("rev",)
    check_grads64(_MAPS[method], (h,), modes=modes)  # one function per method: one compile


def test_refine_lowers_the_error_on_a_folded_bump():
    n, r = 32, 32
    surface = analytic.GaussianBump((0.1, -0.05), 0.2, 0.2)  # past the fold at depth 1
    exact = reference.floor_caustics(surface, resolution=r, photons_per_pixel=4096)
    heights = jnp.asarray(surface.sample(n))
    errors = {f: float(metrics.caustic_error(jc.floor_caustics(heights, resolution=r, method="triangles", refine=f), exact))
              for f in (1, 2)}
    assert errors[2] < 0.7 * errors[1], errors


def test_bad_refine_is_refused():
    with pytest.raises(ValueError, match="refine"):
        jc.floor_caustics(jnp.zeros((8, 8)), refine=0)
