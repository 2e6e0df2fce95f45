"""Water update: the paper's scheme, volume, simulate == repeated step, chunks, frames, traces."""

from __future__ import annotations


import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcaustics as jc
from helpers import (
    BOUNDARIES,
    EPS64,
    count_traces,
    paper_step,
    physical_step,
    random_state,
)
from jaxcaustics.water import Drops, WaterParams, WaterState


# --------------------------------------------------------------------------------------------
# The paper's update


@pytest.mark.parametrize("boundary", BOUNDARIES)
@pytest.mark.parametrize("n", [16, 17])
def test_step_reproduces_paper_update(boundary, n):
    rng = np.random.default_rng(n)
    params = WaterParams(boundary=boundary)  # defaults: the paper
    h, v = rng.standard_normal((n, n)), 0.5 * rng.standard_normal((n, n))
    state = WaterState(jnp.asarray(h), jnp.asarray(v))
    for _ in range(10):
        # one step from the same input (no accumulated drift): float64 rounding only
        hs, vs = np.asarray(state.height), np.asarray(state.velocity)
        h_ref, v_ref = paper_step(hs, vs, boundary)
        state = jc.step(state, params)
        scale = np.max(np.abs(hs)) + np.max(np.abs(vs))
        np.testing.assert_allclose(np.asarray(state.velocity), v_ref, rtol=0, atol=16 * EPS64 * scale)
        np.testing.assert_allclose(np.asarray(state.height), h_ref, rtol=0, atol=16 * EPS64 * scale)


@pytest.mark.parametrize("boundary", BOUNDARIES)
def test_step_reproduces_paper_update_float32(boundary):
    rng = np.random.default_rng(3)
    n = 16
    h = rng.standard_normal((n, n)).astype(np.float32)
    v = (0.5 * rng.standard_normal((n, n))).astype(np.float32)
    out = jc.step(WaterState(jnp.asarray(h), jnp.asarray(v)), WaterParams(boundary=boundary))
    assert out.height.dtype == jnp.float32
    h_ref, v_ref = paper_step(h.astype(np.float64), v.astype(np.float64), boundary)
    eps32 = np.finfo(np.float32).eps
    scale = np.max(np.abs(h)) + np.max(np.abs(v))
    np.testing.assert_allclose(np.asarray(out.height), h_ref, rtol=0, atol=16 * eps32 * scale)
    np.testing.assert_allclose(np.asarray(out.velocity), v_ref, rtol=0, atol=16 * eps32 * scale)


@pytest.mark.parametrize("boundary", BOUNDARIES)
def test_step_physical_form_random_params(boundary):
    rng = np.random.default_rng(7)
    for _ in range(3):
        lam = rng.uniform(0.5, 1.0)
        k = rng.uniform(0.0, 1.0) * jc.max_stable_coupling(lam)
        state = random_state(rng, 16)
        out = jc.step(state, WaterParams(k, lam, boundary))
        h_ref, v_ref = physical_step(np.asarray(state.height), np.asarray(state.velocity), k, lam, boundary)
        np.testing.assert_allclose(np.asarray(out.height), h_ref, rtol=0, atol=1e-13)
        np.testing.assert_allclose(np.asarray(out.velocity), v_ref, rtol=0, atol=1e-13)


def test_reflect_and_periodic_differ_only_at_edges():
    rng = np.random.default_rng(11)
    state = random_state(rng, 16)
    a = np.asarray(jc.step(state, WaterParams(boundary="reflect")).height)
    b = np.asarray(jc.step(state, WaterParams(boundary="periodic")).height)
    np.testing.assert_array_equal(a[1:-1, 1:-1], b[1:-1, 1:-1])
    assert np.all(np.abs(a[0] - b[0]) > 0)  # the edge rows differ (random data)


def test_default_params_are_the_paper():
    p = WaterParams()
    assert float(p.coupling) == 0.5 and float(p.attenuation) == 0.995 and p.boundary == "reflect"


# --------------------------------------------------------------------------------------------
# Invariants: volume


@pytest.mark.parametrize("boundary", BOUNDARIES)
@pytest.mark.parametrize("lam", [1.0, 0.99])
def test_volume_evolution(boundary, lam):
    """Σh is conserved when Σv = 0; otherwise Σv decays by λ per step and moves Σh accordingly."""
    rng = np.random.default_rng(5)
    n, steps = 16, 300
    h = rng.standard_normal((n, n))
    v = 0.3 * rng.standard_normal((n, n))
    k = 0.45
    params = WaterParams(k, lam, boundary)
    # zero net velocity: volume conserved
    v0 = v - v.mean()
    out = jc.simulate(WaterState(jnp.asarray(h), jnp.asarray(v0)), params, steps)
    tol = 1e3 * EPS64 * np.sum(np.abs(h))
    assert abs(float(jnp.sum(out.height)) - h.sum()) < tol
    assert abs(float(jnp.sum(out.velocity))) < tol
    # net velocity m = Σv: Σv_n = λⁿ m, Σh_n = Σh_0 + m Σ_{j=1..n} λ^j
    m = v.sum()
    out = jc.simulate(WaterState(jnp.asarray(h), jnp.asarray(v)), params, steps)
    expect = h.sum() + m * sum(lam**j for j in range(1, steps + 1))
    assert abs(float(jnp.sum(out.height)) - expect) < tol
    assert abs(float(jnp.sum(out.velocity)) - m * lam**steps) < tol


