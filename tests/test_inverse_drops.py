"""Drop fits on pools with fall times: ring-detection starts, fall times, `--drops auto`,
honest success, the simulate → fit round trip on a small pool."""

from __future__ import annotations

import json

import numpy as np
import pytest

import inverse as inv
import jaxcaustics as jc
from inverse.bench import recovery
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
    found = ring_drops(target / target.mean(), 3, STEPS, N, radius=0.12)
    true = _rows(POOL)
    got = _matched(true, np.column_stack([found[:, :2], np.zeros((3, 2)), found[:, 2]]))
    np.testing.assert_array_less(np.linalg.norm(got[:, :2] - true[:, :2], axis=1), 0.04)
    np.testing.assert_array_less(np.abs(got[:, 4] - true[:, 4]), 5.0)


SMALL_N, SMALL_STEPS = 64, 40  # the CLI round trip's pool: its compiled programs are shared


def _small_pool(count):
    from jaxcaustics.drops import default_drops

    return default_drops(count, None, SMALL_STEPS)


def test_fall_times_recovered():
    drops = _small_pool(2)  # fall at steps 0 and 20
    target = _pool_target(drops, SMALL_N, SMALL_STEPS)
    fit = inv.fit_drops(target, 2, steps=SMALL_STEPS)
    true = _rows(drops)
    got = _matched(true, fit.theta)
    assert fit.theta.shape == (2, 5) and fit.fall_time is not None
    np.testing.assert_array_less(np.abs(got[:, 4] - true[:, 4]), 3.0)
    center_err, strength_err = recovery(true, fit.theta)
    assert center_err < 0.02 and strength_err < 0.1, fit.theta
    assert fit.successful and fit.caustic_error < fit.success_error
    # fit_time=False pins every drop to step 0: (M, 4) rows, and it cannot match this pool
    pinned = inv.fit_drops(target, 2, steps=SMALL_STEPS, starts=1, fit_time=False)
    assert pinned.theta.shape == (2, 4) and pinned.fall_time is None
    assert pinned.loss > 10 * fit.loss and not pinned.successful


FOUR = jc.Drops([[-0.4, -0.35], [0.35, 0.3], [0.4, -0.4], [-0.35, 0.4]], 0.1, 0.04,
                [15, 22, 10, 26])  # young rings: still inside the pool at 64²


@pytest.mark.parametrize("count", [2, 4])
def test_drops_auto_picks_the_count(count):
    drops = _small_pool(2) if count == 2 else FOUR
    fit = inv.fit_drops(_pool_target(drops, SMALL_N, SMALL_STEPS), "auto", steps=SMALL_STEPS)
    assert fit.theta.shape[0] == count, fit.count_losses
    losses = np.asarray(fit.count_losses)  # coarse loss with 0, 1, 2, ... drops, last refused
    gain = inv.drops.AUTO_FACTOR * losses[0]
    assert np.all(losses[1:count + 1] <= losses[:count] - gain)  # each drop earned its place
    assert losses.size == count + 1 or losses[count + 1] > losses[count] - gain
    assert recovery(_rows(drops), fit.theta)[0] < 0.02


def test_unreachable_target_is_not_successful():
    fit = inv.fit_drops(inv.logo_target(32), 1, steps=10, starts=1, max_steps=20,
                        schedule=((32, 0.0),))
    assert fit.result != "successful" and not fit.successful
    assert fit.caustic_error >= fit.success_error
    assert fit.result in ("not_matched", "max_steps_reached")
    assert fit.to_json()["result"] == fit.result


def test_saturated_png_target_is_fitted_with_the_clip():
    drops = _small_pool(2)
    raw = _pool_target(drops, SMALL_N, SMALL_STEPS)
    assert raw.max() > 2.5  # the folds are brighter than a PNG keeps ([0, 2])
    target = inv.prepare_target(np.minimum(raw, 2.0))
    level = inv.targets.saturation_level(target)
    assert np.isfinite(level) and level == pytest.approx(target.max())
    assert inv.targets.saturation_level(inv.prepare_target(raw)) == np.inf
    fit = inv.fit_drops(target, 2, steps=SMALL_STEPS)
    assert recovery(_rows(drops), fit.theta)[0] < 0.02, fit.theta
    assert fit.successful, (fit.result, fit.caustic_error)
    assert fit.image.max() == pytest.approx(level, rel=0.05)  # the model clipped alike


def test_cli_round_trip_on_a_small_pool(tmp_path):
    from jaxcaustics import cli

    floor, heights = tmp_path / "floor.png", tmp_path / "heights.png"
    assert cli.main(["simulate", "--size", "64", "--steps", "40", "--drops", "2", "--out",
                     str(heights), "--caustics", str(floor), "--quiet"]) == 0
    out, plot = tmp_path / "fit.json", tmp_path / "fit.png"
    assert cli.main(["fit", str(floor), "--drops", "2", "--steps", "40", "--out", str(out),
                     "--plot", str(plot), "--quiet"]) == 0
    data = json.loads(out.read_text())
    from jaxcaustics.drops import default_drops

    true = _rows(default_drops(2, None, 40))
    got = _matched(true, np.array([d["center"] + [d["radius"], d["strength"], d["step"]]
                                   for d in data["drops"]]))
    np.testing.assert_array_less(np.linalg.norm(got[:, :2] - true[:, :2], axis=1), 0.02)
    np.testing.assert_array_less(np.abs(got[:, 4] - true[:, 4]), 3.0)
    np.testing.assert_allclose(got[:, 3], true[:, 3], rtol=0.1)
    assert data["result"] == "successful" and data["caustic_error"] < data["success_error"]
    assert data["size"] == 64 and data["steps"] == 40 and len(data["stage_ends"]) >= 1
    assert jc.read_image(plot).ndim == 3
