"""Freeform caustic design: the exact smoothing solve, the transport start, short fits on a
photograph, the water-run and slope options, and bad inputs (small grids: seconds each)."""

import jax
import numpy as np
import jax.numpy as jnp
import pytest

import inverse as inv
import jaxcaustics as jc
from helpers import EXACT, check_grads64
from inverse import _design as core
from inverse.smooth import laplacian, poisson_solve, smooth_inverse, smooth_solve, uniform_adam_step


def _dense_laplacian(n):
    """The Neumann grid graph Laplacian as a dense `(n², n²)` matrix (row-major cells)."""
    l1 = 2 * np.eye(n) - np.eye(n, k=1) - np.eye(n, k=-1)
    l1[0, 0] = l1[-1, -1] = 1
    return np.kron(l1, np.eye(n)) + np.kron(np.eye(n), l1)


def test_smooth_solve_is_exact_against_a_dense_solve():
    # The solves jitted, as the fits run them (op by op, each step of the DCTs compiles apart).
    solve, inverse = jax.jit(smooth_solve), jax.jit(smooth_inverse)
    n, lam = 7, 3.7
    rng = np.random.default_rng(0)
    u = rng.standard_normal((n, n))
    big = _dense_laplacian(n)
    np.testing.assert_allclose(np.asarray(jax.jit(laplacian)(jnp.asarray(u))).ravel(), big @ u.ravel(), **EXACT)
    want = np.linalg.solve(np.eye(n * n) + lam * big, u.ravel()).reshape(n, n)
    np.testing.assert_allclose(np.asarray(solve(jnp.asarray(u), lam)), want, rtol=1e-10, atol=1e-12)
    back = inverse(solve(jnp.asarray(u), lam), lam)
    np.testing.assert_allclose(np.asarray(back), u, rtol=1e-10, atol=1e-12)
    # batched over a leading axis, one problem per slice
    two = np.stack([u, 2 * u])
    np.testing.assert_allclose(np.asarray(solve(jnp.asarray(two), lam))[1], 2 * want, rtol=1e-10)


def test_poisson_solve_is_exact_against_a_dense_solve():
    n, dx = 6, 0.3
    f = np.random.default_rng(1).standard_normal((n, n))
    phi = np.asarray(jax.jit(poisson_solve)(jnp.asarray(f), dx))
    assert abs(phi.mean()) < 1e-12
    # ∇²φ = −Lφ/dx² = f − mean(f)
    np.testing.assert_allclose(-(_dense_laplacian(n) @ phi.ravel()) / dx**2, (f - f.mean()).ravel(),
                               rtol=1e-10, atol=1e-10)


def test_max_normalised_adam_first_step_has_the_gradients_shape():
    g = jnp.asarray([[1.0, -4.0], [0.5, 2.0]])
    z = jnp.zeros_like(g)
    u, m, v = uniform_adam_step(z, g, z, z, 0, 0.1)
    # m̂ = g, v̂ = g²: step = lr · g / max|g|
    np.testing.assert_allclose(np.asarray(u), -0.1 * np.asarray(g) / 4.0, rtol=1e-6)


def test_design_gradient_matches_finite_differences():
    n = 8
    hyper = core.Hyper(*(jnp.asarray(x) for x in (0.1, 1e-3, 0.3, 2.0, 0.5, 10.0)))
    cfg = core.Config(8, 1, "smooth", 2, 0)
    target = jnp.asarray(inv.logo_target(8))
    u = jnp.asarray(0.02 * np.random.default_rng(2).standard_normal((n, n)))
    check_grads64(lambda u: core.objective(u, target, inv.Optics(), hyper, cfg), (u,), modes=("rev",))


def _two_spots(r=32):
    z, x = np.mgrid[0:r, 0:r]
    centres = [(r * 0.3, r * 0.3), (r * 0.7, r * 0.65)]
    t = 0.3 + sum(np.exp(-((z - a) ** 2 + (x - b) ** 2) / (2 * (0.06 * r) ** 2)) for a, b in centres)
    return t / t.mean(), centres


def test_transport_moves_light_towards_two_spots():
    r = 32
    target, centres = _two_spots(r)
    h, losses = inv.transport_heights(target, r, iterations=10)
    assert losses[-1] < 0.2 * losses[0]  # its own (thin-lens) light balance converges
    # the rays' floor displacement D(1 − 1/n)∇h points towards the nearer spot
    o = inv.Optics()
    scale = float(o.depth) * (1 - 1 / float(o.ior))
    gz, gx = np.gradient(h, 2.0 / r)
    dz, dx = scale * gz, scale * gx
    zz, xx = np.mgrid[0:r, 0:r]
    toward = []
    for a, b in centres:
        ring = (np.hypot(zz - a, xx - b) > 0.1 * r) & (np.hypot(zz - a, xx - b) < 0.2 * r)
        vz, vx = a - zz[ring], b - xx[ring]
        toward.append(np.mean((dz[ring] * vz + dx[ring] * vx) > 0))
    assert min(toward) > 0.9, toward
    # and the real renderer, from these heights, lights the spots and darkens the background
    img = np.asarray(jc.floor_caustics(jnp.asarray(h), resolution=r))
    img = img / img.mean()
    spots, background = target > 1.5, target < np.median(target)
    assert img[spots].mean() > 1.5 and img[background].mean() < 0.9  # flat water: 1 everywhere
    assert np.corrcoef(img.ravel(), target.ravel())[0, 1] > 0.7


