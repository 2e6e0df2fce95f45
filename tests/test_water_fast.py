"""The fused (two-level, whole-grid chunks) water kernel agrees with single `step`s, and
differentiates."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcaustics as jc
from helpers import BOUNDARIES, check_grads64
from jaxcaustics import water_kernel
from jaxcaustics.water import Drops

# Chunks start at multiples of water_kernel._FUSE (3): drops at a chunk start (0, 3, 6),
# strictly inside a chunk (4, 11), on the last update (19, in the single-step tail) and never
# (40). 20 steps: six fused chunks in three checkpoint blocks, then a two-step single tail (a
# 7-step run, dropped in session 6 for compile time, took the same code paths); 2 steps: shorter
# than a chunk (the unpacked single-step path).
STEPS = (0, 2, 20)
DROP_STEPS = [0, 3, 4, 6, 11, 19, 40]


def _state(n, dtype, seed=0):
    rng = np.random.default_rng(seed)
    h = jnp.asarray(rng.standard_normal((n, n)), dtype)
    v = jnp.asarray(0.1 * rng.standard_normal((n, n)), dtype)
    return jc.WaterState(h, v)


def _drops(dtype):
    m = len(DROP_STEPS)
    rng = np.random.default_rng(1)
    return Drops(
        jnp.asarray(rng.uniform(-0.8, 0.8, (m, 2)), dtype),
        jnp.full((m,), 0.3, dtype),
        jnp.asarray(rng.uniform(-0.5, 0.5, m), dtype),
        jnp.asarray(DROP_STEPS, jnp.int32),
    )


def _stepwise(state, params, steps, drops, at=None):
    """`steps` single `step`s with the drops added before their updates; with `at` (step
    counts), the list of the states after each of those counts instead (one run)."""
    dtype = state.height.dtype
    states = {0: state}
    for t in range(steps):
        falling = [] if drops is None else np.flatnonzero(np.asarray(drops.step) == t)
        for m in falling:
            s = jc.add_drop(state, drops.center[m], drops.radius[m], drops.strength[m])
            state = jc.WaterState(s.height.astype(dtype), s.velocity)
        state = jc.step(state, params)
        states[t + 1] = state
    return state if at is None else [states[a] for a in at]


@pytest.mark.parametrize("boundary", BOUNDARIES)
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
@pytest.mark.parametrize("n", [16, 23])
def test_fused_equals_single_steps(boundary, dtype, n):
    assert water_kernel._FUSE > 1  # the fused path is the one under test
    params = jc.WaterParams(0.5, 0.995, boundary)
    state, drops = _state(n, dtype), _drops(dtype)
    tol = dict(rtol=1e-5, atol=2e-5) if dtype == jnp.float32 else dict(rtol=1e-12, atol=1e-12)
    for d in (None, drops):
        refs = _stepwise(state, params, max(STEPS), d, at=STEPS)
        for steps, ref in zip(STEPS, refs):
            out = jc.simulate(state, params, steps, drops=d)
            assert out.height.dtype == dtype
            np.testing.assert_allclose(out.height, ref.height, **tol)
            np.testing.assert_allclose(out.velocity, ref.velocity, **tol)


@pytest.mark.parametrize("n", [16, 23])
def test_packed_layout_is_bitwise_the_clamped_update(n):
    """The packed layout of reflecting runs (zero margin rows and gap column, three rotating
    levels) computes the zero-padded whole-grid update bit for bit, and its margins and gap
    column stay exactly zero."""
    rng = np.random.default_rng(2)
    hp, h = (jnp.asarray(rng.standard_normal((n, n)), jnp.float32) for _ in range(2))
    k, lam = jnp.float32(0.5), jnp.float32(0.995)
    steps = 2 * water_kernel._FUSE + 1

    def packed(hp, h, k, lam):
        c = water_kernel._to_levels(hp, h, "reflect", steps)
        assert len(c) == 3 and c[0].shape == (n + 2, n + 1)
        c = water_kernel._levels_steps(c, k, lam, "reflect", steps)
        return water_kernel._from_levels(c), c[:2]

    def clamped(hp, h, k, lam):
        for _ in range(steps):
            hp, h = water_kernel._leapfrog_clamped(hp, h, k, lam)
        return hp, h

    # Compiled as users' programs are, with XLA CPU's default (MLIR) fusion emitters: the
    # suite's conftest compiles with the classic emitter, which rounds the two programs'
    # float32 updates differently in the last bit.
    args, default = (hp, h, k, lam), {"xla_cpu_use_fusion_emitters": True}
    got, buffers = jax.jit(packed).lower(*args).compile(compiler_options=default)(*args)
    ref = jax.jit(clamped).lower(*args).compile(compiler_options=default)(*args)
    for a, b in zip(got, ref):
        assert np.array_equal(a, b)
    for x in map(np.asarray, buffers):
        assert not x[0].any() and not x[-1].any() and not x[:, -1].any()


def test_chunks_and_frames_agree():
    """`start` offsets and `save_every` (chunk edges not multiples of _FUSE) change nothing."""
    params, state, drops = jc.WaterParams(), _state(16, jnp.float64), _drops(jnp.float64)
    full = jc.simulate(state, params, 20, drops=drops)
    a = jc.simulate(state, params, 5, drops=drops)
    b = jc.simulate(a, params, 15, drops=drops, start=5)
    np.testing.assert_allclose(b.height, full.height, rtol=1e-12, atol=1e-12)
    end, frames = jc.simulate(state, params, 20, drops=drops, save_every=7)
    np.testing.assert_allclose(end.height, full.height, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(frames[1], jc.simulate(state, params, 14, drops=drops).height,
                               rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("boundary", BOUNDARIES)
def test_check_grads_through_fused_simulate(boundary):
    """Forward and reverse mode through fused chunks, a drop inside a chunk, and the tail."""
    state = _state(16, jnp.float64)
    drops = Drops([[0.1, -0.2]], 0.5, 0.3, [4])

    def f(h, k, lam, center, strength):
        p = jc.WaterParams(k, lam, boundary)
        d = Drops(center[None], drops.radius, strength[None], drops.step)
        return jc.simulate(jc.WaterState(h, state.velocity), p, 11, drops=d).height

    args = (state.height, jnp.asarray(0.45), jnp.asarray(0.99), drops.center[0],
            drops.strength[0])
    check_grads64(f, args, order=1, modes=("fwd", "rev"))


def test_zero_steps_is_exact_and_velocity_roundtrips():
    """The two-level carry `(h − v, h)` is not entered for 0 steps (bit-exact), and after
    steps `v = h − h_prev` matches the single-step velocity to rounding even when `|v| ≪ |h|`."""
    state = _state(16, jnp.float32)
    out = jc.simulate(state, jc.WaterParams(), 0)
    assert np.array_equal(out.height, state.height)
    assert np.array_equal(out.velocity, state.velocity)
    offset = jc.WaterState(state.height + 100.0, 1e-3 * state.velocity)
    out = jc.simulate(offset, jc.WaterParams(), 7)
    ref = _stepwise(offset, jc.WaterParams(), 7, None)
    np.testing.assert_allclose(out.velocity, ref.velocity, rtol=0, atol=64 * 100 * 1.2e-7)
