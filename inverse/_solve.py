"""An optimistix solve that also records the loss after every step (traced code).

This is `optimistix`'s own iteration (`solver.init`, `step`, `terminate`, `postprocess`, the
documented `AbstractIterativeSolver` interface) in a `lax.while_loop` with a loss buffer, so
a fit can report its convergence history. Least-squares solvers (Levenberg–Marquardt,
Gauss–Newton) see the residual vector, minimisers (BFGS) the scalar `sum(residual²)`.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from jaxcaustics._checks import check_int

SOLVERS = ("levenberg-marquardt", "gauss-newton", "bfgs")


def make_solver(solver, rtol: float, atol: float):
    """A solver name (`SOLVERS`) → an optimistix solver; a solver instance passes through."""
    if isinstance(solver, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
        return solver
    if not isinstance(solver, str):
        raise TypeError(f"solver must be one of {SOLVERS} or an optimistix solver, got "
                        f"{type(solver).__name__}")
    if solver == "levenberg-marquardt":
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    if solver == "gauss-newton":
        # SVD: a drop fit's Jacobian can be rank deficient (a fall time at its bound has a
        # zero column), where QR's solve fails; 6 of 20 easy `bench inverse` targets did
        return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=lx.SVD())
    if solver == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol)
    raise ValueError(f"solver must be one of {SOLVERS} or an optimistix solver, got {solver!r}")


def is_minimiser(solver) -> bool:
    return isinstance(solver, optx.AbstractMinimiser)


def _accepted_loss(state):
    """`sum(residual²)` at the last accepted point, read from a Gauss–Newton-family state
    (`optimistix.GaussNewton`, `LevenbergMarquardt`, `Dogleg`: `state.f_info.residual`, the
    residual the step evaluated and accepted, or the earlier one it kept); `None` for other
    solvers (then the loss is evaluated again)."""
    info = getattr(state, "f_info", None)
    res = getattr(info, "residual", None)
    if res is None or not hasattr(res, "dtype"):
        return None
    return jnp.sum(res * res)


def jacobi_scale(residual, y0, args):
    """Marquardt's variable scaling: `d`, shaped like `y0`, the norms of the columns of the
    residual's Jacobian at `y0` (one forward-mode Jacobian), floored at `1e-3` of the largest
    (columns that are zero, such as a drop masked out, get that floor; all zero: 1).

    `optimistix.LevenbergMarquardt` damps its Gauss–Newton step with `λ·I`, so a parameter
    whose column is small (a weak drop's strength and radius) moves by `~gᵢ/λ` per step and
    crawls: measured on a 128² tracer target with eight drops, the loss fell 0.2 % per step for
    60 steps with one strength still 31 % off. Solved for `d·y`, every column has unit norm at
    the start; the same fit converged in 6 steps to 3.4 %."""
    jac = jax.jacfwd(lambda y: residual(y, args))(y0)
    d = jnp.sqrt(jnp.sum(jac * jac, axis=tuple(range(jac.ndim - y0.ndim))))
    d = jnp.maximum(d, 1e-3 * jnp.max(d))
    return jax.lax.stop_gradient(jnp.where(d > 0, d, jnp.ones_like(d)))


def solve(solver, residual, y0, args, max_steps: int, stall: int = 0, stall_rtol: float = 1e-3,
          floor=0.0, f_struct=None, *, scale: bool = False, return_residual: bool = False):
    """Minimise `sum(residual(y, args)²)` from `y0`.

    With `stall = s > 0` the solve also ends, as converged, once the loss has fallen by less
    than `stall_rtol` (relative) over the last `s` steps (the floor of a noisy or quantised
    target, where float32 steps never meet the solver's own tolerances), and once the loss
    is at most `floor` (an absolute tolerance on the loss; a traced scalar). `f_struct`, the
    residual's `jax.ShapeDtypeStruct`, saves a trace of `residual` when given. `scale`
    (static; least-squares solvers, few parameters): solve in the coordinates `d·y` of
    `jacobi_scale` (the solution and the history are the same quantities, unscaled).

    The residual is traced twice (the solver's `init` and `step`): the losses of the history
    come from the solver's state where it keeps the accepted residual (least-squares solvers;
    their first step accepts `y0` itself, so it also gives the loss before the first step).

    **Returns:** `(y, status, steps, history)`: the solution; `status` an int32 (0 successful,
    1 max steps reached, 2 non-finite, 3 other failure); the number of steps; the loss
    `sum(residual²)` before the first and after every step, `(max_steps + 1,)`, NaN-padded
    (all NaN when no step ran). With `return_residual`, also the residual at `y` (read from
    the solver's state where it keeps the accepted one, as the history is, so a caller needs
    no further evaluation of `residual`; evaluated again otherwise).
    """
    if scale and not is_minimiser(solver):
        d = jacobi_scale(residual, y0, args)
        out = solve(solver, lambda u, a: residual(u / d, a), y0 * d, args, max_steps, stall,
                    stall_rtol, floor, f_struct, return_residual=return_residual)
        return (out[0] / d,) + tuple(out[1:])
    if is_minimiser(solver):

        def fn(y, a):
            r = residual(y, a)
            return jnp.sum(r * r), None
    else:

        def fn(y, a):
            return residual(y, a), None

    def value(y):
        r = residual(y, args)
        return jnp.sum(r * r)

    options, tags = {}, frozenset()
    if f_struct is None or is_minimiser(solver):
        f_struct = jax.eval_shape(lambda: fn(y0, args)[0])
    state = solver.init(fn, y0, args, options, f_struct, None, tags)
    dyn0, static = eqx.partition(state, eqx.is_array)
    term0, result0 = solver.terminate(fn, y0, args, options, state, tags)
    from_state = _accepted_loss(state) is not None
    history = jnp.full((max_steps + 1,), jnp.nan, y0.dtype)
    if not from_state:
        history = history.at[0].set(value(y0))
    ok = optx.RESULTS.successful

    def cond(carry):
        _, k, _, term, result, _ = carry
        return (~term) & (result == ok) & (k < max_steps)

    def body(carry):
        y, k, dyn, _, _, hist = carry
        st = eqx.combine(static, dyn)
        new_y, st, _ = solver.step(fn, y, args, options, st, tags)
        term, result = solver.terminate(fn, y, args, options, st, tags)
        finite = jnp.all(jnp.isfinite(new_y))
        result = optx.RESULTS.where(finite, result, optx.RESULTS.nonfinite)
        dyn, _ = eqx.partition(st, eqx.is_array)
        if from_state:  # the first step accepts y0: its loss is also the one before it
            loss = _accepted_loss(st)
            hist = jnp.where(k == 0, hist.at[0].set(loss), hist).at[k + 1].set(loss)
        else:
            hist = hist.at[k + 1].set(value(new_y))
        term = term | ((hist[k + 1] <= floor) & (result == ok))
        if stall:
            old = hist[jnp.maximum(k + 1 - stall, 0)]
            stalled = (k + 1 >= stall) & (hist[k + 1] >= (1 - stall_rtol) * old)
            term = term | (stalled & (result == ok))
        return new_y, k + 1, dyn, term, result, hist

    carry = (y0, jnp.array(0), dyn0, term0, result0, history)
    y, k, dyn, term, result, history = jax.lax.while_loop(cond, body, carry)
    st = eqx.combine(static, dyn)
    y, _, _ = solver.postprocess(fn, y, None, args, options, st, tags, result)
    status = jnp.where(
        result == ok,
        jnp.where(term, 0, 1),
        jnp.where(result == optx.RESULTS.nonfinite, 2, 3),
    ).astype(jnp.int32)
    if not return_residual:
        return y, status, k, history
    r = st.f_info.residual if from_state else residual(y, args)
    return y, status, k, history, r


STATUS = ("successful", "max_steps_reached", "nonfinite", "failed")
"""Names of `solve`'s status codes."""


def blur_matrix(resolution: int, sigma: float, dtype) -> jnp.ndarray:
    """`(R, R)` Gaussian blur (σ in pixels, rows summing to 1, edge renormalised): `B @ img @ Bᵀ`."""
    resolution = check_int("resolution", resolution, minimum=1)
    if not sigma >= 0:
        raise ValueError(f"sigma must be >= 0 (pixels), got {sigma}")
    return jnp.asarray(host_blur_matrix(resolution, sigma), dtype)


def host_blur_matrix(resolution: int, sigma: float) -> np.ndarray:
    """`blur_matrix` in float64 numpy (host code: no JAX operation to compile)."""
    if sigma == 0:
        return np.eye(resolution)
    i = np.arange(resolution, dtype=np.float64)
    w = np.exp(-0.5 * ((i[:, None] - i[None, :]) / sigma) ** 2)
    return w / np.sum(w, axis=1, keepdims=True)


def blur(image, matrix):
    """Apply a separable `blur_matrix` to an `(R, R)` image."""
    return matrix @ image @ matrix.T
