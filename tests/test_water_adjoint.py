"""The adjoint water gradient (`jaxcaustics.water_adjoint`): the same numbers as plain
(checkpointed) autodiff of the time loop, finite differences, every transformation, and
reverse-mode memory that does not grow with the number of steps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxcaustics as jc
from helpers import SMALL, check_grads64
from jaxcaustics import water_adjoint
from jaxcaustics.water import Drops

STEPS = 20
# Drops on the first update, at a fused-chunk start (3), strictly inside chunks (4, 11), on the
# last update (19), never (40); two at once (11).
DROP_STEPS = [0, 3, 4, 11, 11, 19, 40]


def _inputs(n=SMALL, seed=0):
    rng = np.random.default_rng(seed)
    m = len(DROP_STEPS)
    return dict(
        h=jnp.asarray(rng.standard_normal((n, n))),
        v=jnp.asarray(0.1 * rng.standard_normal((n, n))),
        c=jnp.asarray(rng.uniform(-0.8, 0.8, (m, 2))),
        r=jnp.asarray(rng.uniform(0.2, 0.5, m)),
        s=jnp.asarray(rng.uniform(-0.5, 0.5, m)),
        k=jnp.asarray(0.45),
        lam=jnp.asarray(0.99),
    )


def _loss(out, h, frames=None):
    """Nonlinear in every output (the cotangents depend on the forward values)."""
    total = jnp.sum(out[0] ** 2) + jnp.sum(jnp.sin(out[1]) * h)
    return total if frames is None else total + jnp.sum(jnp.cos(frames))


def _simulate_loss(boundary, steps, save_every, start=0):
    when = jnp.asarray(DROP_STEPS, jnp.int32)

    def f(h, v, c, r, s, k, lam):
        out = jc.simulate(jc.WaterState(h, v), jc.WaterParams(k, lam, boundary), steps,
                          drops=Drops(c, r, s, when), save_every=save_every, start=start)
        if save_every is None:
            return _loss((out.height, out.velocity), h)
        return _loss((out[0].height, out[0].velocity), h, out[1])

    def f_autodiff(h, v, c, r, s, k, lam):  # the same loop, differentiated by plain autodiff
        out = water_adjoint._plain(boundary, steps, save_every, h, v, k, lam, (c, r, s, when),
                                   jnp.asarray(start, jnp.int32))
        return _loss(out[:2], h, out[2] if save_every is not None else None)

    return f, f_autodiff


ARGS = ("h", "v", "c", "r", "s", "k", "lam")


@pytest.mark.parametrize("boundary,save_every,start,steps",
                         [("reflect", None, 0, STEPS), ("periodic", 6, 0, STEPS), ("reflect", 5, 2, STEPS),
                          ("reflect", None, 0, 2 * STEPS)])
def test_adjoint_equals_autodiff(boundary, save_every, start, steps):
    """Reverse mode: the adjoint (state, drops) and checkpointed (k, λ) gradients agree with
    plain autodiff of the same loop to float64 round-off; frames at a fused chunk's edge and
    inside one, a tail after the last frame, an offset `start`; 40 steps: blocks of chunks
    where no drop falls (run without conditionals) before and after those where drops do."""
    x = _inputs()
    f, f_ref = _simulate_loss(boundary, steps, save_every, start)
    args = tuple(x[a] for a in ARGS)
    g = jax.jit(jax.grad(f, argnums=tuple(range(7))))(*args)
    g_ref = jax.jit(jax.grad(f_ref, argnums=tuple(range(7))))(*args)
    for name, a, b in zip(ARGS, g, g_ref):
        scale = float(jnp.max(jnp.abs(b)))
        assert scale > 0, name  # every input matters (else the comparison proves nothing)
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * scale, err_msg=name)
    if save_every is not None:
        return
    # Without k, λ the adjoint alone runs (no checkpointed loop): the same numbers.
    g5 = jax.jit(jax.grad(f, argnums=tuple(range(5))))(*args)
    for name, a, b in zip(ARGS, g5, g_ref):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(b))),
                                   err_msg=name)


def test_adjoint_check_grads_and_forward_mode():
    """Finite differences (fwd, rev) through the adjoint with drops and frames, and forward mode
    (`jacfwd`) equal to reverse mode (`jacrev`) for the drop parameters."""
    x = _inputs(n=12, seed=3)
    when = jnp.asarray(DROP_STEPS, jnp.int32)

    def f(h, c, s):
        end, frames = jc.simulate(jc.WaterState(h, x["v"]), jc.WaterParams(0.45, 0.99), 13,
                                  drops=Drops(c, x["r"], s, when), save_every=4)
        return end.velocity, frames

    check_grads64(f, (x["h"], x["c"], x["s"]))
    ja = jax.jit(jax.jacfwd(lambda c: f(x["h"], c, x["s"])[1]))(x["c"])
    jb = jax.jit(jax.jacrev(lambda c: f(x["h"], c, x["s"])[1]))(x["c"])
    np.testing.assert_allclose(ja, jb, rtol=0, atol=1e-13 * float(jnp.max(jnp.abs(jb))))


def test_adjoint_vmap_and_linearize_transpose():
    """`vmap` of the gradient equals per-item gradients; `linearize` + `linear_transpose`
    (as optimistix's Gauss–Newton uses it) is the gradient."""
    x = _inputs(n=12, seed=4)
    when = jnp.asarray(DROP_STEPS, jnp.int32)

    def heights(c):
        return jc.simulate(jc.WaterState(x["h"], x["v"]), jc.WaterParams(), STEPS,
                           drops=Drops(c, x["r"], x["s"], when)).height

    def loss(c):
        return jnp.sum(heights(c) ** 2)

    @jax.jit  # inside one program, as optimistix's solvers run it
    def transposed_linearization(c):
        y, lin = jax.linearize(heights, c)
        return jax.linear_transpose(lin, c)(2 * y)[0]

    grad = jax.jit(jax.grad(loss))
    cs = jnp.stack([x["c"], x["c"] + 0.05])
    gv = jax.jit(jax.vmap(jax.grad(loss)))(cs)
    for i in range(2):
        np.testing.assert_allclose(gv[i], grad(cs[i]), rtol=1e-12, atol=1e-14)
    ct = transposed_linearization(x["c"])
    np.testing.assert_allclose(ct, grad(x["c"]), rtol=1e-12, atol=1e-14)


def _grad_temp_bytes(n, steps, wrt_coupling=False):
    """XLA's temporary buffer size (bytes) of the compiled gradient of a loss of `steps`
    updates on `n²` float32 water (from the initial height, or from `k` as well)."""
    h = jnp.zeros((n, n), jnp.float32)
    drops = Drops([[0.1, 0.2]], 0.3, 0.1, [5])

    def loss(h, k):
        s = jc.simulate(jc.WaterState(h, h), jc.WaterParams(k, 0.995), steps, drops=drops)
        return jnp.sum(s.height**2)

    argnums = (0, 1) if wrt_coupling else 0
    lowered = jax.jit(jax.grad(loss, argnums)).lower(h, jnp.asarray(0.5, jnp.float32))
    return lowered.compile().memory_analysis().temp_size_in_bytes


def test_adjoint_memory_does_not_grow_with_steps():
    """Reverse-mode buffers: 1000× more updates (300 → 300 000) add less than one state (the
    adjoint stores no trajectory; what differs is the loop's block/tail layout), while the
    checkpointed path (taken for `k`) grows like `sqrt(steps)` states."""
    n = SMALL
    state_bytes = 2 * n * n * 4
    short, long = _grad_temp_bytes(n, 300), _grad_temp_bytes(n, 300_000)
    assert long < short + state_bytes
    assert short < 64 * state_bytes
    ck_short, ck_long = (_grad_temp_bytes(n, s, wrt_coupling=True) for s in (300, 300_000))
    assert ck_long > ck_short + 10 * state_bytes  # the measure can tell a stored trajectory


@pytest.mark.parametrize("radius", [0.05, 0.18, 0.6])
def test_drop_fields_over_windows_are_the_whole_grid_profiles(radius):
    """`drop_fields.drops_at` (each falling drop's profile evaluated over its `(N/4)²` window where
    every drop fits, else over the grid) equals the sum of the whole-grid `drop_profile`s of
    the drops falling at this step, float64 and float32: drops in the interior, on a sample,
    across an edge and a corner, one not falling; radii that fit and one that does not."""
    from jaxcaustics import drop_fields, water

    n, t = 64, 5
    h = 2.0 / n
    center = np.asarray([[0.1, -0.2], [-1.0 + 7.5 * h, 0.3], [0.97, 0.0], [-0.99, 0.98], [0.4, 0.4]])
    when = jnp.asarray([t, t, t, t, t + 1], jnp.int32)
    r = np.full((5,), radius)
    r[0] = 0.05
    s = np.asarray([0.03, -0.02, 0.05, 0.01, 0.04])
    for dtype, ulp in ((jnp.float64, 1e-16), (jnp.float32, 1e-7)):
        got = jax.jit(lambda c, r, s: drop_fields.drops_at(n, when, t, c, r, s, dtype))(
            *(jnp.asarray(a, dtype) for a in (center, r, s)))
        want = sum(water.drop_profile(n, center[m], r[m], s[m], dtype) for m in range(4))
        assert float(jnp.max(jnp.abs(want))) > 0.009
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=4 * ulp * 0.05)
        # exactly zero wherever no falling drop's disk reaches
        np.testing.assert_array_equal(np.asarray(got)[np.asarray(want) == 0], 0.0)


