"""inverse: drop recovery, gradients through the pipeline, bad targets, the fit command."""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import inverse as inv
import jaxcaustics as jc
from helpers import check_grads64
from inverse.bench import recovery
from inverse.model import render_drops

N, STEPS = 32, 15
ONE = np.array([[0.2, -0.15, 0.12, 0.03]])
TWO = np.array([[0.3, -0.3, 0.12, 0.03], [-0.35, 0.3, 0.1, -0.025]])
FAST = dict(starts=1, schedule=((N, 0.0),), max_steps=60)
# One compiled program per (solver, drop count): the fits below share them (and
# test_inverse_drops.py's unreachable target shares the one-drop Levenberg–Marquardt one).


def _perturbed(theta):
    t = theta.copy()
    t[:, :2] += np.array([0.04, -0.03])
    t[:, 2] *= 1.15
    t[:, 3] *= 0.85
    return t


@pytest.mark.parametrize("solver", ["gauss-newton", "levenberg-marquardt", "bfgs"])
def test_recovers_one_drop(solver):
    target = inv.synthetic_target(ONE, N, STEPS)
    fit = inv.fit_drops(target, 1, steps=STEPS, init=_perturbed(ONE), solver=solver, **FAST)
    center_err, strength_err = recovery(ONE, fit.theta)
    assert center_err < 0.02 and strength_err < 0.05, fit.theta
    assert fit.ssim > 0.99 and fit.caustic_error < 0.05
    assert fit.result in ("successful", "max_steps_reached")
    assert np.all(np.isfinite(fit.history)) and fit.history[-1] < fit.history[0]
    assert fit.iterations > 0 and fit.wall_time > 0


def test_recovers_two_drops_from_matched_filter_start():
    target = inv.synthetic_target(TWO, N, STEPS)
    fit = inv.fit_drops(target, 2, steps=STEPS, starts=2, max_steps=60, init="matched")
    center_err, strength_err = recovery(TWO, fit.theta)
    assert center_err < 0.02 and strength_err < 0.05, fit.theta
    assert fit.ssim > 0.99
    # The last stage stops, converged, at a caustic error of CONVERGED_ERROR (2 %): the
    # image is within that of the target, not necessarily every pixel within 0.02.
    assert fit.caustic_error <= inv.drops.CONVERGED_ERROR, fit.caustic_error
    # the second start runs only when the first misses (COARSE_ACCEPT)
    assert len(fit.stage_ends) == 2 and fit.start_losses.shape in ((1,), (2,))


def test_two_drops_from_perturbed_start():
    # Undamped Gauss-Newton overshoots from this start (a drop runs to the bounds): LM's damping.
    target = inv.synthetic_target(TWO, N, STEPS)
    fit = inv.fit_drops(target, 2, steps=STEPS, init=_perturbed(TWO), **FAST)
    center_err, strength_err = recovery(TWO, fit.theta)
    assert center_err < 0.02 and strength_err < 0.05, fit.theta


def test_loss_gradient_through_simulate_and_caustics():
    assert jnp.zeros(()).dtype == jnp.float64
    n, steps = 16, 8
    target = jnp.asarray(inv.synthetic_target(ONE, n, steps))
    water, optics = jc.WaterParams(), inv.Optics()

    @jax.jit
    def f(theta):
        img = render_drops(theta, n, steps, water, optics, n)
        return inv.loss(img, target)

    theta = jnp.asarray([[0.23, -0.11, 0.2, 0.03]])
    check_grads64(f, (theta,), order=1, modes=("rev",))


def test_fall_time_relaxation_is_continuous_and_differentiable():
    n, steps = 16, 8
    water, optics = jc.WaterParams(), inv.Optics()
    f = jax.jit(lambda th: render_drops(th, n, steps, water, optics, n))
    at = lambda tau: f(jnp.asarray([[0.1, 0.0, 0.2, 0.03, tau]]))  # noqa: E731
    # integer fall times agree with the Drops schedule, and the relaxation is continuous
    exact = inv.synthetic_target(jc.Drops([[0.1, 0.0]], 0.2, 0.03, [3]), n, steps)
    np.testing.assert_allclose(at(3.0), exact, atol=1e-9)
    np.testing.assert_allclose(at(3.0 - 1e-7), at(3.0), atol=1e-5)
    g = jax.grad(lambda t: jnp.sum(at(t) ** 2))(2.5)
    assert np.isfinite(g) and g != 0


