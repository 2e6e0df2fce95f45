"""Water parameters: the stability region and its boundary, never NaN/Inf, physical units."""

from __future__ import annotations

import math

import hypothesis.strategies as st
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

import jaxcaustics as jc
from helpers import (
    BOUNDARIES,
    checkerboard,
    mean_free_bound,
    neighbours,
    physical_step,
)
from jaxcaustics.water import Drops, WaterParams, WaterState


# --------------------------------------------------------------------------------------------
# Stability: the boundary k = (1 + λ)/(4λ), and just outside it


def test_stability_boundary_periodic_checkerboard_grows_linearly():
    """k = ½, λ = 1, periodic even N: the checkerboard mode has a double root −1, so its
    amplitude grows linearly (not exponentially): c_n = (−1)ⁿ(c_0 + n·b) exactly."""
    n = 16
    rng = np.random.default_rng(0)
    s0 = WaterState(jnp.asarray(rng.standard_normal((n, n))), jnp.zeros((n, n)))
    p = WaterParams(0.5, 1.0, "periodic")
    _, frames = jc.simulate(s0, p, 4000, save_every=1000)
    frames = np.asarray(frames)
    c = (frames * checkerboard(n)).mean(axis=(1, 2))  # projection after 1000, 2000, 3000, 4000
    c0 = float(np.mean(np.asarray(s0.height) * checkerboard(n)))
    b = (c - c0) / np.array([1000, 2000, 3000, 4000])
    np.testing.assert_allclose(b, b[0], rtol=1e-9)  # exactly linear in n
    assert abs(b[0]) > 0.01
    amp = np.abs(frames).max(axis=(1, 2))
    assert 2.2 > amp[3] / amp[1] > 1.8  # amplitude ∝ time: 4000 vs 2000 steps
    assert 2.5 < amp[2] / amp[0] < 3.5  # 3000 vs 1000


@pytest.mark.parametrize("n", [16, 15])
def test_stability_boundary_reflect_and_odd_periodic_bounded(n):
    """k = ½, λ = 1 with reflecting edges: the largest Laplacian eigenvalue is 4(1 + cos(π/N)) < 8,
    so no mode sits on the boundary; the state stays within the energy bound and the amplitude
    does not grow (unlike the periodic checkerboard). An odd periodic grid has no checkerboard."""
    rng = np.random.default_rng(0)
    s0 = WaterState(jnp.asarray(rng.standard_normal((n, n))), jnp.zeros((n, n)))
    p = WaterParams(0.5, 1.0, "reflect")
    _, frames = jc.simulate(s0, p, 20_000, save_every=10)
    frames = np.asarray(frames)
    e0 = float(jc.energy(s0, p))
    bound = mean_free_bound(0.5, n, e0)
    dev = np.linalg.norm(frames - frames.mean(axis=(1, 2), keepdims=True), axis=(1, 2))
    assert np.all(dev <= bound)
    amp = np.abs(frames).max(axis=(1, 2))
    assert amp[1000:].max() < 1.25 * amp[:1000].max()  # second half no larger than the first
    if n % 2:
        _, frames = jc.simulate(s0, WaterParams(0.5, 1.0, "periodic"), 20_000, save_every=10)
        amp = np.abs(np.asarray(frames)).max(axis=(1, 2))
        assert amp[1000:].max() < 1.25 * amp[:1000].max()


def test_stability_boundary_accepted():
    WaterParams(0.5, 1.0)
    WaterParams(jc.max_stable_coupling(0.9), 0.9)
    WaterParams(0.0, 0.0)
    WaterParams.from_physical(64)  # k = (1/√2)² = 0.5000000000000001 rounds onto the boundary