def _photo(r=32):
    from skimage.data import camera

    return inv.prepare_target(camera().astype(float), r)


def test_short_smooth_fit_improves_ssim_on_a_photograph():
    t = _photo(32)
    start = inv.fit_heightfield(t, iterations=1, learning_rate=1e-9)  # transport start only
    fit = inv.fit_heightfield(t, iterations=100)
    assert fit.method == "smooth" and fit.init == "transport"
    assert fit.height.shape == (32, 32) and np.all(np.abs(fit.height) < 0.6)
    assert fit.history[-1] < 0.7 * fit.history[0]
    assert fit.ssim > start.ssim + 0.1 and fit.ssim > 0.6, (start.ssim, fit.ssim)
    assert np.isfinite(fit.max_slope) and fit.max_slope > 0


def test_smooth_beats_plain_adam_from_flat_water_on_a_photograph():
    t = _photo(32)
    adam = inv.fit_heightfield(t, method="adam", init=None, sizes=(32,), iterations=100)
    smooth = inv.fit_heightfield(t, iterations=100)
    assert smooth.ssim > adam.ssim, (smooth.ssim, adam.ssim)


def test_supersampled_heights_and_slope_bound():
    t = _photo(16)
    free = inv.fit_heightfield(t, supersample=2, iterations=50)
    assert free.height.shape == (32, 32) and free.image.shape == (16, 16)
    bound = 0.5 * free.max_slope
    capped = inv.fit_heightfield(t, supersample=2, iterations=50, slope_bound=bound, slope_weight=100.0)
    assert capped.max_slope < free.max_slope
    assert capped.max_slope < 1.25 * bound


def test_water_run_fit_is_a_surface_the_water_makes():
    t = _photo(16)
    fit = inv.fit_heightfield(t, water_steps=4, iterations=60)
    assert fit.initial_height is not None and fit.initial_height.shape == (16, 16)
    state = jc.WaterState(jnp.asarray(fit.initial_height), jnp.zeros((16, 16)))
    run = np.asarray(jc.simulate(state, jc.WaterParams(), 4).height)
    np.testing.assert_allclose(fit.height, run, rtol=1e-9, atol=1e-12)
    assert fit.history[-1] < 0.9 * fit.history[0]


def test_levenberg_marquardt_coarse_stage_lowers_the_loss():
    import optimistix as optx
    from inverse.freeform import make_plan

    plan = make_plan(128, coarse_solver="lm", lm_steps=7)
    assert plan.sizes == (32, 128) and plan.lm_stages == (True, False) and plan.iterations == (7, 1000)
    t = jnp.asarray(_photo(16)[None, ::2, ::2] * 1.0)
    hyper = core.Hyper(*(jnp.asarray(x) for x in (0.1, 1e-3, 0.3, 2.0, 0.5, 10.0)))
    cfg = core.Config(8, 4, "smooth", 2, 0)
    u0 = jnp.asarray(0.02 * np.random.default_rng(4).standard_normal((1, 8, 8)))
    # the residual is the objective's
    r = core.residual(u0[0], t[0], inv.Optics(), hyper, cfg)
    assert float(jnp.sum(r * r)) == pytest.approx(float(core.objective(u0[0], t[0], inv.Optics(), hyper, cfg)), rel=1e-10)
    u, losses = core.lm_stage_jit(u0, t, inv.Optics(), hyper, cfg, optx.LevenbergMarquardt(rtol=1e-6, atol=1e-10))
    losses = np.asarray(losses[0])
    assert u.shape == (1, 8, 8) and losses.shape == (5,)
    assert losses[-1] < 0.9 * losses[0], losses
    assert np.all(np.diff(losses) <= 1e-12)  # LM accepts only descent


def test_multiscale_loss_levels():
    a = jnp.asarray(np.random.default_rng(3).uniform(0.5, 1.5, (16, 16)))
    b = jnp.ones((16, 16))
    one = inv.multiscale_loss(a, b, 1)
    assert float(one) == pytest.approx(float(inv.loss(a, b)), rel=1e-12)
    assert float(inv.multiscale_loss(a, b, 3)) > float(one)
    assert float(inv.multiscale_loss(b, b, 3)) == 0.0