def test_constant_target_is_flat_water():
    fit = inv.fit_drops(np.ones((N, N)), 1, steps=STEPS, solver="gauss-newton", **FAST)
    assert np.all(np.isfinite(fit.theta)) and np.isfinite(fit.loss) and fit.loss < 1e-6
    assert abs(fit.theta[0, 3]) < 1e-3 and np.isfinite(fit.ssim) and np.isfinite(fit.psnr)
    # a flat target has no caustic modulation: the caustic error is undefined (NaN, null in JSON)
    assert np.isnan(fit.caustic_error) and fit.to_json()["caustic_error"] is None


def test_one_caustic_error():
    """inverse uses the library's definition (with its shape check), not a copy."""
    assert inv.caustic_error is jc.metrics.caustic_error
    a, b = np.full((4, 4), 1.5), np.array([[1.0, 2.0], [0.5, 1.5]]).repeat(2, 0).repeat(2, 1)
    want = np.linalg.norm(a - b) / np.linalg.norm(b - 1)
    np.testing.assert_allclose(float(inv.caustic_error(a, b)), want, rtol=1e-12)


def test_zero_drops_is_well_defined():
    target = inv.synthetic_target(ONE, N, STEPS)
    fit = inv.fit_drops(target, 0, steps=STEPS)
    assert fit.theta.shape == (0, 5) and fit.iterations == 0 and np.isfinite(fit.loss)
    assert fit.loss == pytest.approx(np.mean((target / target.mean() - 1) ** 2))


@pytest.mark.parametrize(
    "target, match",
    [
        (np.ones((16, 20)), "square"),
        (np.ones(16), "shape"),
        (np.ones((16, 16, 2)), "channels"),
        (np.where(np.eye(16) > 0, np.nan, 1.0), "finite"),
        (-np.ones((16, 16)), "non-negative"),
        (np.zeros((16, 16)), "positive mean"),
    ],
)
def test_bad_targets_raise_naming_the_argument(target, match):
    with pytest.raises(ValueError, match=match) as e:
        inv.fit_drops(target, 1, steps=5)
    assert "target" in str(e.value)
    with pytest.raises(ValueError, match=match):
        inv.fit_heightfield(target)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_drops=-1), "n_drops"),
        (dict(steps=-1), "steps"),
        (dict(solver="newton"), "solver"),
        (dict(starts=0), "starts"),
        (dict(init=np.zeros((2, 4))), "init"),
        (dict(init=np.array([[0.0, 0.0, 0.1, 0.5]])), "strength"),
    ],
)
def test_bad_arguments_raise(kwargs, match):
    args = dict(n_drops=1, steps=5) | kwargs
    with pytest.raises((ValueError, TypeError), match=match):
        inv.fit_drops(np.ones((16, 16)), args.pop("n_drops"), **args)


def test_targets_luminance_resample_and_normalise():
    rgb = np.zeros((64, 64, 3))
    rgb[..., 1] = 1.0
    rgb[:32] *= 3.0
    t = inv.prepare_target(rgb, 32)
    assert t.shape == (32, 32) and t.mean() == pytest.approx(1.0)
    assert t[:16].mean() == pytest.approx(3 * t[16:].mean())
    logo = inv.logo_target(32)
    assert logo.shape == (32, 32) and logo.mean() == pytest.approx(1.0) and logo.min() > 0


