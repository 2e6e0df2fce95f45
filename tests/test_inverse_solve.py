"""`inverse._solve`: the Jacobi-scaled least-squares solve of the drop fits (`scale=True`), and
Gauss-Newton on a rank-deficient Jacobian.

Marquardt's scaling makes the solve invariant to a diagonal reparameterisation `y → D·y`: the
iterates of the two problems are the same points. Zero Jacobian columns (a drop masked out)
stay where they are, finite."""

import jax
import jax.numpy as jnp
import numpy as np

from inverse._solve import jacobi_scale, make_solver, solve

T = jnp.linspace(0.0, 3.0, 40, dtype=jnp.float64)
TRUE = jnp.array([2.0, 1.3, 0.4], jnp.float64)


def _decay(p, t):
    return p[0] * jnp.exp(-p[1] * t) + p[2]


def _residual(y, scales):
    return _decay(y * scales, T) - _decay(TRUE, T)


def _solve(y0, scales, scale):
    fn = jax.jit(lambda y0, s: solve(make_solver("levenberg-marquardt", 1e-10, 1e-12), _residual, y0, s, 40,
                                     scale=scale))
    return fn(y0, scales)


def test_scaled_solve_is_invariant_to_a_diagonal_reparameterisation():
    with jax.enable_x64(True):
        p0 = jnp.array([1.0, 0.5, 0.0], jnp.float64)
        ones = jnp.ones(3, jnp.float64)
        # the same model, parameters rescaled (within the 1e-3 floor of `jacobi_scale`)
        stretch = jnp.array([20.0, 0.2, 1.0], jnp.float64)
        y, status, k, hist = _solve(p0, ones, True)
        y2, status2, k2, hist2 = _solve(p0 / stretch, stretch, True)
        assert int(status) == 0 and int(status2) == 0
        np.testing.assert_allclose(np.asarray(y), np.asarray(TRUE), rtol=1e-7)
        np.testing.assert_allclose(np.asarray(y2 * stretch), np.asarray(TRUE), rtol=1e-7)
        assert int(k) == int(k2)
        np.testing.assert_allclose(np.asarray(hist2)[: int(k) + 1], np.asarray(hist)[: int(k) + 1],
                                   rtol=1e-6, atol=1e-20)


def test_jacobi_scale_floors_zero_columns():
    with jax.enable_x64(True):
        masked = lambda y, a: _residual(y.at[2].set(0.4), a)  # noqa: E731  (y[2] has no effect)
        d = jacobi_scale(masked, jnp.array([1.0, 0.5, 7.0]), jnp.ones(3))
        assert np.all(np.isfinite(np.asarray(d))) and float(d[2]) == 1e-3 * float(jnp.max(d))
        assert float(jacobi_scale(lambda y, a: 0.0 * y, jnp.ones(2), None)[0]) == 1.0
        y, status, _, _ = solve(make_solver("levenberg-marquardt", 1e-10, 1e-12), masked,
                                jnp.array([1.0, 0.5, 7.0]), jnp.ones(3), 40, scale=True)
        assert int(status) == 0
        np.testing.assert_allclose(np.asarray(y[:2]), np.asarray(TRUE[:2]), rtol=1e-7)
        assert float(y[2]) == 7.0


def test_gauss_newton_solves_a_rank_deficient_fit():
    # a parameter with no effect (a drop's fall time at its bound) is a zero Jacobian column:
    # QR's solve fails there; Gauss-Newton's SVD takes the least-norm step
    with jax.enable_x64(True):
        masked = lambda y, a: _residual(y.at[2].set(0.4), a)  # noqa: E731
        y, status, _, _ = solve(make_solver("gauss-newton", 1e-10, 1e-12), masked,
                                jnp.array([1.0, 0.5, 7.0]), jnp.ones(3), 40)
        assert int(status) == 0
        np.testing.assert_allclose(np.asarray(y[:2]), np.asarray(TRUE[:2]), rtol=1e-7)
