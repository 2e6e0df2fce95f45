"""Surface normals: accuracy against analytic surfaces, orientation, gradients, bad input."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import check_grads64

import jaxcaustics as jc

METHODS = ("central", "forward")
A, KX, KZ, PX, PZ = 0.1, 1.3 * math.pi, 0.7 * math.pi, 0.3, -0.2


def surface(n):
    """h = A sin(kx·x + px) cos(kz·z + pz) at the cell centres, and its exact unit normals."""
    x, z = (np.asarray(a) for a in jc.mesh(n, jnp.float64))
    h = A * np.sin(KX * x + PX) * np.cos(KZ * z + PZ)
    gx = A * KX * np.cos(KX * x + PX) * np.cos(KZ * z + PZ)
    gz = -A * KZ * np.sin(KX * x + PX) * np.sin(KZ * z + PZ)
    nrm = np.stack([-gx, np.ones_like(gx), -gz], axis=-1)
    return h, nrm / np.linalg.norm(nrm, axis=-1, keepdims=True)


def interior_error(n, method):
    """Max normal error over samples at least 2 away from the clamped edges."""
    h, exact = surface(n)
    got = np.asarray(jc.normals(jnp.asarray(h), method))
    return np.abs(got - exact)[2:-2, 2:-2].max()


def test_central_is_second_order_forward_first_order():
    ns = (32, 64, 128)
    err = {m: [interior_error(n, m) for n in ns] for m in METHODS}
    for i in range(len(ns)):
        assert err["central"][i] < err["forward"][i]
    orders = {m: np.log2(np.array(e[:-1]) / np.array(e[1:])) for m, e in err.items()}
    assert np.all((orders["central"] > 1.8) & (orders["central"] < 2.2)), orders
    assert np.all((orders["forward"] > 0.8) & (orders["forward"] < 1.2)), orders
    # and the gap widens with N (≈ N× more accurate): at 128 central is > 10× better
    assert err["forward"][-1] / err["central"][-1] > 10


def test_default_method_is_the_more_accurate():
    h, _ = surface(64)
    np.testing.assert_array_equal(
        np.asarray(jc.normals(jnp.asarray(h))), np.asarray(jc.normals(jnp.asarray(h), "central"))
    )


@pytest.mark.parametrize("method", METHODS)
def test_unit_length_and_y_up(method):
    rng = np.random.default_rng(0)
    h = jnp.asarray(rng.standard_normal((32, 32)))  # rough: large slopes
    nrm = np.asarray(jc.normals(h, method))
    assert nrm.shape == (32, 32, 3)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=-1), 1.0, rtol=0, atol=1e-14)
    assert np.all(nrm[..., 1] > 0)
    flat = np.asarray(jc.normals(jnp.zeros((16, 16)), method))
    np.testing.assert_array_equal(flat, np.broadcast_to([0.0, 1.0, 0.0], (16, 16, 3)))


@pytest.mark.parametrize("method", METHODS)
def test_orientation_of_a_tilted_plane(method):
    """h = a·x + b·z (columns run along x, rows along z): normal ∝ (−a, 1, −b) away from edges."""
    n, a, b = 16, 0.3, -0.7
    x, z = jc.mesh(n, jnp.float64)
    nrm = np.asarray(jc.normals(a * x + b * z, method))
    expect = np.array([-a, 1.0, -b]) / math.sqrt(1 + a * a + b * b)
    np.testing.assert_allclose(nrm[1:-1, 1:-1], np.broadcast_to(expect, (n - 2, n - 2, 3)), atol=1e-13)


def test_spacing_argument_scales_slopes():
    x, z = jc.mesh(16, jnp.float64)
    h = 0.3 * x
    # the same samples read as 2× further apart: half the slope
    nrm = np.asarray(jc.normals(h, spacing=2 * jc.spacing(16)))
    np.testing.assert_allclose(nrm[5, 5], np.array([-0.15, 1.0, 0.0]) / math.sqrt(1 + 0.15**2), atol=1e-13)


@pytest.mark.parametrize("method", METHODS)
def test_grad_normals(method):
    rng = np.random.default_rng(1)
    h = jnp.asarray(0.05 * rng.standard_normal((16, 16)))
    check_grads64(jax.jit(lambda h: jc.normals(h, method)), (h,), order=2)


@pytest.mark.parametrize(
    "height,match",
    [
        (np.zeros((8, 9)), r"height must be square"),
        (np.zeros((8,)), r"height must be a 2-D"),
        (np.zeros((8, 8, 3)), r"height must be a 2-D"),
        (np.where(np.eye(8) > 0, np.nan, 0.0), r"height must be finite"),
    ],
)
def test_bad_height(height, match):
    with pytest.raises(ValueError, match=match):
        jc.normals(jnp.asarray(height))


def test_unknown_method():
    with pytest.raises(ValueError, match="method must be one of"):
        jc.normals(jnp.zeros((8, 8)), "backward")