@pytest.mark.parametrize(
    "k,lam,match",
    [
        (0.5 * (1 + 1e-9), 1.0, r"stability bound \(1 \+ λ\)/\(4λ\)"),
        (jc.max_stable_coupling(0.9) * (1 + 1e-9), 0.9, r"stability bound \(1 \+ λ\)/\(4λ\)"),
        (0.25, 1 + 1e-9, r"attenuation must lie in \[0, 1\]"),
        (0.25, -1e-9, r"attenuation must lie in \[0, 1\]"),
        (-1e-9, 0.995, r"coupling must be >= 0"),
        (float("nan"), 0.995, r"coupling must be finite"),
        (0.25, float("inf"), r"attenuation must be finite"),
    ],
)
def test_unstable_params_refused(k, lam, match):
    with pytest.raises(ValueError, match=match):
        WaterParams(k, lam)


def _raw_growth(k, lam, n=16, steps=600):
    """Run the raw update (numpy, no checks) from a checkerboard + noise, periodic; return the
    per-step growth factor of max|h| over the last 100 steps."""
    rng = np.random.default_rng(1)
    h = checkerboard(n) + 1e-3 * rng.standard_normal((n, n))
    v = np.zeros((n, n))
    amps = []
    for _ in range(steps):
        h, v = physical_step(h, v, k, lam, "periodic")
        amps.append(np.abs(h).max() + np.abs(v).max())
    return (amps[-1] / amps[-101]) ** (1 / 100), amps


def _largest_root(k, lam, mu):
    """Spectral radius of the mode matrix [[λ, −λa], [λ, 1 − λa]], a = kμ."""
    a = k * mu
    return max(abs(np.linalg.eigvals([[lam, -lam * a], [lam, 1 - lam * a]])))


@pytest.mark.parametrize("lam", [1.0, 0.9])
def test_bound_is_tight_just_outside_blows_up(lam):
    """Just outside the bound (k = (1 + λ)/(4λ)·(1 + 10⁻³)) the checkerboard mode grows
    exponentially at the predicted rate; just inside it stays bounded."""
    k_max = jc.max_stable_coupling(lam)
    k = k_max * (1 + 1e-3)
    rate, amps = _raw_growth(k, lam)
    predicted = _largest_root(k, lam, 8.0)
    assert predicted > 1.01
    np.testing.assert_allclose(rate, predicted, rtol=1e-3)
    assert amps[-1] > 1e6 * amps[0]
    k_in = k_max * (1 - 1e-3)
    assert _largest_root(k_in, lam, 8.0) <= 1 + 1e-12
    _, amps_in = _raw_growth(k_in, lam)
    if lam < 1:  # spectral radius < 1: decays (after a transient rise)
        assert amps_in[-1] < 1e-3 * amps_in[0]
    else:  # roots on the unit circle: quasi-periodic beats, no growth
        assert max(amps_in[300:]) < 1.1 * max(amps_in[:300])


def test_attenuation_above_one_blows_up():
    """λ > 1: the mean-velocity mode has root λ > 1 (exponential growth), so λ ≤ 1 is needed."""
    n, lam = 8, 1.05
    h, v = np.zeros((n, n)), np.full((n, n), 1e-3)
    sums = []
    for _ in range(200):
        h, v = physical_step(h, v, 0.25, lam, "reflect")
        sums.append(v.sum())
    np.testing.assert_allclose(sums[-1] / sums[-2], lam, rtol=1e-12)
    assert sums[-1] > 1e4 * sums[0]


# --------------------------------------------------------------------------------------------
# Never NaN/Inf


@settings(deadline=None, max_examples=25)
@given(
    n=st.just(8),  # values vary, not shapes: every new shape is a compile
    boundary=st.sampled_from(BOUNDARIES),
    lam=st.floats(0.0, 1.0),
    frac=st.floats(0.0, 1.0),
    seed=st.integers(0, 2**31 - 1),
    scale=st.floats(1e-6, 1e3),
)
def test_never_nan_or_inf(n, boundary, lam, frac, seed, scale):
    rng = np.random.default_rng(seed)
    m = 3  # fixed count (one compile per shape); drops at step >= 30 never fall
    k = frac * (1e3 if lam == 0 else min(1e3, jc.max_stable_coupling(lam)))
    params = WaterParams(k, lam, boundary)
    state = WaterState(
        jnp.asarray(scale * rng.uniform(-1, 1, (n, n))), jnp.asarray(scale * rng.uniform(-1, 1, (n, n)))
    )
    drops = Drops(
        rng.uniform(-1.5, 1.5, (m, 2)),
        rng.uniform(1e-3, 2.0, m),
        scale * rng.uniform(-1, 1, m),
        rng.integers(0, 40, m).astype(np.int32),
    )
    out, frames = jc.simulate(state, params, 30, drops=drops, save_every=10)
    assert np.all(np.isfinite(np.asarray(out.height)))
    assert np.all(np.isfinite(np.asarray(out.velocity)))
    assert np.all(np.isfinite(np.asarray(frames)))
    one = jc.add_drop(state, drops.center[0], drops.radius[0], drops.strength[0])
    assert np.all(np.isfinite(np.asarray(one.height)))


