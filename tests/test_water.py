"""Water simulation: the paper's update, invariants, stability, gradients, scan/jit, bad input.

Everything runs in float64 (conftest) unless a test says otherwise; grids are small.
"""

from __future__ import annotations

import contextlib
import math

import equinox as eqx
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from jax.test_util import check_grads

import jaxcaustics as jc
from jaxcaustics.water import Drops, WaterParams, WaterState

BOUNDARIES = ("reflect", "periodic")
EPS64 = np.finfo(np.float64).eps
GRAD_TOL = dict(eps=1e-6, atol=1e-5, rtol=1e-5)  # FINDINGS: small eps for kinked functions


# --------------------------------------------------------------------------------------------
# Independent numpy reference


def neighbours(h, boundary):
    """The four neighbours (up, down, left, right) of every sample."""
    if boundary == "periodic":
        return (np.roll(h, 1, 0), np.roll(h, -1, 0), np.roll(h, 1, 1), np.roll(h, -1, 1))
    n = h.shape[0]
    up = h[np.r_[0, 0 : n - 1], :]  # row i-1, clamped at the edge
    down = h[np.r_[1:n, n - 1], :]
    left = h[:, np.r_[0, 0 : n - 1]]
    right = h[:, np.r_[1:n, n - 1]]
    return up, down, left, right


def paper_step(h, v, boundary, lam=0.995):
    """The paper's form: v ← λ(v + 2(mean4(h) − h)), h ← h + v."""
    mean4 = sum(neighbours(h, boundary)) / 4.0
    v = lam * (v + 2.0 * (mean4 - h))
    return h + v, v


def physical_step(h, v, k, lam, boundary):
    """The physical form: v ← λ(v + k(sum4(h) − 4h)), h ← h + v."""
    v = lam * (v + k * (sum(neighbours(h, boundary)) - 4.0 * h))
    return h + v, v


def numpy_energy(h, v, k, boundary):
    """½Σv² + ½k Σ_edges ∇h·∇h_prev, with h_prev = h − v (written independently)."""
    hp = h - v
    if boundary == "periodic":
        e = sum(
            np.sum((a - np.roll(a, 1, ax)) * (b - np.roll(b, 1, ax)))
            for ax in (0, 1)
            for a, b in [(h, hp)]
        )
    else:
        e = sum(np.sum(np.diff(h, axis=ax) * np.diff(hp, axis=ax)) for ax in (0, 1))
    return 0.5 * np.sum(v * v) + 0.5 * k * e


def random_state(rng, n, scale=1.0, vscale=0.3):
    return WaterState(
        jnp.asarray(scale * rng.standard_normal((n, n))),
        jnp.asarray(vscale * rng.standard_normal((n, n))),
    )


def drop_state(n, drops, dtype=jnp.float64):
    """Flat water with droplets `[(center, radius, strength), ...]` added, at rest."""
    s = jc.rest_state(n, dtype)
    for c, r, a in drops:
        s = jc.add_drop(s, jnp.asarray(c, dtype), r, a)
    return s


def checkerboard(n):
    return (-1.0) ** np.add.outer(np.arange(n), np.arange(n))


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
# Invariants: energy


def test_energy_matches_numpy_definition():
    rng = np.random.default_rng(2)
    for boundary in BOUNDARIES:
        s = random_state(rng, 16)
        p = WaterParams(0.3, 0.99, boundary)
        expect = numpy_energy(np.asarray(s.height), np.asarray(s.velocity), 0.3, boundary)
        np.testing.assert_allclose(float(jc.energy(s, p)), expect, rtol=1e-13)


@pytest.mark.parametrize("boundary,k", [("reflect", 0.5), ("reflect", 0.3), ("periodic", 0.45)])
def test_energy_conserved_undamped(boundary, k):
    rng = np.random.default_rng(4)
    n = 16
    s = random_state(rng, n)
    p = WaterParams(k, 1.0, boundary)
    e0 = float(jc.energy(s, p))
    assert e0 > 0
    for _ in range(5):
        s = jc.simulate(s, p, 200)
        np.testing.assert_allclose(float(jc.energy(s, p)), e0, rtol=1e-11)


def _energies(state, params, steps):
    """Energy after each of `steps` updates (index 0 = initial), from saved frames: v_n = h_n − h_{n−1}."""
    _, frames = jc.simulate(state, params, steps, save_every=1)
    hs = jnp.concatenate([state.height[None], frames])
    vs = jnp.concatenate([state.velocity[None], hs[1:] - hs[:-1]])
    return np.asarray(jax.vmap(lambda h, v: jc.energy(WaterState(h, v), params))(hs, vs))


