"""Public differentiable functions of water, metrics and inverse under `jit`, `grad` and
`vmap`, with tuples of traced scalars as arguments; `check_grads` (float64) for `energy`,
`constrain` and fall-time `drop_heights`; no retraces for new parameter values; no JAX arrays
built at import."""

from __future__ import annotations

import subprocess
import sys

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import inverse as inv
import jaxcaustics as jc
from helpers import EXACT, GRAD_TOL, TINY, check_grads64, count_traces
from inverse.model import drop_heights, render_drops
from jaxcaustics import metrics
from jaxcaustics.water import Drops, WaterParams, WaterState

N = TINY
_rng = np.random.default_rng(7)
H0 = _rng.standard_normal((N, N)) * 0.05
V0 = _rng.standard_normal((N, N)) * 0.01
W = _rng.standard_normal((N, N))  # weights: a scalar with a non-trivial gradient
B = 1.0 + 0.3 * _rng.standard_normal((N, N))  # a non-flat reference map


def _state(x):
    return WaterState(jnp.asarray(H0) * x, jnp.asarray(V0))


def _w(a):
    return jnp.sum(jnp.asarray(W[: a.shape[0], : a.shape[1]]) * a)


# Each case: a scalar function of a scalar `x`, built from the public function with tuples of
# traced scalars where the API takes vectors; and a point `x0` away from kinks.
FUNCTIONS = {
    "step": (lambda x: _w(jc.step(_state(x), WaterParams(0.3 + 0.1 * x, 0.99)).height), 0.9),
    "simulate": (
        lambda x: _w(jc.simulate(_state(1.0), WaterParams(0.3 + 0.1 * x, 0.99), 5,
                                 drops=Drops([(0.2 * x, -0.1)], 0.4, 0.05 * x, [2])).height),
        0.9,
    ),
    "add_drop": (lambda x: _w(jc.add_drop(_state(1.0), (0.1 * x, -0.2), 0.3 + 0.1 * x, 0.05).height), 0.8),
    "drop_profile": (lambda x: _w(jc.drop_profile(N, (x * 0.2, 0.05), 0.4, 0.05 * x, jnp.float64)), 1.1),
    "energy": (lambda x: jc.energy(WaterState(jnp.asarray(H0) * x, jnp.asarray(V0) * x),
                                   WaterParams(0.4 + 0.05 * x, 1.0)), 1.2),
    "laplacian": (lambda x: _w(jc.laplacian(jnp.asarray(H0) * x ** 2)), 0.7),
    "from_physical": (
        lambda x: (lambda p: p.coupling + p.attenuation)(
            WaterParams.from_physical(N, wave_speed=x, time_step=0.05, damping_rate=2.0 * x)),
        1.3,
    ),
    "caustic_error": (lambda x: metrics.caustic_error(jnp.asarray(B) * x, jnp.asarray(B)), 1.1),
    "relative_error": (lambda x: metrics.relative_error(jnp.asarray(B) * x, jnp.asarray(B)), 1.1),
    "box_downsample": (lambda x: _w(metrics.box_downsample(jnp.asarray(H0) * x ** 2, 2)), 0.8),
    "constrain": (lambda x: jnp.sum(inv.constrain(jnp.asarray([[x, -0.3, 0.2 * x, 0.1, x]]),
                                                  inv.Bounds(center=0.5 + 0.4 * x), 10) ** 2), 0.6),
    "unconstrain": (lambda x: jnp.sum(inv.unconstrain(jnp.asarray([[0.1 * x, -0.2, 0.1, 0.02]]),
                                                      inv.Bounds(), 10) ** 2), 0.9),
    "drop_heights": (
        lambda x: _w(drop_heights(jnp.stack([jnp.asarray([0.1 * x, -0.2, 0.3, 0.04, 1.0 + 2.5 * x])]),
                                  N, 6, WaterParams(0.3 + 0.1 * x, 0.995))),
        0.5,
    ),
    "loss": (lambda x: inv.loss(jnp.asarray(B) ** x, jnp.asarray(B)), 1.3),
    "residual": (lambda x: jnp.sum(inv.residual(jnp.asarray(B) * x + jnp.asarray(H0), jnp.asarray(B),
                                                brightness_independent=False) ** 2), 0.9),
    "render_drops": (
        lambda x: _w(render_drops(jnp.asarray([[0.1, -0.1, 0.4, 0.03 * x]]), N, 4, None,
                                  inv.Optics(depth=0.5 + 0.5 * x, light_dir=(0.1 * x, -1.0, 0.0)), N)),
        1.1,
    ),
}


