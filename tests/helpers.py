"""Shared test settings and fixtures-as-functions: tolerances, gradient-check settings,
lattices, random water states, trace counting and the independent numpy water reference.

Import as `from helpers import ...` (pytest puts `tests/` on the path: rootdir-relative
imports, no package)."""

from __future__ import annotations

import contextlib
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads

import jaxcaustics as jc

# --------------------------------------------------------------------------------------------
# Tolerances and gradient checks

EPS64 = np.finfo(np.float64).eps

GRAD_TOL = dict(eps=1e-6, atol=1e-5, rtol=1e-5)
"""`check_grads` settings (FINDINGS: float64, order 1; the default eps=1e-4 crosses the kinks
of bilinear/box weights at texel boundaries)."""

EXACT = dict(rtol=1e-12, atol=1e-12)
"""float64 agreement of two implementations of the same arithmetic."""

F32 = dict(rtol=1e-5, atol=1e-7)
"""float32 rounding (fused vs single-step paths)."""

BOUNDARIES = ("reflect", "periodic")

TINY, SMALL = 8, 16
"""Grid sizes for new tests: shared shapes keep the compile cache warm."""


def check_grads64(f, args, *, order: int = 1, modes=("fwd", "rev")):
    """`jax.test_util.check_grads` with `GRAD_TOL` on `jax.jit(f)` (the compiled program users
    run; op-by-op dispatch of the same checks cost ~1.4× the time), refusing to run outside
    float64."""
    assert jnp.zeros(()).dtype == jnp.float64, "gradient checks run in float64 (conftest)"
    check_grads(jax.jit(f), args, order=order, modes=modes, **GRAD_TOL)


# --------------------------------------------------------------------------------------------
# Surfaces and lattices


def random_surface(n, seed, amplitude=0.01, modes=4):
    """A smooth random surface: a few plane waves with random directions and phases."""
    rng = np.random.default_rng(seed)
    x, z = jc.mesh(n, jnp.float64)
    h = jnp.zeros((n, n))
    for _ in range(modes):
        k = rng.uniform(2, 6, size=2) * rng.choice([-1, 1], size=2)
        h = h + amplitude * jnp.cos(k[0] * x + k[1] * z + rng.uniform(0, 2 * np.pi))
    return h




def jittered_lattice(m, r, seed, spread=0.3, margin=0.0):
    """Corner positions `(px, pz)`, each `(m + 1, m + 1)`, of an `m × m` lattice over an `r × r`
    map in pixel units (pixel `k` spans `[k − ½, k + ½]`), jittered by `spread` cells (folded
    where `spread` is large) and extending `margin` pixels past the map; numpy float64."""
    rng = np.random.default_rng(seed)
    c = np.linspace(-0.5 - margin, r - 0.5 + margin, m + 1)
    pz, px = np.meshgrid(c, c, indexing="ij")
    step = (r + 2 * margin) / m
    px = px + spread * step * rng.normal(size=px.shape)
    pz = pz + spread * step * rng.normal(size=pz.shape)
    return px, pz


# --------------------------------------------------------------------------------------------
# Water: random states and the independent numpy reference


def random_state(rng, n, scale=1.0, vscale=0.3):
    return jc.WaterState(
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
        e = sum(np.sum((h - np.roll(h, 1, ax)) * (hp - np.roll(hp, 1, ax))) for ax in (0, 1))
    else:
        e = sum(np.sum(np.diff(h, axis=ax) * np.diff(hp, axis=ax)) for ax in (0, 1))
    return 0.5 * np.sum(v * v) + 0.5 * k * e


def mean_free_bound(k, n, energy):
    """Rigorous bound on ‖h − mean(h)‖₂ from the energy, reflecting edges, 0 < kμ < 4.

    Per eigenmode of the (Neumann) graph Laplacian, with a = kμ,
    E_m = ½v² + ½a h² − ½a h v ≥ a(4 − a)h²/8, so ‖h − h̄‖² ≤ 8E / min_m a_m(4 − a_m).
    """
    mu_min = 2 - 2 * math.cos(math.pi / n)
    mu_max = 4 * (1 + math.cos(math.pi / n))
    a1, a2 = k * mu_min, k * mu_max
    assert a2 < 4
    return math.sqrt(8 * energy / min(a1 * (4 - a1), a2 * (4 - a2)))


# --------------------------------------------------------------------------------------------
# Tracing


@contextlib.contextmanager
def count_traces():
    """Collect the names of functions traced to jaxprs (any jit) inside the block."""
    events = []

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/jaxpr_trace_duration":
            events.append(kwargs.get("fun_name", "?"))

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield events
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