@pytest.mark.parametrize("boundary", BOUNDARIES)
def test_energy_one_step_identity(boundary):
    """Exact per-step change: E' − E = −½(1 − λ)·⟨w, v' + v⟩ with w = v + k·L h, v' = λw.

    So E decreases in a step iff ⟨w, v' + v⟩ > 0: not guaranteed for every state (see the
    standing-mode test), but always for the first step from rest (v = 0).
    """
    rng = np.random.default_rng(9)
    for lam in (0.9, 0.995):
        s = random_state(rng, 16)
        k = 0.4
        p = WaterParams(k, lam, boundary)
        h, v = np.asarray(s.height), np.asarray(s.velocity)
        w = v + k * (sum(neighbours(h, boundary)) - 4 * h)
        s1 = jc.step(s, p)
        de = float(jc.energy(s1, p) - jc.energy(s, p))
        expect = -0.5 * (1 - lam) * np.sum(w * (lam * w + v))
        np.testing.assert_allclose(de, expect, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize(
    "boundary,k,lam,drops",
    [
        ("reflect", 0.5, 0.995, [((0.13, -0.21), 0.2, 0.05)]),
        ("periodic", 0.5, 0.9, [((0.13, -0.21), 0.2, 0.05), ((-0.6, 0.5), 0.35, -0.08)]),
        ("reflect", 0.2, 0.99, [((0.9, 0.9), 0.5, 0.1), ((-0.3, 0.0), 0.1, 0.02)]),
        ("reflect", 0.5, 0.995, [((0.0, 0.0), 0.7, 0.1)]),
    ],
)
def test_energy_decays_monotonically_for_drops_from_rest(boundary, k, lam, drops):
    """Drops started from rest: E strictly decreases at every one of 400 steps (λ < 1)."""
    p = WaterParams(k, lam, boundary)
    e = _energies(drop_state(32, drops), p, 400)
    assert e[0] > 0
    assert np.all(np.diff(e) < 0), np.nonzero(np.diff(e) >= 0)[0][:10]
    assert e[-1] < e[0] * lam**100  # and it really goes down


def test_energy_not_monotone_per_step_for_a_standing_mode_but_envelope_decays():
    """A single standing mode from rest: the leapfrog energy rises in some steps (by ~1e-3
    relative for λ = 0.9), yet never exceeds its start and decays period by period."""
    n, lam = 32, 0.9
    x = np.arange(n)
    h0 = np.cos(2 * np.pi * 3 * x / n)[None, :] * np.ones((n, 1))
    p = WaterParams(0.5, lam, "periodic")
    e = _energies(WaterState(jnp.asarray(h0), jnp.zeros((n, n))), p, 200)
    d = np.diff(e)
    assert np.any(d > 0)  # not monotone per step
    assert d[0] < 0  # first step from rest always loses energy
    assert np.all(e[1:] < e[0])
    # the mode's period is 2π/θ with cos θ = 1 − a/2 (λ-free part); use windows of that length
    a = 0.5 * 4 * math.sin(math.pi * 3 / n) ** 2
    period = int(math.ceil(2 * math.pi / math.acos(1 - a / 2)))
    maxima = [e[i : i + period].max() for i in range(0, len(e) - period, period)]
    assert len(maxima) >= 3
    assert np.all(np.diff(maxima) < 0)


def _mean_free_bound(k, n, energy):
    """Rigorous bound on ‖h − mean(h)‖₂ from the energy, reflecting edges, 0 < kμ < 4.

    Per eigenmode of the (Neumann) graph Laplacian, with a = kμ,
    E_m = ½v² + ½a h² − ½a h v ≥ a(4 − a)h²/8, so ‖h − h̄‖² ≤ 8E / min_m a_m(4 − a_m).
    """
    mu_min = 2 - 2 * math.cos(math.pi / n)
    mu_max = 4 * (1 + math.cos(math.pi / n))
    a1, a2 = k * mu_min, k * mu_max
    assert a2 < 4
    return math.sqrt(8 * energy / min(a1 * (4 - a1), a2 * (4 - a2)))


def test_bounded_for_100000_undamped_steps():
    n, k = 32, 0.45
    p = WaterParams(k, 1.0, "reflect")
    s0 = drop_state(n, [((0.1, -0.3), 0.2, 0.05), ((-0.5, 0.4), 0.15, -0.03)])
    e0 = float(jc.energy(s0, p))
    s = jc.simulate(s0, p, 100_000)
    h = np.asarray(s.height)
    assert np.all(np.isfinite(h))
    np.testing.assert_allclose(float(jc.energy(s, p)), e0, rtol=1e-9)
    np.testing.assert_allclose(h.sum(), float(jnp.sum(s0.height)), rtol=1e-8)
    assert np.linalg.norm(h - h.mean()) <= _mean_free_bound(k, n, e0)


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
    bound = _mean_free_bound(0.5, n, e0)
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


@contextlib.contextmanager
def count_traces():
    """Count jaxpr traces of jitted functions (any function) inside the block."""
    events = []

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/jaxpr_trace_duration":
            events.append(kwargs.get("fun_name", "?"))

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield events
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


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


# --------------------------------------------------------------------------------------------
# Bad input


def _state(h, v=None):
    h = jnp.asarray(h, jnp.float64)
    return WaterState(h, jnp.zeros_like(h) if v is None else jnp.asarray(v, jnp.float64))


@pytest.mark.parametrize("fn", ["step", "simulate", "add_drop", "energy"])
@pytest.mark.parametrize(
    "height,match",
    [
        (np.zeros((8, 9)), r"state\.height must be square"),
        (np.zeros((8,)), r"state\.height must be a 2-D"),
        (np.zeros((2, 8, 8)), r"state\.height must be a 2-D"),
        (np.where(np.eye(8) > 0, np.nan, 0.0), r"state\.height must be finite"),
        (np.where(np.eye(8) > 0, np.inf, 0.0), r"state\.height must be finite"),
    ],
)
def test_bad_state_refused(fn, height, match):
    s = _state(height)
    calls = {
        "step": lambda: jc.step(s),
        "simulate": lambda: jc.simulate(s, WaterParams(), 3),
        "add_drop": lambda: jc.add_drop(s, jnp.zeros(2), 0.1, 0.1),
        "energy": lambda: jc.energy(s),
    }
    with pytest.raises(ValueError, match=match):
        calls[fn]()


def test_bad_velocity_refused():
    v = np.zeros((8, 8))
    v[2, 3] = np.nan
    with pytest.raises(ValueError, match=r"state\.velocity must be finite"):
        jc.step(_state(np.zeros((8, 8)), v))


def test_mismatched_height_velocity():
    with pytest.raises(ValueError, match="height and velocity must have the same shape"):
        WaterState(jnp.zeros((8, 8)), jnp.zeros((9, 9)))


@pytest.mark.parametrize("radius", [0.0, -0.1, float("nan")])
def test_bad_radius(radius):
    s = jc.rest_state(8, jnp.float64)
    with pytest.raises(ValueError, match="radius"):
        jc.add_drop(s, jnp.zeros(2), radius, 0.1)
    with pytest.raises(ValueError, match=r"drops\.radius"):
        Drops([[0.0, 0.0]], [radius], [0.1], [0])


def test_bad_drop_inputs():
    s = jc.rest_state(8, jnp.float64)
    with pytest.raises(ValueError, match="center must have shape"):
        jc.add_drop(s, jnp.zeros(3), 0.1, 0.1)
    with pytest.raises(ValueError, match="center must be finite"):
        jc.add_drop(s, jnp.asarray([np.nan, 0.0]), 0.1, 0.1)
    with pytest.raises(ValueError, match="strength must be finite"):
        jc.add_drop(s, jnp.zeros(2), 0.1, np.inf)
    with pytest.raises(ValueError, match=r"drops\.step must be >= 0"):
        Drops([[0.0, 0.0]], [0.1], [0.1], [-1])
    with pytest.raises(TypeError, match=r"drops\.step must be integers"):
        Drops([[0.0, 0.0]], [0.1], [0.1], [1.5])
    with pytest.raises(ValueError, match=r"center must have shape \(M, 2\)"):
        Drops([[0.0, 0.0, 0.0]], [0.1], [0.1], [0])
    with pytest.raises(TypeError, match="drops must be a Drops"):
        jc.simulate(s, WaterParams(), 2, drops=[(0.0, 0.0)])


def test_unknown_boundary():
    with pytest.raises(ValueError, match="boundary must be one of"):
        WaterParams(0.5, 0.99, "mirror")
    with pytest.raises(ValueError, match="boundary must be one of"):
        WaterParams.from_physical(16, boundary="wrap")


@pytest.mark.parametrize("steps", [-1, 2.5, None, "3", True, float("inf")])
def test_bad_steps(steps):
    with pytest.raises(ValueError, match="steps must be an integer >= 0"):
        jc.simulate(jc.rest_state(8, jnp.float64), WaterParams(), steps)


@pytest.mark.parametrize("save_every", [0, -2, 1.5, "2"])
def test_bad_save_every(save_every):
    with pytest.raises(ValueError, match="save_every must be an integer >= 1"):
        jc.simulate(jc.rest_state(8, jnp.float64), WaterParams(), 4, save_every=save_every)


def test_bad_start_and_params_type():
    s = jc.rest_state(8, jnp.float64)
    with pytest.raises(ValueError, match="start must be a scalar integer >= 0"):
        jc.simulate(s, WaterParams(), 4, start=-1)
    with pytest.raises(TypeError, match="params must be a WaterParams"):
        jc.step(s, {"coupling": 0.5})
    with pytest.raises(ValueError, match="n must be >= 2"):
        jc.rest_state(1)