@pytest.mark.parametrize("radius", [0.05, 0.18, 0.6])
def test_drop_profile_pullback_in_closed_form(radius):
    """`drop_fields.drops_pullback` (the adjoint's read-out where drops fell) equals JAX's pullback
    of the profiles, float64: drops in the interior, on a sample, across an edge and a corner,
    not falling at this step; radii whose drops fit the `(N/4)²` windows (0.05, 0.18 at 64²)
    and one that does not (0.6: the whole-grid branch)."""
    from jaxcaustics import drop_fields

    n, t = 64, 5
    h = 2.0 / n
    center = jnp.asarray([[0.1, -0.2], [-1.0 + 7.5 * h, 0.3], [0.97, 0.0], [-0.99, 0.98], [0.4, 0.4]])
    when = jnp.asarray([t, t, t, t, t + 1], jnp.int32)
    r = jnp.full((5,), radius).at[0].set(0.05)
    s = jnp.asarray([0.03, -0.02, 0.05, 0.01, 0.04])
    ct = jax.random.normal(jax.random.key(1), (n, n), jnp.float64)
    want = jax.vjp(lambda c, r, s: drop_fields.drops_at(n, when, t, c, r, s, jnp.float64), center, r, s)[1](ct)
    got = jax.jit(lambda c, r, s, g: drop_fields.drops_pullback(n, when, t, c, r, s, g, jnp.float64))(center, r, s, ct)
    for name, a, b in zip(("center", "radius", "strength"), got, want):
        scale = float(jnp.max(jnp.abs(b)))
        assert scale > 0, name
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * scale, err_msg=name)
        np.testing.assert_array_equal(np.asarray(a)[4], 0.0)  # the drop not falling at t
