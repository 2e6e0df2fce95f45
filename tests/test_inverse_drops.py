"""Drop fits on pools with fall times: ring-detection starts, fall times, `--drops auto`,
honest success, the simulate → fit round trip on a small pool."""

from __future__ import annotations

import json

import numpy as np
import pytest

import inverse as inv
import jaxcaustics as jc
from inverse.bench import recovery
from inverse.init import space_time_drops
from inverse.rings import group_velocity, ring_drops, ring_radius

N, STEPS = 96, 60
POOL = jc.Drops([[-0.35, -0.2], [0.3, 0.3], [0.05, -0.5]], 0.12, 0.03, [0, 12, 25])


def _pool_target(drops=POOL, n=N, steps=STEPS):
    return inv.synthetic_target(drops, n, steps)


def _rows(drops):
    return np.column_stack([np.asarray(drops.center), np.asarray(drops.radius),
                            np.asarray(drops.strength), np.asarray(drops.step, np.float64)])


def _matched(true, fitted):
    """Fitted rows reordered to the true drops (optimal matching on the centres)."""
    from scipy.optimize import linear_sum_assignment

    d = np.linalg.norm(true[:, None, :2] - fitted[None, :, :2], axis=-1)
    i, j = linear_sum_assignment(d)
    return fitted[j[np.argsort(i)]]


def test_group_velocity_is_the_long_wave_speed_and_slows_for_short_waves():
    assert group_velocity(0.5, 1e-6) == pytest.approx(np.sqrt(0.5), rel=1e-9)
    assert group_velocity(0.5, 1.0) < group_velocity(0.5, 0.5) < np.sqrt(0.5)
    # the ring of one drop at the pool centre sits where ring_radius puts it
    n, steps, r = 128, 50, 0.1
    t = inv.synthetic_target(jc.Drops([[0.0, 0.0]], r, 0.03), n, steps)
    c = -1 + (np.arange(n) + 0.5) * 2 / n
    dist = np.hypot(*np.meshgrid(c, c))
    bright = dist[t > 1.3]
    assert abs(bright.max() - ring_radius(steps, 0.5, n, r)) < 0.04


def test_ring_detection_finds_centres_and_fall_times_of_a_three_drop_pool():
    target = _pool_target()
    true = _rows(POOL)
    # the circle Hough transform alone
    found = ring_drops(target / target.mean(), 3, STEPS, N, radius=0.12)
    got = _matched(true, np.column_stack([found[:, :2], np.zeros((3, 2)), found[:, 2]]))
    np.testing.assert_array_less(np.linalg.norm(got[:, :2] - true[:, :2], axis=1), 0.04)
    np.testing.assert_array_less(np.abs(got[:, 4] - true[:, 4]), 5.0)
    # the space-time matched filter (fit_drops' default start) on the fit's coarse stage:
    # centres, fall times and signs, one pick per drop
    rows = space_time_drops(target, 3, STEPS, N)
    assert rows.shape == (3, 6)
    got = _matched(true, rows[:, :5])
    np.testing.assert_array_less(np.linalg.norm(got[:, :2] - true[:, :2], axis=1), 0.04)
    np.testing.assert_array_less(np.abs(got[:, 4] - true[:, 4]), 5.0)
    assert np.all(got[:, 3] > 0)


