"""Gradients through step/simulate/add_drop (float64, finite differences) and the droplet profile."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

import jaxcaustics as jc
from helpers import (
    GRAD_TOL,
)
from jaxcaustics.water import Drops, WaterParams, WaterState


# --------------------------------------------------------------------------------------------
# Gradients (float64, finite differences)


@pytest.mark.parametrize("boundary,order", [("reflect", 2), ("periodic", 1)])
def test_grad_step(boundary, order):
    rng = np.random.default_rng(0)
    n = 16
    h, v = jnp.asarray(rng.standard_normal((n, n))), jnp.asarray(0.3 * rng.standard_normal((n, n)))

    @jax.jit
    def f(h, v, k, lam):
        out = jc.step(WaterState(h, v), WaterParams(k, lam, boundary))
        return out.height, out.velocity

    check_grads(f, (h, v, 0.45, 0.99), order=order, modes=("fwd", "rev"), **GRAD_TOL)


@pytest.mark.parametrize("boundary", ["reflect"])  # both boundaries: test_grad_step (compile cost)
def test_grad_simulate_with_drops(boundary):
    rng = np.random.default_rng(1)
    n = 16
    h = jnp.asarray(0.01 * rng.standard_normal((n, n)))
    v = jnp.asarray(0.001 * rng.standard_normal((n, n)))
    centers = jnp.asarray([[0.12, -0.31], [-0.4, 0.27], [0.5, 0.5]])
    radii = jnp.asarray([0.31, 0.27, 0.45])
    strengths = jnp.asarray([0.05, -0.03, 0.02])
    steps = jnp.asarray([0, 10, 30], jnp.int32)

    @jax.jit
    def f(h, v, k, lam, c, r, s):
        out = jc.simulate(WaterState(h, v), WaterParams(k, lam, boundary), 50, drops=Drops(c, r, s, steps))
        return out.height

    check_grads(f, (h, v, 0.4, 0.99, centers, radii, strengths), order=1, modes=("fwd", "rev"), **GRAD_TOL)


def test_grad_add_drop_all_inputs():
    rng = np.random.default_rng(2)
    n = 16
    h, v = jnp.asarray(rng.standard_normal((n, n))), jnp.asarray(rng.standard_normal((n, n)))

    @jax.jit  # one compiled program per transformation, not one per eager op
    def f(h, v, c, r, s):
        out = jc.add_drop(WaterState(h, v), c, r, s)
        return out.height, out.velocity

    check_grads(f, (h, v, jnp.asarray([0.137, -0.291]), 0.3137, 0.07), order=2, modes=("fwd", "rev"), **GRAD_TOL)


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_grad_add_drop_centre_on_sample(dtype):
    """dist = 0 at one sample: first and second derivatives finite and (float64) correct."""
    n = 16
    c0 = jc.cell_centers(n, dtype)
    center = jnp.asarray([c0[5], c0[9]], dtype)  # x of column 5, z of row 9
    base = jc.rest_state(n, dtype)
    x, z = jc.mesh(n, dtype)
    assert float(jnp.min((x - center[0]) ** 2 + (z - center[1]) ** 2)) == 0.0

    @jax.jit
    def f(c, r, s):
        return jc.add_drop(base, c, r, s).height

    r, s = jnp.asarray(0.3, dtype), jnp.asarray(0.1, dtype)
    jac = jax.jit(jax.jacrev(f, argnums=(0, 1, 2)))(center, r, s)
    hess = jax.jit(jax.hessian(lambda c: f(c, r, s)[9, 5]))(center)
    for j in (*jac, hess):
        assert np.all(np.isfinite(np.asarray(j)))
    # the peak is flat: zero slope there; curvature −s/2·(π/r)² in x and z
    np.testing.assert_allclose(np.asarray(jac[0][9, 5]), 0.0, atol=1e-6)
    expect = -0.5 * 0.1 * (math.pi / 0.3) ** 2
    np.testing.assert_allclose(np.asarray(hess), np.diag([expect, expect]), rtol=1e-4, atol=1e-4)
    if dtype == jnp.float64:
        check_grads(f, (center, 0.3, 0.1), order=2, modes=("fwd", "rev"), **GRAD_TOL)


def test_add_drop_profile_matches_paper():
    n = 32
    center, r, s = np.array([0.21, -0.33]), 0.4, 0.06
    out = jc.add_drop(jc.rest_state(n, jnp.float64), jnp.asarray(center), r, s).height
    c = (np.arange(n) + 0.5) * 2 / n - 1
    z, x = np.meshgrid(c, c, indexing="ij")
    dist = np.hypot(x - center[0], z - center[1])
    expect = s / 2 * (1 - np.cos(np.pi * np.maximum(0, 1 - dist / r)))
    np.testing.assert_allclose(np.asarray(out), expect, rtol=0, atol=1e-15)
