"""Every bad input to water, grid, scenes, metrics and inverse is refused up front with a
`TypeError`/`ValueError` whose message names the argument (and the bound)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import inverse as inv
import jaxcaustics as jc
from helpers import TINY, count_traces
from inverse.model import drop_heights
from jaxcaustics import metrics
from jaxcaustics.drops import default_drops
from jaxcaustics.water import Drops, WaterParams, WaterState

WP = WaterParams.from_physical
S = lambda: jc.rest_state(TINY, jnp.float64)  # noqa: E731
Z = lambda *shape: np.zeros(shape)  # noqa: E731
T = np.ones((16, 16))  # a (flat) target
ONE = np.array([[0.2, -0.15, 0.12, 0.03]])


def _state(h, v=None):
    h = jnp.asarray(h, jnp.float64)
    return WaterState(h, jnp.zeros_like(h) if v is None else jnp.asarray(v, jnp.float64))


def fit(**kw):
    args = dict(n_drops=1, steps=5) | kw
    return inv.fit_drops(args.pop("target", T), args.pop("n_drops"), **args)


CASES = [
    # --- WaterParams and from_physical
    ("params-str", lambda: WaterParams("abc"), TypeError, "coupling"),
    ("params-none", lambda: WaterParams(None), TypeError, "coupling"),
    ("params-vector", lambda: WaterParams([0.5, 0.4]), ValueError, "coupling must have shape ()"),
    ("params-att-str", lambda: WaterParams(0.5, "x"), TypeError, "attenuation"),
    ("params-att-range", lambda: WaterParams(0.5, 1.5), ValueError, "attenuation must lie in [0, 1]"),
    ("params-unstable", lambda: WaterParams(0.9, 1.0), ValueError, "stability bound"),
    ("params-nan", lambda: WaterParams(float("nan")), ValueError, "coupling must be finite"),
    ("params-boundary", lambda: WaterParams(0.5, 0.99, "mirror"), ValueError, "boundary must be one of"),
    ("params-boundary-type", lambda: WaterParams(0.5, 0.99, 3), TypeError, "boundary"),
    ("phys-n-float", lambda: WP(2.5), TypeError, "n must be an integer"),
    ("phys-n-small", lambda: WP(1), ValueError, "n must be an integer >= 2"),
    ("phys-speed-str", lambda: WP(16, wave_speed="1"), TypeError, "wave_speed"),
    ("phys-speed-neg", lambda: WP(16, wave_speed=-1.0), ValueError, "wave_speed must be > 0"),
    ("phys-dt-zero", lambda: WP(16, time_step=0.0), ValueError, "time_step must be > 0"),
    ("phys-damping-neg", lambda: WP(16, damping_rate=-1.0), ValueError, "damping_rate must be >= 0"),
    ("phys-damping-nan", lambda: WP(16, damping_rate=float("nan")), ValueError, "damping_rate"),
    ("phys-damping-inf", lambda: WP(16, damping_rate=float("inf")), ValueError, "damping_rate"),
    ("phys-boundary", lambda: WP(16, boundary="wrap"), ValueError, "boundary must be one of"),
    ("phys-unstable", lambda: WP(64, time_step=0.1), ValueError, "stability bound"),
    # --- states
    ("rest-none", lambda: jc.rest_state(None), TypeError, "n must be an integer"),
    ("rest-float", lambda: jc.rest_state(2.5), TypeError, "n must be an integer"),
    ("rest-list", lambda: jc.rest_state([32]), TypeError, "n must be an integer"),
    ("rest-bool", lambda: jc.rest_state(True), TypeError, "n must be an integer"),
    ("rest-str", lambda: jc.rest_state("8"), TypeError, "n must be an integer"),
    ("rest-small", lambda: jc.rest_state(1), ValueError, "n must be an integer >= 2"),
    ("rest-huge", lambda: jc.rest_state(10**6), ValueError, "n must be an integer <= 16384"),
    ("rest-int-dtype", lambda: jc.rest_state(8, jnp.int32), TypeError, "dtype must be a floating"),
    ("state-str", lambda: WaterState("abc", Z(8, 8)), TypeError, "height"),
    ("state-none-velocity", lambda: WaterState(Z(8, 8), None), TypeError, "velocity"),
    ("state-complex", lambda: WaterState(Z(8, 8) + 1j, Z(8, 8)), TypeError, "height must be real"),
    ("state-mismatch", lambda: WaterState(Z(8, 8), Z(9, 9)), ValueError, "same shape"),
    ("step-not-state", lambda: jc.step({"height": Z(8, 8)}), TypeError, "state must be a WaterState"),
    ("step-params-dict", lambda: jc.step(S(), {"coupling": 0.5}), TypeError, "params must be a WaterParams"),
    ("step-overflow", lambda: jc.step(_state(np.full((8, 8), 1e38))), ValueError, "state.height must satisfy"),
    ("energy-params", lambda: jc.energy(S(), "paper"), TypeError, "params"),
    ("energy-not-state", lambda: jc.energy(Z(8, 8)), TypeError, "state"),
    # --- simulate
    ("steps-neg", lambda: jc.simulate(S(), None, -1), ValueError, "steps must be an integer >= 0"),
    ("steps-float", lambda: jc.simulate(S(), None, 2.5), TypeError, "steps"),
    ("steps-none", lambda: jc.simulate(S(), None, None), TypeError, "steps"),
    ("steps-str", lambda: jc.simulate(S(), None, "3"), TypeError, "steps"),
    ("steps-bool", lambda: jc.simulate(S(), None, True), TypeError, "steps"),
    ("steps-inf", lambda: jc.simulate(S(), None, float("inf")), TypeError, "steps"),
    ("save-zero", lambda: jc.simulate(S(), None, 4, save_every=0), ValueError, "save_every must be an integer >= 1"),
    ("save-float", lambda: jc.simulate(S(), None, 4, save_every=1.5), TypeError, "save_every"),
    ("save-str", lambda: jc.simulate(S(), None, 4, save_every="2"), TypeError, "save_every"),
    ("start-str", lambda: jc.simulate(S(), None, 4, start="3"), TypeError, "start"),
    ("start-float", lambda: jc.simulate(S(), None, 4, start=2.5), TypeError, "start"),
    ("start-float-array", lambda: jc.simulate(S(), None, 4, start=jnp.asarray(1.0)), TypeError, "start"),
    ("start-neg", lambda: jc.simulate(S(), None, 4, start=-1), ValueError, "start must be a scalar integer >= 0"),
    ("start-vector", lambda: jc.simulate(S(), None, 4, start=np.array([1, 2])), ValueError, "start"),
    ("simulate-not-state", lambda: jc.simulate("water", None, 4), TypeError, "state must be a WaterState"),
    ("simulate-drops-list", lambda: jc.simulate(S(), None, 2, drops=[(0.0, 0.0)]), TypeError, "drops must be a Drops"),
    # --- laplacian
    ("laplacian-wrap", lambda: jc.laplacian(Z(8, 8), "wrap"), ValueError, "boundary must be one of"),
    ("laplacian-nonstr", lambda: jc.laplacian(Z(8, 8), None), TypeError, "boundary"),
    ("laplacian-str", lambda: jc.laplacian("h"), TypeError, "h must be"),
    ("laplacian-1d", lambda: jc.laplacian(Z(8)), ValueError, "h must have 2 dimension"),
    # --- add_drop, drop_profile
    ("drop-center-3", lambda: jc.add_drop(S(), Z(3), 0.1, 0.1), ValueError, "center must have shape (2,)"),
    ("drop-center-nan", lambda: jc.add_drop(S(), (np.nan, 0.0), 0.1, 0.1), ValueError, "center must be finite"),
    ("drop-center-str", lambda: jc.add_drop(S(), "ab", 0.1, 0.1), TypeError, "center"),
    ("drop-radius-zero", lambda: jc.add_drop(S(), (0.0, 0.0), 0.0, 0.1), ValueError, "radius must be > 0"),
    ("drop-radius-neg", lambda: jc.add_drop(S(), (0.0, 0.0), -0.1, 0.1), ValueError, "radius must be > 0"),
    ("drop-radius-nan", lambda: jc.add_drop(S(), (0.0, 0.0), np.nan, 0.1), ValueError, "radius must be finite"),
    ("drop-radius-none", lambda: jc.add_drop(S(), (0.0, 0.0), None, 0.1), TypeError, "radius"),
    ("drop-radius-vector", lambda: jc.add_drop(S(), (0.0, 0.0), [0.1, 0.2], 0.1), ValueError, "radius must have shape ()"),
    ("drop-strength-inf", lambda: jc.add_drop(S(), (0.0, 0.0), 0.1, np.inf), ValueError, "strength must be finite"),
    ("drop-not-state", lambda: jc.add_drop(Z(8, 8), (0.0, 0.0), 0.1, 0.1), TypeError, "state must be a WaterState"),
    ("profile-n-float", lambda: jc.drop_profile(2.5, (0.0, 0.0), 0.1, 0.1), TypeError, "n must be an integer"),
    ("profile-int-dtype", lambda: jc.drop_profile(8, (0.0, 0.0), 0.1, 0.1, jnp.int32), TypeError, "dtype"),
    # --- Drops
    ("drops-center-3", lambda: Drops([[0.0, 0.0, 0.0]], 0.1, 0.1), ValueError, "drops.center must have shape (M, 2)"),
    ("drops-center-none", lambda: Drops(None, 0.1, 0.1), TypeError, "drops.center"),
    ("drops-radius-shape", lambda: Drops(Z(2, 2), [0.1, 0.2, 0.3], 0.1), ValueError, "drops.radius must be a scalar or have shape (2,)"),
    ("drops-strength-shape", lambda: Drops(Z(1, 2), 0.1, [0.1, 0.2]), ValueError, "drops.strength must be a scalar or have shape (1,)"),
    ("drops-step-shape", lambda: Drops(Z(2, 2), 0.1, 0.1, [1, 2, 3]), ValueError, "drops.step must be a scalar or have shape (2,)"),
    ("drops-step-float", lambda: Drops(Z(1, 2), 0.1, 0.1, [1.5]), TypeError, "drops.step must be integers"),
    ("drops-step-str", lambda: Drops(Z(1, 2), 0.1, 0.1, "3"), TypeError, "drops.step"),
    ("drops-step-neg", lambda: Drops(Z(1, 2), 0.1, 0.1, [-1]), ValueError, "drops.step must be >= 0"),
    ("drops-radius-zero", lambda: Drops(Z(1, 2), [0.0], 0.1), ValueError, "drops.radius must be > 0"),
    ("drops-radius-nan", lambda: Drops(Z(1, 2), [np.nan], 0.1), ValueError, "drops.radius must be finite"),
    # --- grid, scenes, metrics
    ("spacing-float", lambda: jc.spacing(2.5), TypeError, "n must be an integer"),
    ("centers-str", lambda: jc.cell_centers("8"), TypeError, "n must be an integer"),
    ("mesh-zero", lambda: jc.mesh(0), ValueError, "n must be an integer >= 1"),
    ("scene-count-neg", lambda: default_drops(-1), ValueError, "count must be an integer >= 0"),
    ("scene-count-float", lambda: default_drops(2.5), TypeError, "count"),
    ("scene-seed-neg", lambda: default_drops(3, seed=-1), ValueError, "seed"),
    ("error-flat", lambda: metrics.caustic_error(np.ones((4, 4)) * 2, np.ones((4, 4))), ValueError, "flat"),
    ("error-shapes", lambda: metrics.caustic_error(Z(4, 4), Z(4, 5)), ValueError, "same shape"),
    ("error-broadcast", lambda: metrics.caustic_error(Z(4, 4), Z(4)), ValueError, "same shape"),
    ("error-str", lambda: metrics.caustic_error("a", Z(4, 4)), TypeError, "a must be"),
    ("relative-shapes", lambda: metrics.relative_error(Z(4, 4), Z(1, 4)), ValueError, "same shape"),
    ("down-factor-float", lambda: metrics.box_downsample(Z(4, 4), 2.5), TypeError, "factor"),
    ("down-factor-zero", lambda: metrics.box_downsample(Z(4, 4), 0), ValueError, "factor must be an integer >= 1"),
    # --- inverse: losses and the one caustic error
    ("loss-shapes", lambda: inv.loss(Z(4, 4), Z(4, 5)), ValueError, "image and target must have the same shape"),
    ("loss-broadcast", lambda: inv.loss(Z(4, 4), Z(1, 4)), ValueError, "same shape"),
    ("residual-shapes", lambda: inv.residual(Z(4, 4), Z(8, 8)), ValueError, "same shape"),
    ("loss-bool", lambda: inv.loss(Z(4, 4), Z(4, 4), brightness_independent="no"), TypeError, "brightness_independent"),
    ("inv-error-shapes", lambda: inv.caustic_error(Z(4, 4), Z(4, 5)), ValueError, "same shape"),
    ("ssim-shapes", lambda: inv.ssim_psnr(Z(8, 8), Z(8, 9)), ValueError, "same shape"),
    # --- inverse: targets, Bounds, Optics, params
    ("logo-bg-high", lambda: inv.logo_target(16, background=1.5), ValueError, "background must be <= 1"),
    ("logo-bg-neg", lambda: inv.logo_target(16, background=-0.1), ValueError, "background must be >= 0"),
    ("logo-bg-nan", lambda: inv.logo_target(16, background=float("nan")), ValueError, "background must be finite"),
    ("logo-bg-str", lambda: inv.logo_target(16, background="0.3"), TypeError, "background"),
    ("logo-res-float", lambda: inv.logo_target(16.5), TypeError, "resolution"),
    ("logo-res-small", lambda: inv.logo_target(2), ValueError, "resolution must be an integer >= 4"),
    ("synthetic-steps", lambda: inv.synthetic_target(ONE, 16, -1), ValueError, "steps"),
    ("synthetic-n", lambda: inv.synthetic_target(ONE, 16.0, 4), TypeError, "n must be an integer"),
    ("bounds-center-inf", lambda: inv.Bounds(center=float("inf")), ValueError, "bounds.center must be finite"),
    ("bounds-center-range", lambda: inv.Bounds(center=1.5), ValueError, "bounds.center must lie in (0, 1]"),
    ("bounds-radius-inf", lambda: inv.Bounds(radius=(0.03, float("inf"))), ValueError, "bounds.radius must be finite"),
    ("bounds-strength-inf", lambda: inv.Bounds(strength=(-float("inf"), 0.1)), ValueError, "bounds.strength must be finite"),
    ("bounds-radius-order", lambda: inv.Bounds(radius=(0.3, 0.03)), ValueError, "bounds.radius must be (lo, hi)"),
    ("bounds-radius-shape", lambda: inv.Bounds(radius=(0.1,)), ValueError, "bounds.radius must have shape (2,)"),
    ("bounds-center-str", lambda: inv.Bounds(center="a"), TypeError, "bounds.center"),
    ("optics-depth-str", lambda: inv.Optics(depth="1"), TypeError, "optics.depth"),
    ("optics-depth-neg", lambda: inv.Optics(depth=-1.0), ValueError, "optics.depth must be > 0"),
    ("optics-fresnel-str", lambda: inv.Optics(fresnel="no"), TypeError, "optics.fresnel"),
    ("optics-light-2", lambda: inv.Optics(light_dir=(0.0, -1.0)), ValueError, "optics.light_dir must have shape (3,)"),
    ("constrain-z-shape", lambda: inv.constrain(Z(2, 3), inv.Bounds(), 5), ValueError, "z must have shape (M, 4) or (M, 5)"),
    ("constrain-bounds", lambda: inv.constrain(Z(2, 4), "bounds", 5), TypeError, "bounds must be an inverse.Bounds"),
    ("constrain-steps", lambda: inv.constrain(Z(2, 4), inv.Bounds(), 2.5), TypeError, "steps"),
    ("unconstrain-theta", lambda: inv.unconstrain(Z(4), inv.Bounds(), 5), ValueError, "theta must have 2 dimension"),
    ("heights-theta", lambda: drop_heights(Z(1, 3), 8, 2), ValueError, "theta must have shape (M, 4) or (M, 5)"),
    ("heights-n", lambda: drop_heights(Z(1, 4), 2.5, 2), TypeError, "n must be an integer"),
    ("heights-water", lambda: drop_heights(Z(1, 4), 8, 2, "paper"), TypeError, "water must be a WaterParams"),
    ("synthetic-water", lambda: inv.synthetic_target(ONE, 16, 4, water="paper"), TypeError, "water must be a WaterParams"),
    ("synthetic-optics", lambda: inv.synthetic_target(ONE, 16, 4, optics=1.0), TypeError, "optics must be an inverse.Optics"),
    # --- fit_drops (all before any compile)
    ("fit-schedule-empty", lambda: fit(schedule=()), ValueError, "schedule must have at least one"),
    ("fit-schedule-str", lambda: fit(schedule="fine"), TypeError, "schedule"),
    ("fit-schedule-int", lambda: fit(schedule=16), TypeError, "schedule"),
    ("fit-schedule-pair", lambda: fit(schedule=((16,),)), ValueError, "schedule[0] must be a (resolution, sigma[, factor]) tuple"),
    ("fit-schedule-res", lambda: fit(schedule=((16.5, 0.0),)), TypeError, "schedule[0] resolution"),
    ("fit-schedule-small", lambda: fit(schedule=((2, 0.0), (16, 0.0))), ValueError, "schedule[0] resolution must be an integer >= 4"),
    ("fit-schedule-sigma", lambda: fit(schedule=((16, -1.0),)), ValueError, "schedule[0] sigma must be >= 0"),
    ("fit-schedule-sigma-nan", lambda: fit(schedule=((16, float("nan")),)), ValueError, "schedule[0] sigma must be finite"),
    ("fit-schedule-last", lambda: fit(schedule=((8, 0.0),)), ValueError, "last schedule stage"),
    ("fit-callback", lambda: fit(callback=3), TypeError, "callback must be callable"),
    ("fit-rtol-zero", lambda: fit(rtol=0.0), ValueError, "rtol must be > 0"),
    ("fit-rtol-neg", lambda: fit(rtol=-1e-4), ValueError, "rtol must be > 0"),
    ("fit-rtol-nan", lambda: fit(rtol=float("nan")), ValueError, "rtol must be finite"),
    ("fit-atol-zero", lambda: fit(atol=0.0), ValueError, "atol must be > 0"),
    ("fit-atol-str", lambda: fit(atol="1e-6"), TypeError, "atol"),
    ("fit-n-drops-neg", lambda: fit(n_drops=-1), ValueError, "n_drops must be an integer >= 0"),
    ("fit-n-drops-float", lambda: fit(n_drops=1.5), TypeError, "n_drops"),
    ("fit-steps-neg", lambda: fit(steps=-1), ValueError, "steps must be an integer >= 0"),
    ("fit-starts-zero", lambda: fit(starts=0), ValueError, "starts must be an integer >= 1"),
    ("fit-starts-bool", lambda: fit(starts=True), TypeError, "starts"),
    ("fit-max-steps-zero", lambda: fit(max_steps=0), ValueError, "max_steps must be an integer >= 1"),
    ("fit-size-small", lambda: fit(size=2), ValueError, "size must be an integer >= 4"),
    ("fit-seed-neg", lambda: fit(seed=-1), ValueError, "seed"),
    ("fit-solver", lambda: fit(solver="newton"), ValueError, "solver must be one of"),
    ("fit-solver-type", lambda: fit(solver=3), TypeError, "solver"),
    ("fit-init", lambda: fit(init="magic"), ValueError, "init must be"),
    ("fit-fit-time", lambda: fit(fit_time="yes"), TypeError, "fit_time"),
    ("fit-water", lambda: fit(water="paper"), TypeError, "water"),
    ("fit-bounds", lambda: fit(bounds=(0.9,)), TypeError, "bounds"),
    ("fit-target-shape", lambda: fit(target=np.ones((16, 20))), ValueError, "target"),
    # --- fit_heightfield
    ("hf-callback", lambda: inv.fit_heightfield(T, callback="print"), TypeError, "callback must be callable"),
    ("hf-iterations", lambda: inv.fit_heightfield(T, iterations=0), ValueError, "iterations must be an integer >= 1"),
    ("hf-iterations-float", lambda: inv.fit_heightfield(T, iterations=2.5), TypeError, "iterations"),
    ("hf-sizes", lambda: inv.fit_heightfield(T, sizes=(2, 16)), ValueError, "sizes[0] must be an integer >= 4"),
    ("hf-sizes-end", lambda: inv.fit_heightfield(T, sizes=(8,)), ValueError, "sizes must be grid sizes"),
    ("hf-bound", lambda: inv.fit_heightfield(T, height_bound=0.0), ValueError, "height_bound must be > 0"),
    ("hf-bound-inf", lambda: inv.fit_heightfield(T, height_bound=float("inf")), ValueError, "height_bound must be finite"),
    ("hf-smooth", lambda: inv.fit_heightfield(T, smoothness=float("nan")), ValueError, "smoothness must be finite"),
    ("hf-lr", lambda: inv.fit_heightfield(T, learning_rate=-1.0), ValueError, "learning_rate must be > 0"),
    ("hf-optics", lambda: inv.fit_heightfield(T, optics="sun"), TypeError, "optics"),
]


@pytest.mark.parametrize("call, error, message", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_bad_input_is_refused_naming_the_argument(call, error, message):
    with pytest.raises(error) as info:
        call()
    assert message in str(info.value)


@pytest.mark.parametrize("fn", ["step", "simulate", "add_drop", "energy"])
@pytest.mark.parametrize(
    "height,match",
    [
        (np.zeros((8, 9)), "state.height must be square"),
        (np.zeros((8,)), "state.height must be a 2-D"),
        (np.zeros((2, 8, 8)), "state.height must be a 2-D"),
        (np.where(np.eye(8) > 0, np.nan, 0.0), "state.height must be finite"),
        (np.where(np.eye(8) > 0, np.inf, 0.0), "state.height must be finite"),
        (np.full((8, 8), -1e38), "state.height must satisfy |state.height| <= 1e+12"),
    ],
)
def test_bad_state_refused_by_every_entry_point(fn, height, match):
    s = _state(height)
    calls = {
        "step": lambda: jc.step(s),
        "simulate": lambda: jc.simulate(s, WaterParams(), 3),
        "add_drop": lambda: jc.add_drop(s, jnp.zeros(2), 0.1, 0.1),
        "energy": lambda: jc.energy(s),
    }
    with pytest.raises(ValueError) as info:
        calls[fn]()
    assert match in str(info.value)


def test_bad_velocity_refused():
    v = np.zeros((8, 8))
    v[2, 3] = np.nan
    with pytest.raises(ValueError, match=r"state\.velocity must be finite"):
        jc.step(_state(np.zeros((8, 8)), v))


def test_callback_refused_before_compiling():
    """A bad callback (and a bad schedule) raises before anything is traced or compiled."""
    with count_traces() as traces:
        with pytest.raises(TypeError, match="callback"):
            inv.fit_drops(T, 1, steps=3, callback="print")
        with pytest.raises(TypeError, match="callback"):
            inv.fit_heightfield(T, callback=42)
        with pytest.raises(ValueError, match="schedule"):
            inv.fit_drops(T, 1, steps=3, schedule=())
    assert traces == []


def test_integer_heights_are_converted_not_frozen():
    """Integer-dtype heights used to round every velocity to 0 (the water froze)."""
    h = np.zeros((TINY, TINY), np.int32)
    h[4, 4] = 1
    s = WaterState(h, np.zeros_like(h))
    assert jnp.issubdtype(s.height.dtype, jnp.floating) and s.velocity.dtype == s.height.dtype
    out = jc.step(s)
    assert float(jnp.abs(out.velocity).max()) > 0.1  # the peak moves: 2·(0 − 1)·0.995
    np.testing.assert_allclose(float(out.height[4, 4]), 1 - 2 * 0.995, rtol=1e-6)


# --------------------------------------------------------------------------------------------
# The helpers themselves (jaxcaustics._checks)


def test_check_int_accepts_integers_only():
    from jaxcaustics._checks import check_int

    assert check_int("n", np.int64(5)) == 5 and check_int("n", np.array(3)) == 3
    assert check_int("n", jnp.asarray(4), minimum=4, maximum=4) == 4
    for bad in (True, np.bool_(False), 2.0, 2.5, np.float64(2), [3], "3", None, 1j):
        with pytest.raises(TypeError, match="n must be an integer"):
            check_int("n", bad)
    with pytest.raises(ValueError, match="n must be an integer <= 7, got 8"):
        check_int("n", 8, maximum=7)


def test_check_bool_and_choice_refuse_lookalikes():
    from jaxcaustics._checks import check_bool, check_choice

    assert check_bool("flag", np.bool_(True)) is True
    for bad in ("no", 0, 1, None):
        with pytest.raises(TypeError, match="flag must be True or False"):
            check_bool("flag", bad)
    assert check_choice("mode", "a", ("a", "b")) == "a"
    with pytest.raises(ValueError, match=r"mode must be one of \('a', 'b'\), got 'A'"):
        check_choice("mode", "A", ("a", "b"))
    with pytest.raises(TypeError, match="mode must be one of"):
        check_choice("mode", jnp.zeros(3), ("a", "b"))


def test_shape_checks_run_under_jit_value_checks_are_skipped():
    """Shapes are known while tracing: checked. Values are not: a traced negative radius is
    the caller's responsibility (documented in _checks)."""
    import jax

    s = jc.rest_state(TINY, jnp.float64)
    with pytest.raises(ValueError, match=r"center must have shape \(2,\)"):
        jax.jit(lambda c: jc.add_drop(s, c, 0.1, 0.1).height)(jnp.zeros(3))
    with pytest.raises(TypeError, match="start must be a scalar integer"):
        jax.jit(lambda t: jc.simulate(s, None, 2, start=t).height)(1.5)
    out = jax.jit(lambda r: jc.add_drop(s, (0.0, 0.0), r, 0.1).height)(-0.1)
    assert out.shape == (TINY, TINY)