def test_default_drops_fall_inside_the_run():
    from jaxcaustics.drops import default_drops

    assert np.asarray(default_drops(3, None, 200).step).tolist() == [0, 20, 45]
    assert np.asarray(default_drops(3, None, 90).step).tolist() == [0, 20, 45]
    assert np.asarray(default_drops(3, None, 40).step).tolist() == [0, 8, 20]
    for steps in (1, 2, 5, 17, 40, 89, 90, 120, 300):
        for seed in (None, 3):
            when = np.asarray(default_drops(5, seed, steps).step)
            assert when.min() >= 0 and when.max() < steps, (steps, seed, when)
            assert np.all(when <= steps // 2), (steps, seed, when)  # in the run's first half
    # every fixed drop reaches the water: the run's heights depend on each of them
    drops = default_drops(3, None, 10)
    h = jc.simulate(jc.rest_state(32), jc.WaterParams(), 10, drops=drops).height
    for k in range(3):
        keep = np.arange(3) != k
        fewer = jc.Drops(np.asarray(drops.center)[keep], np.asarray(drops.radius)[keep],
                         np.asarray(drops.strength)[keep], np.asarray(drops.step)[keep])
        h_k = jc.simulate(jc.rest_state(32), jc.WaterParams(), 10, drops=fewer).height
        assert np.abs(np.asarray(h) - np.asarray(h_k)).max() > 1e-4


SMALL_N, SMALL_STEPS = 64, 40  # the CLI round trip's pool: its compiled programs are shared


def _small_pool(count):
    from jaxcaustics.drops import default_drops

    return default_drops(count, None, SMALL_STEPS)  # falls at steps 0, 8 (, 20)


@pytest.fixture(scope="module")
def pool_png(tmp_path_factory):
    """`jaxcaustics simulate` of the small default pool: (floor caustics PNG, heights PNG)."""
    from jaxcaustics import cli

    folder = tmp_path_factory.mktemp("pool")
    floor, heights = folder / "floor.png", folder / "heights.png"
    assert cli.main(["simulate", "--size", str(SMALL_N), "--steps", str(SMALL_STEPS), "--drops",
                     "2", "--out", str(heights), "--caustics", str(floor), "--quiet"]) == 0
    return floor, heights


@pytest.fixture(scope="module")
def pool_fit(pool_png):
    """The default fit of the PNG (8-bit, clipped at 2: saturated folds) with 2 drops; the
    CLI round trip below runs the same fit through `jaxcaustics fit` (same programs)."""
    return inv.fit_drops(pool_png[0], 2, steps=SMALL_STEPS)


def test_fall_times_recovered(pool_fit):
    fit, true = pool_fit, _rows(_small_pool(2))
    got = _matched(true, fit.theta)
    assert fit.theta.shape == (2, 5) and fit.fall_time is not None
    np.testing.assert_array_less(np.abs(got[:, 4] - true[:, 4]), 3.0)
    center_err, strength_err = recovery(true, fit.theta)
    assert center_err < 0.02 and strength_err < 0.1, fit.theta
    assert fit.successful and fit.caustic_error < fit.success_error
    # fit_time=False pins every drop to step 0: (M, 4) rows, and even from the fitted centres,
    # radii and strengths it cannot match this pool
    pinned = inv.fit_drops(fit.target, 2, steps=SMALL_STEPS, starts=1, fit_time=False,
                           init=fit.theta[:, :4], schedule=((SMALL_N, 0.0),), reseed=False)
    assert pinned.theta.shape == (2, 4) and pinned.fall_time is None
    assert pinned.loss > 10 * fit.loss and not pinned.successful


FOUR = jc.Drops([[-0.4, -0.35], [0.35, 0.3], [0.4, -0.4], [-0.35, 0.4]], 0.1, 0.04,
                [15, 22, 10, 26])  # young rings: still inside the pool at 64²


@pytest.mark.parametrize("count", [2, 4])
def test_drops_auto_picks_the_count(count, pool_png):
    if count == 2:
        drops, target = _small_pool(2), pool_png[0]
    else:
        drops, target = FOUR, _pool_target(FOUR, SMALL_N, SMALL_STEPS)
    # max_drops=5 for both: one compiled coarse program (5 candidate slots) serves them
    fit = inv.fit_drops(target, "auto", steps=SMALL_STEPS, max_drops=5)
    assert fit.theta.shape[0] == count, fit.count_losses
    losses = np.asarray(fit.count_losses)  # coarse loss with 0, 1, 2, ... drops, last refused
    gain = inv.drops.AUTO_FACTOR * losses[0]
    assert np.all(losses[1:count + 1] <= losses[:count] - gain)  # each drop earned its place
    assert losses.size == count + 1 or losses[count + 1] > losses[count] - gain
    assert recovery(_rows(drops), fit.theta)[0] < 0.02


def test_unreachable_target_is_not_successful():
    # the programs of test_inverse.py's one-drop fit (32², 15 steps, one stage, 60 steps)
    fit = inv.fit_drops(inv.logo_target(32), 1, steps=15, starts=1, max_steps=60,
                        schedule=((32, 0.0),), init=np.array([[0.0, 0.0, 0.1, 0.02, 3.0]]))
    assert fit.result != "successful" and not fit.successful
    assert fit.caustic_error >= fit.success_error
    assert fit.result in ("not_matched", "max_steps_reached")
    assert fit.to_json()["result"] == fit.result


TWO_DROPS = np.array([[-0.3, 0.2, 0.12, 0.03, 4.0], [0.35, -0.25, 0.1, 0.025, 10.0]])
"""`(x, z, radius, strength, fall step)` rows of the re-seed and re-detection tests' pool."""


def _pool_from(true, start, n=48, steps=30):
    """The 48² target of the drops `true` after 30 updates, and `fit_drops` options that
    start from `start` (one start, one full-resolution stage: the tests share programs)."""
    drops = jc.Drops(true[:, :2], true[:, 2], true[:, 3], true[:, 4].astype(np.int32))
    return _pool_target(drops, n, steps), dict(steps=steps, init=start, starts=1, schedule=((n, 0.0),))


def test_reseed_flips_a_drop_out_of_the_wrong_sign_minimum():
    # the hard pools' failure in small: a drop started as a dent a few updates late (the
    # bump's look-alike) stays a dent; the re-seed flips it (one batched forward pass over
    # flipped/rescaled candidates) and the solve from there recovers it
    true = TWO_DROPS
    start = true.copy()
    start[1, 3], start[1, 4] = -0.02, 14.0
    target, opts = _pool_from(true, start)
    stuck = inv.fit_drops(target, 2, reseed=False, **opts)
    assert stuck.result == "not_matched" and stuck.theta[1, 3] < 0, stuck.theta
    fit = inv.fit_drops(target, 2, **opts)  # same programs, and the candidates' one
    assert fit.successful, (fit.result, fit.caustic_error)
    got = _matched(true, fit.theta)
    np.testing.assert_allclose(got[:, 3], true[:, 3], rtol=0.05)
    np.testing.assert_array_less(np.abs(got[:, 4] - true[:, 4]), 0.5)
    assert fit.loss < 1e-2 * stuck.loss


def test_redetect_replaces_a_missed_drop_from_the_residual():
    # the hard pools' other failure in small: one drop started far from the drop it should be
    # fades there (the solve cannot move it across the pool); the matched filter on the
    # residual target − fit finds the missed drop, and the solve from the replacement recovers
    # it (the re-seed test's shapes: its compiled programs serve this one)
    true = TWO_DROPS
    start = true.copy()
    start[1, :2] = (-0.45, -0.55)
    target, opts = _pool_from(true, start)
    stuck = inv.fit_drops(target, 2, reseed=False, **opts)
    assert stuck.result == "not_matched", (stuck.result, stuck.caustic_error)
    assert np.linalg.norm(stuck.theta[1, :2] - true[1, :2]) > 0.3, stuck.theta
    fit = inv.fit_drops(target, 2, **opts)
    assert fit.successful, (fit.result, fit.caustic_error)
    got = _matched(true, fit.theta)
    np.testing.assert_array_less(np.linalg.norm(got[:, :2] - true[:, :2], axis=1), 0.02)
    np.testing.assert_array_less(np.abs(got[:, 4] - true[:, 4]), 1.0)
    np.testing.assert_allclose(got[:, 3], true[:, 3], rtol=0.1)


def test_redetect_rounds_find_two_missed_drops():
    # both drops started far from where they should be: one re-detection round finds one
    # (the loss about halves, 3.8e-2 → 1.8e-2), the next round the other (REDETECT_ROUNDS;
    # a round replaces one drop, so recovering both takes two); the re-seed test's pool and
    # shapes: its compiled programs serve this one
    true = TWO_DROPS
    start = true.copy()
    start[0, :2], start[1, :2] = (-0.6, 0.6), (-0.45, -0.55)
    target, opts = _pool_from(true, start)
    fit = inv.fit_drops(target, 2, **opts)
    assert fit.successful, (fit.result, fit.caustic_error)
    got = _matched(true, fit.theta)
    np.testing.assert_array_less(np.linalg.norm(got[:, :2] - true[:, :2], axis=1), 0.02)
    np.testing.assert_allclose(got[:, 3], true[:, 3], rtol=0.1)


def test_redetect_candidates_replace_one_drop_each():
    from inverse.redetect import FLIP_SHIFTS, SHIFTS, STRENGTHS, replacements, residual_target

    theta = np.array([[0.1, 0.2, 0.1, 0.02, 5.0], [-0.3, 0.4, 0.12, -0.03, 9.0]])
    picks = np.array([[0.5, -0.5, 0.1, 0.025, 12.0, 1.0]])
    c, is_flipped = replacements(theta, picks, 40, 30, 2.0, inv.Bounds())
    assert c.shape == (2 * (len(STRENGTHS) * len(SHIFTS) + len(FLIP_SHIFTS)), 2, 5)
    changed = np.any(c != theta[None], axis=2)  # (C, M): exactly one drop per candidate
    assert np.all(changed.sum(axis=1) == 1)
    new = c[changed]
    np.testing.assert_array_equal(is_flipped, new[:, 3] < 0)  # the pick is a bump
    assert np.allclose(new[:, :2], [0.5, -0.5])
    same, flipped = new[new[:, 3] > 0], new[new[:, 3] < 0]
    assert set(np.round(same[:, 4], 6)) == {12.0 + s * 2.0 for s in SHIFTS}
    # flipped: the look-alike of the other sign, one radius (2 cells at 40²) of updates apart
    assert set(np.round(flipped[:, 4], 6)) == {12.0 + s * 2.0 for s in FLIP_SHIFTS}
    np.testing.assert_allclose(flipped[:, 3], -0.025)
    # the residual of a perfect fit is flat, of flat water the target itself (mean 1)
    t = np.random.default_rng(0).uniform(0.5, 1.5, (16, 16))
    np.testing.assert_allclose(residual_target(t, 3 * t), 1.0)
    np.testing.assert_allclose(residual_target(t, np.ones_like(t)), t / t.mean())


def test_saturated_png_target_is_fitted_with_the_clip(pool_fit):
    drops, fit = _small_pool(2), pool_fit
    raw = _pool_target(drops, SMALL_N, SMALL_STEPS)
    assert raw.max() > 2.5  # the folds are brighter than a PNG keeps ([0, 2])
    target = inv.prepare_target(np.minimum(raw, 2.0))
    level = inv.targets.saturation_level(target)
    assert np.isfinite(level) and level == pytest.approx(target.max())
    assert inv.targets.saturation_level(inv.prepare_target(raw)) == np.inf
    # the PNG's target is clipped alike (and quantised to 8 bits): the fit clips its model
    png_level = inv.targets.saturation_level(fit.target)
    assert np.isfinite(png_level) and png_level == pytest.approx(level, rel=0.02)
    assert recovery(_rows(drops), fit.theta)[0] < 0.02, fit.theta
    assert fit.successful, (fit.result, fit.caustic_error)
    assert fit.image.max() == pytest.approx(png_level, rel=0.05)  # the model clipped alike


def test_cli_round_trip_on_a_small_pool(pool_png, tmp_path):
    from jaxcaustics import cli

    floor, _ = pool_png
    out, plot = tmp_path / "fit.json", tmp_path / "fit.png"
    # the defaults spelt out (the fixture's fit: its compiled programs serve this one)
    assert cli.main(["fit", str(floor), "--drops", "2", "--steps", str(SMALL_STEPS), "--size",
                     str(SMALL_N), "--starts", "4", "--solver", "levenberg-marquardt", "--out",
                     str(out), "--plot", str(plot), "--quiet"]) == 0
    data = json.loads(out.read_text())
    true = _rows(_small_pool(2))
    assert all(set(d) == {"center", "radius", "strength", "step"} for d in data["drops"])
    got = _matched(true, np.array([d["center"] + [d["radius"], d["strength"], d["step"]]
                                   for d in data["drops"]]))
    np.testing.assert_array_less(np.linalg.norm(got[:, :2] - true[:, :2], axis=1), 0.02)
    np.testing.assert_array_less(np.abs(got[:, 4] - true[:, 4]), 3.0)
    np.testing.assert_allclose(got[:, 3], true[:, 3], rtol=0.1)
    assert data["result"] == "successful" and data["caustic_error"] < data["success_error"]
    assert data["size"] == SMALL_N and data["steps"] == SMALL_STEPS
    assert len(data["stage_ends"]) >= 1 and data["history"] and np.isfinite(data["loss"])
    img = jc.read_image(plot)
    assert img.ndim == 3 and img.shape[2] in (3, 4)
    assert img.shape[1] > 2 * img.shape[0]  # three panels side by side



def _stage_jvps(z, dz, args, config):
    """`(residual, JVP along dz)` of the stage residual, dense Jacobian first, then JAX's own
    (jitted: op by op the model would compile each operation apart)."""
    import jax

    from inverse._stages import _dense_jacobian_residual, _stage_residual

    return [jax.jvp(f, (z,), (dz,)) for f in
            (lambda y: _dense_jacobian_residual(y, args, config=config),
             lambda y: _stage_residual(y, args, config))]


def _target_jvp(z, dt, args, config):
    """`(residual, JVP along dt)` of the stage residual with respect to its target."""
    import jax

    from inverse._stages import _dense_jacobian_residual

    return jax.jvp(lambda t: _dense_jacobian_residual(z, (t,) + args[1:], config=config),
                   (args[0],), (dt,))


def test_stage_solve_jacobian_and_image_agree_with_the_plain_residual():
    """The stage residual's JVP (the whole Jacobian by forward mode, then applied) equals
    JAX's own JVP of the plain residual, and the stage solve's image, read back from the
    solver's residual, is the model's own image at the solution (its reverse mode, BFGS's,
    is `test_inverse`'s one-drop BFGS fit)."""
    import equinox as eqx
    import jax.numpy as jnp

    from inverse._stages import Stages, _stage_residual, stage_image
    from inverse.losses import normalise
    from inverse.params import host_unconstrain

    n, steps = 16, 6
    target = inv.synthetic_target(jc.Drops([[0.1, -0.2]], 0.3, 0.03, [1]), n, steps)
    bounds = inv.Bounds()
    run = Stages(target / target.mean(), ((n, 0.0, 1),), n, steps, jc.WaterParams(),
                 inv.Optics(), bounds, np.inf, "levenberg-marquardt", 1e-4, 1e-6, True, 4,
                 jnp.float64)
    z = host_unconstrain(np.array([[[0.14, -0.15, 0.27, 0.026, 1.6]]]), bounds, steps)[0]
    mask = np.ones(1)
    _, _, tgt, blur_m, water, optics, bnds, level, _, _, config = run._args(0, z, mask)
    args = (tgt, blur_m, water, optics, bnds, level, jnp.ones(1))
    dz = jnp.asarray(np.random.default_rng(0).normal(size=z.shape))
    dense, plain = eqx.filter_jit(_stage_jvps)(jnp.asarray(z), dz, args, config)
    assert float(jnp.max(jnp.abs(plain[1]))) > 1e-3  # the check sees a real derivative
    for a, b in zip(dense, plain):
        np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    # a tangent of the target (not z): against central differences
    dt = jnp.asarray(np.random.default_rng(1).normal(size=tgt.shape))
    _, along = eqx.filter_jit(_target_jvp)(jnp.asarray(z), dt, args, config)
    fd = [eqx.filter_jit(_stage_residual)(jnp.asarray(z), (tgt + e * dt,) + args[1:], config)
          for e in (1e-6, -1e-6)]
    assert float(jnp.max(jnp.abs(along))) > 1e-3
    np.testing.assert_allclose(along, (fd[0] - fd[1]) / 2e-6, rtol=1e-6, atol=1e-9)
    out = run(0, z, mask)
    assert out["steps"] == 4 and out["loss"] < 0.5 * run.flat_loss(0)
    zf = jnp.asarray(out["z"])
    img = eqx.filter_jit(stage_image)(zf, jnp.ones(1), blur_m, water, optics, bnds, level, config)
    np.testing.assert_allclose(out["image"], normalise(img), atol=1e-9)
    r = eqx.filter_jit(_stage_residual)(zf, args, config)
    assert out["loss"] == pytest.approx(float(jnp.sum(r * r)), rel=1e-9)