@pytest.mark.parametrize(
    "target, match",
    [
        (np.ones((16, 16, 2)), "channels"),
        (np.ones((16, 20, 3)), "square"),
        (np.zeros((16, 16, 3)), "positive mean"),
        (np.zeros((16, 16)), "positive mean"),
        (np.where(np.eye(16) > 0, np.nan, 1.0), "NaN"),
    ],
)
def test_bad_targets_give_clear_errors(target, match):
    with pytest.raises(ValueError, match=match) as e:
        inv.fit_heightfield(target)
    assert "target" in str(e.value)
    with pytest.raises(ValueError, match=match) as e:
        inv.fit_heightfield_batch([np.ones((16, 16)), target])
    assert "targets[1]" in str(e.value)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(method="newton"), "method must be one of"),
        (dict(init="magic"), "init must be one of"),
        (dict(supersample=0), "supersample must be an integer >= 1"),
        (dict(slope_bound=0.0), "slope_bound must be > 0"),
        (dict(water_steps=-1), "water_steps must be an integer >= 0"),
        (dict(smoothing=-1.0), "smoothing must be >= 0"),
        (dict(levels=0), "levels must be an integer >= 1"),
        (dict(progress="tqdm"), "progress must be callable"),
        (dict(coarse_solver="newton"), "coarse_solver must be one of"),
        (dict(lm_steps=0), "lm_steps must be an integer >= 1"),
    ],
)
def test_bad_options_give_clear_errors(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        inv.fit_heightfield(np.ones((16, 16)), **kwargs)


def test_cli_freeform_writes_heights_caustic_and_summary(tmp_path, capsys):
    from jaxcaustics import cli

    png = tmp_path / "photo.png"
    jc.write_image(png, np.asarray(_photo(16) / _photo(16).max(), np.float32))
    out = tmp_path / "h.exr"
    rc = cli.main(["fit", str(png), "--freeform", "--size", "16", "--iterations", "20", "--out", str(out)])
    assert rc == 0
    captured = capsys.readouterr()
    assert "fit:" in captured.err and "20/20" in captured.err  # the tqdm bar reached the end
    assert "SSIM" in captured.out and "max slope" in captured.out
    h = jc.read_image(out)
    assert h.shape[:2] == (16, 16) and np.abs(h).max() > 1e-3 and np.abs(h).max() < 0.6  # world units
    caustic = jc.read_image(tmp_path / "h_caustic.png")
    assert caustic.shape[:2] == (16, 16)
    plot = jc.read_image(tmp_path / "h_fit.png")
    assert plot.ndim == 3 and plot.shape[1] > 2 * plot.shape[0]  # fit | target | loss curve


def test_flat_regions_of_a_logo_fit_are_free_of_grain():
    from inverse.losses import flat_grain

    t = inv.logo_target(32)
    adam = inv.fit_heightfield(t, method="adam", init=None, sizes=(32,), iterations=100)
    smooth = inv.fit_heightfield(t, iterations=100)
    g_adam, g_smooth = flat_grain(adam.image, t), flat_grain(smooth.image, t)
    assert np.isfinite(g_adam) and g_smooth < 0.5 * g_adam, (g_smooth, g_adam)
    assert flat_grain(t, t) == pytest.approx(0.0, abs=1e-12)


def test_droplet_design_is_a_run_of_the_simulator_and_improves():
    t = _photo(16)
    fit = inv.fit_drop_design(t, 9, steps=4, iterations=40, learning_rate=0.05)
    assert fit.theta.shape == (9, 5) and fit.height.shape == (16, 16)
    # the surface is the simulator's own run from rest with the fitted drops
    run = np.asarray(inv.drop_heights(fit.theta, 16, 4))
    np.testing.assert_allclose(fit.height, run, rtol=1e-9, atol=1e-12)
    lo, hi = inv.drop_design.DESIGN_BOUNDS["strength"]
    assert np.all((fit.theta[:, 3] > lo) & (fit.theta[:, 3] < hi))
    assert np.all((fit.theta[:, 4] >= 0) & (fit.theta[:, 4] <= 3))
    assert fit.history[-1] < 0.9 * fit.history[0], fit.history[[0, -1]]
    assert fit.ssim > fit.start_ssim


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: inv.fit_drop_design(np.ones((16, 16)), 0), "n_drops must be an integer >= 1"),
        (lambda: inv.fit_drop_design(np.ones((16, 16)), 4, steps=0), "steps must be an integer >= 1"),
        (lambda: inv.fit_drop_design(np.ones((16, 16)), 4, init=np.zeros((3, 5))), r"init must be .*\(4, 5\)"),
        (lambda: inv.fit_drop_design(np.zeros((16, 16)), 4), "positive mean"),
        (lambda: inv.fit_drops_batch([np.ones((16, 16))], "auto", steps=3), "not 'auto'"),
        (lambda: inv.fit_drops_batch([np.ones((16, 16)), np.zeros((16, 16))], 1, steps=3), r"targets\[1\]"),
        (lambda: inv.fit_drops_batch([np.ones((16, 16))], 1, steps=3, colour=1), "unknown options"),
    ],
)
def test_droplet_design_and_drop_batch_bad_inputs(call, match):
    with pytest.raises((ValueError, TypeError), match=match):
        call()