def test_bounds_reparameterisation_round_trip():
    b = inv.Bounds()
    theta = jnp.asarray([[0.3, -0.5, 0.1, -0.02, 4.5]])
    back = inv.constrain(inv.unconstrain(theta, b, 10), b, 10)
    np.testing.assert_allclose(back, theta, rtol=1e-9, atol=1e-12)
    wild = inv.constrain(jnp.asarray([[40.0, -40.0, 50.0, -50.0, 30.0]]), b, 10)
    assert np.all(np.abs(wild[:, :2]) <= b.center)
    tol = 1e-12
    assert b.radius[0] - tol <= wild[0, 2] <= b.radius[1] + tol
    assert b.strength[0] - tol <= wild[0, 3] <= b.strength[1] + tol
    assert 0 <= wild[0, 4] <= 9 + tol
    # the host (numpy, float64) versions the fit's host code uses agree, batched too
    from inverse.params import host_constrain, host_unconstrain

    z = np.random.default_rng(1).normal(0, 3, (3, 2, 5))
    ref = np.stack([np.asarray(inv.constrain(jnp.asarray(zi), b, 10)) for zi in z])
    np.testing.assert_allclose(host_constrain(z, b, 10), ref, rtol=1e-9, atol=1e-12)
    t = host_constrain(z, b, 10)
    ref = np.stack([np.asarray(inv.unconstrain(jnp.asarray(ti), b, 10)) for ti in t])
    np.testing.assert_allclose(host_unconstrain(t, b, 10), ref, rtol=1e-9, atol=1e-9)


def test_fit_heightfield_logo_improves():
    fit = inv.fit_heightfield(inv.logo_target(32), sizes=(16, 32), iterations=40, method="adam",
                              init=None)
    assert fit.height.shape == (32, 32) and np.all(np.abs(fit.height) < 0.3)
    assert np.all(np.isfinite(fit.history)) and fit.history[-1] < 0.5 * fit.history[0]
    assert fit.iterations == 80 and len(fit.seconds_per_iteration) == 2 and fit.ssim > 0.3
    assert np.abs(fit.height).max() > 1e-3  # it moved off flat water


# The fit command's JSON and plot: tests/test_inverse_drops.py::test_cli_round_trip_on_a_small_pool


def test_cli_fit_bad_input_exits_2_before_work(tmp_path, capsys):
    from jaxcaustics import cli

    bad = tmp_path / "bad.png"
    jc.write_image(bad, np.zeros((16, 16)))
    assert cli.main(["fit", str(bad), "--out", str(tmp_path / "f.json")]) == 2
    assert "positive mean" in capsys.readouterr().err
    assert cli.main(["fit", str(tmp_path / "missing.png"), "--out", str(tmp_path / "f.json")]) == 2
    assert cli.main(["fit", str(bad), "--out", str(tmp_path / "f.txt")]) == 2
    assert not list(tmp_path.glob("*.json"))


def test_jaxcaustics_does_not_import_inverse():
    code = "import sys, jaxcaustics, jaxcaustics.cli; print('inverse' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "False", r.stderr


def test_programs_store_and_reload_exported_artefacts(tmp_path, monkeypatch):
    # inverse._programs without JAX's persistent cache (the suite leaves it off): the folder
    # patched in; a first call exports and writes the artefact, a fresh program (a second
    # run) reads it back, the results agree with plain jit; new static arguments, new file
    import equinox as eqx

    from inverse import _programs

    monkeypatch.setattr(_programs, "_folder", lambda: tmp_path)

    def fn(x, k, scale):
        q, r = jnp.linalg.qr(x)  # LAPACK custom calls, as lineax's QR in the stage solves
        return jnp.sum(r) * scale + k, q

    x = jnp.asarray(np.random.default_rng(0).normal(size=(6, 3)), jnp.float32)
    first = _programs.program("t", fn)(x, 2, jnp.float32(1.5))
    files = list(tmp_path.glob("t-*.bin"))
    assert len(files) == 1
    again = _programs.program("t", fn)
    monkeypatch.setattr(_programs, "_export", lambda *a: pytest.fail("exported again"))
    second = again(x, 2, jnp.float32(1.5))
    ref = eqx.filter_jit(fn)(x, 2, jnp.float32(1.5))
    for a, b, c in zip(first, second, ref):
        np.testing.assert_allclose(a, c, rtol=1e-6)
        np.testing.assert_array_equal(a, b)
    monkeypatch.undo()
    monkeypatch.setattr(_programs, "_folder", lambda: tmp_path)
    _programs.program("t", fn)(x, 3, jnp.float32(1.5))  # a static argument changed
    assert len(list(tmp_path.glob("t-*.bin"))) == 2