@pytest.mark.parametrize("name", list(FUNCTIONS))
def test_jit_grad_vmap(name):
    f, x0 = FUNCTIONS[name]
    jf = jax.jit(f)
    value = float(jf(x0))
    assert np.isfinite(value)
    xs = jnp.asarray([x0, x0 + GRAD_TOL["eps"], x0 - GRAD_TOL["eps"]])
    batched = np.asarray(jax.jit(jax.vmap(f))(xs))
    np.testing.assert_allclose(batched, [float(jf(x)) for x in xs], **EXACT)
    g = float(jax.jit(jax.grad(f))(x0))
    fd = (batched[1] - batched[2]) / (2 * GRAD_TOL["eps"])
    assert g != 0.0  # the case really depends on x (else the comparison would be vacuous)
    np.testing.assert_allclose(g, fd, rtol=GRAD_TOL["rtol"], atol=GRAD_TOL["atol"])


def test_add_drop_grad_with_tuple_of_tracers():
    """The issue's case: `add_drop(state, (cx, cz), r, s)` under `jax.grad`."""
    s = jc.rest_state(N, jnp.float64)

    def f(cx, cz, r, a):
        return _w(jc.add_drop(s, (cx, cz), r, a).height)

    check_grads64(f, (0.13, -0.21, 0.35, 0.05), order=1)


def test_check_grads_energy():
    def f(h, v, k):
        return jc.energy(WaterState(h, v), WaterParams(k, 1.0, "periodic"))

    check_grads64(f, (jnp.asarray(H0), jnp.asarray(V0), 0.37), order=1)


def test_check_grads_constrain_in_params_and_bounds():
    z = jnp.asarray([[0.3, -1.2, 0.4, -0.7, 0.2], [-0.5, 0.8, -1.1, 0.9, -0.4]])

    def f(z, c, rlo, shi):
        return inv.constrain(z, inv.Bounds(center=c, radius=(rlo, 0.3), strength=(-0.1, shi)), 12)

    check_grads64(f, (z, 0.9, 0.04, 0.12), order=1)


def test_check_grads_fall_time_drop_heights():
    """Fractional fall times (between integers: the relaxation is smooth there)."""
    theta = jnp.asarray([[0.1, -0.2, 0.3, 0.04, 1.4], [-0.25, 0.3, 0.25, -0.03, 3.7]])
    water = WaterParams(0.4, 0.99)
    check_grads64(lambda t: drop_heights(t, N, 6, water), (theta,), order=1)


def test_simulate_start_and_steps_under_jit_and_vmap():
    """`start` is an array (traced, vmapped); a drop falls at its absolute step."""
    drops = Drops([(0.0, 0.0)], 0.4, 0.05, [3])
    s = jc.rest_state(N, jnp.float64)
    run = jax.jit(lambda t0: jc.simulate(s, None, 2, drops=drops, start=t0).height)
    outs = jax.vmap(run)(jnp.arange(5))
    peaks = np.asarray(jnp.abs(outs).max(axis=(1, 2)))
    # starts 0 (updates 0, 1) and 4 (updates 4, 5) never see the drop at 3; starts 2, 3 do.
    assert peaks[0] == 0 and peaks[1] == 0 and peaks[4] == 0 and peaks[2] > 0 and peaks[3] > 0


