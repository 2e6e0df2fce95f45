"""Error measures between caustic maps (DESIGN.md) and box downsampling."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def caustic_error(a, b) -> jnp.ndarray:
    """`‖a − b‖₂ / ‖b − 1‖₂`: the error relative to the reference caustic's own modulation
    (an all-ones guess scores 1.0). `b` is the reference."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"a and b must have the same shape, got {a.shape} and {b.shape}")
    return jnp.linalg.norm((a - b).ravel()) / jnp.linalg.norm((b - 1).ravel())


def relative_error(a, b) -> jnp.ndarray:
    """Plain relative L2 error `‖a − b‖₂ / ‖b‖₂` (`b` is the reference)."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    if a.shape != b.shape:
        raise ValueError(f"a and b must have the same shape, got {a.shape} and {b.shape}")
    return jnp.linalg.norm((a - b).ravel()) / jnp.linalg.norm(b.ravel())


def box_downsample(a, factor: int) -> jnp.ndarray:
    """Mean over `factor × factor` blocks of the leading two axes: `(R, R, …)` → `(R/f, R/f, …)`.

    This is how maps at different resolutions compare (a pixel is the mean irradiance over its
    square)."""
    a = jnp.asarray(a)
    if isinstance(factor, bool) or int(factor) != factor or factor < 1:
        raise ValueError(f"factor must be an integer >= 1, got {factor!r}")
    f = int(factor)
    if a.ndim < 2 or a.shape[0] % f or a.shape[1] % f:
        raise ValueError(f"a's first two axes {np.shape(a)[:2]} must be divisible by factor={f}")
    r0, r1 = a.shape[0] // f, a.shape[1] // f
    return a.reshape(r0, f, r1, f, *a.shape[2:]).mean(axis=(1, 3))