# --------------------------------------------------------------------------------------------
# Physical parameters: same physics at any resolution


def _box_down(a, factor):
    n = a.shape[0] // factor
    return a.reshape(n, factor, n, factor).mean(axis=(1, 3))


def _physical_run(n, t_end=0.5, damping=0.0):
    """A smooth Gaussian at rest, run to physical time t_end with c = 1, dt = dx/2."""
    dx = 2.0 / n
    dt = 0.5 * dx
    params = WaterParams.from_physical(n, wave_speed=1.0, time_step=dt, damping_rate=damping)
    x, z = np.meshgrid(*(2 * [(np.arange(n) + 0.5) * dx - 1]), indexing="xy")
    h0 = 0.05 * np.exp(-((x - 0.1) ** 2 + (z + 0.15) ** 2) / (2 * 0.2**2))
    # Start symmetric in time (h_{-1} = h_1): v_0 = −½k·L h_0, so the start is 2nd-order accurate.
    k = float(params.coupling)
    v0 = -0.5 * k * (sum(neighbours(h0, "reflect")) - 4 * h0)
    steps = int(round(t_end / dt))
    out = jc.simulate(WaterState(jnp.asarray(h0), jnp.asarray(v0)), params, steps)
    return np.asarray(out.height)


@pytest.mark.parametrize("damping", [0.0, 2.0])
def test_from_physical_same_physics_at_any_resolution(damping):
    """Heights at t = 0.5 s at N = 32, 64, 128 agree after box-resampling to 32²; the
    differences shrink ~4× per doubling (the scheme is 2nd order in dx and dt), which is what
    justifies the tolerance: the 64-vs-128 difference is below 1 % of the wave amplitude."""
    h = {n: _box_down(_physical_run(n, damping=damping), n // 32) for n in (32, 64, 128)}
    amp = np.abs(h[128]).max()
    d1 = np.abs(h[32] - h[64]).max()
    d2 = np.abs(h[64] - h[128]).max()
    assert d2 < 0.01 * amp
    assert d1 / d2 > 3.0
    if damping:
        undamped = _box_down(_physical_run(128), 4)
        assert np.abs(h[128]).max() < np.abs(undamped).max()


def test_from_physical_coefficients():
    p = WaterParams.from_physical(64, wave_speed=2.0, time_step=0.01, damping_rate=3.0)
    dx = 2.0 / 64
    lam = math.exp(-3.0 * 0.01)
    np.testing.assert_allclose(float(p.coupling), (2.0 * 0.01 / dx) ** 2 / math.sqrt(lam), rtol=1e-15)
    np.testing.assert_allclose(float(p.attenuation), math.exp(-3.0 * 0.01), rtol=1e-15)
    for n in (16, 128):
        np.testing.assert_allclose(float(WaterParams.from_physical(n).coupling), 0.5, rtol=1e-15)
    with pytest.raises(ValueError, match="stability bound"):
        WaterParams.from_physical(64, wave_speed=1.0, time_step=0.1)  # c·dt/dx = 3.2
    with pytest.raises(ValueError, match="wave_speed"):
        WaterParams.from_physical(64, wave_speed=-1.0)
    with pytest.raises(ValueError, match="damping_rate"):
        WaterParams.from_physical(64, damping_rate=-1.0)