def test_public_simulate_does_not_retrace_for_new_parameter_values():
    n = 12  # a shape no other test uses, so the first call really traces
    s = jc.rest_state(n, jnp.float64)
    drops = Drops([(0.1, 0.2)], 0.3, 0.05, [1])
    with count_traces() as first:
        a = jc.simulate(s, WaterParams.from_physical(n, damping_rate=0.5), 6, drops=drops)
    assert any("simulate" in name for name in first)  # the listener sees the trace
    with count_traces() as again:
        b = jc.simulate(s, WaterParams.from_physical(n, wave_speed=0.7, damping_rate=1e6), 6,
                        drops=Drops([(-0.3, 0.1)], 0.2, 0.02, [4]))
        b.height.block_until_ready()
    assert [name for name in again if "simulate" in name] == []
    assert not np.allclose(np.asarray(a.height), np.asarray(b.height))


def test_constrain_with_new_bounds_does_not_retrace():
    @jax.jit
    @eqx.debug.assert_max_traces(max_traces=1)
    def f(z, bounds):
        return inv.constrain(z, bounds, 10)

    z = jnp.zeros((2, 4))
    a = f(z, inv.Bounds())
    b = f(z, inv.Bounds(center=0.5, radius=(0.05, 0.2), strength=(-0.2, 0.3)))
    assert eqx.debug.get_num_traces(f) == 1 and not np.allclose(np.asarray(a), np.asarray(b))


@pytest.mark.parametrize("damping", [1e4, 1e6])
def test_from_physical_whole_range_is_finite_and_overdamped(damping):
    """Strong damping used to overflow (exp) or divide by zero; now finite, stable, and the
    velocity is gone after one step."""
    p = WaterParams.from_physical(16, damping_rate=damping)
    k, lam = float(p.coupling), float(p.attenuation)
    assert np.isfinite(k) and np.isfinite(lam) and 0 < lam < 1e-17
    assert k * lam <= 0.5  # the force the update applies, (c·dt/dx)²·√λ
    state = jc.add_drop(jc.rest_state(16, jnp.float64), (0.0, 0.0), 0.4, 0.05)
    out = jc.simulate(state, p, 50)
    assert np.all(np.isfinite(np.asarray(out.height)))
    assert float(jnp.abs(out.velocity).max()) < 1e-6
    np.testing.assert_allclose(np.asarray(out.height), np.asarray(state.height), atol=1e-6)


def test_from_physical_is_traceable():
    f = jax.jit(lambda c, g: WaterParams.from_physical(32, wave_speed=c, time_step=0.02, damping_rate=g).coupling)
    dx = 2.0 / 32
    np.testing.assert_allclose(float(f(1.0, 0.0)), (0.02 / dx) ** 2, rtol=1e-12)
    # d/dc of (c·dt/dx)²·exp(γ·dt/2) = 2c(dt/dx)²·exp(γ·dt/2)
    np.testing.assert_allclose(float(jax.grad(f)(1.5, 3.0)), 2 * 1.5 * (0.02 / dx) ** 2 * np.exp(0.03),
                               rtol=1e-12)


def test_defaults_follow_x64_at_call_time():
    """Defaults are built when called (after conftest enabled x64), not at import."""
    s = jc.rest_state(N, jnp.float64)
    assert jc.step(s).height.dtype == jnp.float64
    assert jc.energy(s).dtype == jnp.float64
    assert inv.Bounds().center.dtype == jnp.float64 and inv.Optics().depth.dtype == jnp.float64


def test_no_jax_arrays_built_at_import():
    code = (
        "import jaxcaustics, jaxcaustics.water, jaxcaustics.drops, jaxcaustics.metrics, inverse, "
        "inverse.drops, inverse.freeform, inverse.targets, inverse.config, jaxcaustics.scene, render, "
        "render.frame, render.viewer.frame_renderer, render.viewer.server\n"
        "from jax._src import xla_bridge\n"
        "print(xla_bridge.backends_are_initialized())"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "False", r.stdout + r.stderr