def test_volume_conserved_with_drops():
    """Drops add their own volume; nothing else changes the sum (reflecting edges)."""
    n = 32
    params = WaterParams()
    drops = Drops([[0.2, -0.1], [-0.95, 0.9]], [0.25, 0.3], [0.05, -0.03], [0, 12])
    out = jc.simulate(jc.rest_state(n, jnp.float64), params, 60, drops=drops)
    added = sum(
        float(jnp.sum(jc.drop_profile(n, drops.center[m], drops.radius[m], drops.strength[m], jnp.float64)))
        for m in range(2)
    )
    assert abs(added) > 1e-3
    assert abs(float(jnp.sum(out.height)) - added) < 1e-13


# --------------------------------------------------------------------------------------------
# simulate == repeated step; chunks; frames; traces


def _loop(state, params, steps, drops):
    """Python loop of `step`, adding drop m before update number drops.step[m]."""
    frames = []
    for t in range(steps):
        for m in range(drops.count):
            if int(drops.step[m]) == t:
                state = jc.add_drop(state, drops.center[m], drops.radius[m], drops.strength[m])
        state = jc.step(state, params)
        frames.append(np.asarray(state.height))
    return state, np.stack(frames)


SCHEDULE = Drops(
    [[0.2, -0.1], [-0.5, 0.4], [0.0, 0.6], [0.7, -0.7], [0.1, 0.1]],
    [0.3, 0.2, 0.25, 0.4, 0.5],
    [0.05, -0.04, 0.03, 0.02, 1.0],
    [0, 3, 7, 7, 22],  # the last falls at 22 >= steps: never
)


@pytest.mark.parametrize("boundary", BOUNDARIES)
def test_simulate_equals_repeated_step(boundary):
    n, steps = 16, 22
    params = WaterParams(0.5, 0.995, boundary)
    s0 = random_state(np.random.default_rng(0), n, scale=0.01, vscale=0.001)
    ref, ref_frames = _loop(s0, params, steps, SCHEDULE)
    out = jc.simulate(s0, params, steps, drops=SCHEDULE)
    np.testing.assert_allclose(np.asarray(out.height), np.asarray(ref.height), rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(out.velocity), np.asarray(ref.velocity), rtol=0, atol=1e-14)
    out2, frames = jc.simulate(s0, params, steps, drops=SCHEDULE, save_every=4)
    assert frames.shape == (steps // 4, n, n)
    np.testing.assert_allclose(np.asarray(frames), ref_frames[3::4], rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(out2.height), np.asarray(ref.height), rtol=0, atol=1e-14)
    # chunks with start= equal one run (drops fall at their absolute step)
    s, done = s0, 0
    for chunk in (3, 5, 1, 13):
        s = jc.simulate(s, params, chunk, drops=SCHEDULE, start=done)
        done += chunk
    np.testing.assert_allclose(np.asarray(s.height), np.asarray(out.height), rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.asarray(s.velocity), np.asarray(out.velocity), rtol=0, atol=1e-14)
    # the drop at step 22 never fell: it would have added ~1.0
    assert float(jnp.max(jnp.abs(out.height))) < 0.5


def test_simulate_zero_steps_is_identity():
    s0 = random_state(np.random.default_rng(0), 8)
    out = jc.simulate(s0, WaterParams(), 0, drops=SCHEDULE)
    np.testing.assert_array_equal(np.asarray(out.height), np.asarray(s0.height))


def test_simulate_traces_once_per_shape():
    n = 24  # a shape no other test uses, so the first call really traces
    drops = Drops([[0.1, 0.2]], [0.3], [0.05], [2])
    with count_traces() as first:
        jc.simulate(jc.rest_state(n, jnp.float64), WaterParams(0.5, 0.99), 7, drops=drops)
    assert len(first) > 0  # the listener sees traces (else the next check would be vacuous)
    with count_traces() as again:
        out = jc.simulate(
            jc.rest_state(n, jnp.float64),
            WaterParams(0.31, 0.9),
            7,
            drops=Drops([[-0.4, 0.5]], [0.2], [0.02], [5]),
            start=1,
        )
        out.height.block_until_ready()
    assert again == []


def test_jitted_user_function_traces_once():
    """Params and drops are pytrees of arrays: new values do not retrace a jitted caller."""

    @jax.jit
    @eqx.debug.assert_max_traces(max_traces=2)
    def run(state, params, drops):
        return jc.simulate(state, params, 10, drops=drops).height

    s = jc.rest_state(16, jnp.float64)
    a = run(s, WaterParams(0.5, 0.995), Drops([[0.1, 0.2]], [0.3], [0.05], [0]))
    b = run(s, WaterParams(0.3, 0.9), Drops([[-0.3, 0.4]], [0.2], [0.02], [4]))
    assert eqx.debug.get_num_traces(run) == 1
    assert not np.allclose(np.asarray(a), np.asarray(b))
    run(jc.rest_state(8, jnp.float64), WaterParams(), Drops([[0.1, 0.2]], [0.3], [0.05], [0]))
    assert eqx.debug.get_num_traces(run) == 2  # a new shape does trace
