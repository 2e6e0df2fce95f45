"""The discrete wave energy: definition, conservation, decay."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcaustics as jc
from helpers import (
    BOUNDARIES,
    drop_state,
    mean_free_bound,
    neighbours,
    numpy_energy,
    random_state,
)
from jaxcaustics.water import WaterParams, WaterState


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
    assert np.linalg.norm(h - h.mean()) <= mean_free_bound(k, n, e0)
