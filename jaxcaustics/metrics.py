"""Error measures between caustic maps (DESIGN.md) and box downsampling."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from ._checks import as_float_array, check_int, concrete


def _pair(a, b, names=("a", "b")):
    a = as_float_array(names[0], a, finite=False)
    b = as_float_array(names[1], b, finite=False)
    if a.shape != b.shape:
        raise ValueError(f"{names[0]} and {names[1]} must have the same shape (no broadcasting), "
                         f"got {a.shape} and {b.shape}")
    return a, b


def caustic_error(a, b) -> jnp.ndarray:
    """`‖a − b‖₂ / ‖b − 1‖₂`: the error relative to the reference caustic's own modulation
    (an all-ones guess scores 1.0). `b` is the reference; `a` and `b` have the same shape
    (any; no broadcasting), relative irradiance.

    A flat reference (`b` all ones) has no modulation and the error is undefined: a concrete
    one raises `ValueError`; under tracing the result is `inf` (or NaN where `a == b` too).
    This is the library's one caustic error (`inverse` and the benchmarks use it).
    """
    a, b = _pair(a, b)
    den = jnp.linalg.norm((b - 1).ravel())
    c = concrete(den)
    if c is not None and not c > 0:
        raise ValueError("b (the reference) is flat (all ones): its caustic modulation "
                         "‖b − 1‖ is 0, so the caustic error is undefined; use relative_error")
    return jnp.linalg.norm((a - b).ravel()) / den


def relative_error(a, b) -> jnp.ndarray:
    """Plain relative L2 error `‖a − b‖₂ / ‖b‖₂` (`b` is the reference, same shape as `a`)."""
    a, b = _pair(a, b)
    return jnp.linalg.norm((a - b).ravel()) / jnp.linalg.norm(b.ravel())


def box_downsample(a, factor: int) -> jnp.ndarray:
    """Mean over `factor × factor` blocks of the leading two axes: `(R, R, …)` → `(R/f, R/f, …)`.

    This is how maps at different resolutions compare (a pixel is the mean irradiance over its
    square)."""
    a = as_float_array("a", a, finite=False)
    f = check_int("factor", factor, minimum=1)
    if a.ndim < 2 or a.shape[0] % f or a.shape[1] % f:
        raise ValueError(f"a's first two axes {np.shape(a)[:2]} must be divisible by factor={f}")
    r0, r1 = a.shape[0] // f, a.shape[1] // f
    return a.reshape(r0, f, r1, f, *a.shape[2:]).mean(axis=(1, 3))