def test_as_float_array_converts_traced_tuples_and_integers():
    import jax

    from jaxcaustics._checks import as_float_array

    f = jax.jit(lambda a, b: as_float_array("c", (a, b), shape=(2,)))
    np.testing.assert_array_equal(np.asarray(f(1.0, 2.0)), [1.0, 2.0])
    ints = as_float_array("h", np.arange(4, dtype=np.int32))
    assert jnp.issubdtype(ints.dtype, jnp.floating)
    with pytest.raises(ValueError, match=r"h must satisfy \|h\| <= 3.40282e\+38 \(the float32 range\)"):
        as_float_array("h", np.array([1e39]), dtype=jnp.float32)


@pytest.mark.parametrize("where", [0, 7, -1])
def test_as_float_array_value_checks_find_every_kind_of_bad_value(where):
    """The value checks read the extremes (NaN propagates through max and min): a NaN, an
    Inf, a too large value of either sign is found wherever it sits; with `finite=False` the
    bound applies to the finite values only; unsigned and boolean arrays pass."""
    from jaxcaustics._checks import as_float_array

    def with_value(v):
        a = np.zeros(16, np.float32)
        a[where] = v
        return a

    for v, count in ((np.nan, 1), (np.inf, 1), (-np.inf, 1)):
        with pytest.raises(ValueError, match=f"h must be finite, found {count} NaN/Inf values"):
            as_float_array("h", jnp.asarray(with_value(v)))
    for v in (5.0, -5.0):
        with pytest.raises(ValueError, match=r"h must satisfy \|h\| <= 4, got 5"):
            as_float_array("h", with_value(v), max_abs=4.0)
    ok = with_value(np.nan)
    ok[where - 1] = -3.0
    assert as_float_array("h", ok, finite=False, max_abs=4.0).shape == (16,)
    ok[where - 1] = -5.0
    with pytest.raises(ValueError, match=r"got 5"):
        as_float_array("h", ok, finite=False, max_abs=4.0)
    assert float(as_float_array("h", np.array([0, 200], np.uint8), max_abs=255.0)[1]) == 200.0
    assert float(as_float_array("h", np.array([True, False]), max_abs=1.0)[0]) == 1.0
