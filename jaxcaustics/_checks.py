"""Argument checks that run before any work, on concrete values only.

Inside `jax.jit`/`grad` tracing the values are abstract; the checks then skip what they
cannot see (shapes are still checked) and the caller is responsible for valid values.
"""

from __future__ import annotations

import numpy as np
import jax


def concrete(x):
    """`x` as a numpy array, or `None` when it is a tracer (inside jit/grad/vmap)."""
    if isinstance(x, jax.core.Tracer):
        return None
    try:
        return np.asarray(x)
    except Exception:  # noqa: BLE001 - anything that is not concrete
        return None


def check_square_field(name: str, x) -> None:
    """Raise unless `x` is a 2-D square array of at least 2×2 finite values."""
    shape = np.shape(x)
    if len(shape) != 2:
        raise ValueError(f"{name} must be a 2-D (N, N) array, got shape {shape}")
    if shape[0] != shape[1]:
        raise ValueError(f"{name} must be square (N, N), got shape {shape}")
    if shape[0] < 2:
        raise ValueError(f"{name} must be at least 2×2, got shape {shape}")
    check_finite(name, x)


def check_finite(name: str, x) -> None:
    """Raise if a concrete `x` holds NaN or Inf."""
    c = concrete(x)
    if c is not None and not np.all(np.isfinite(c)):
        raise ValueError(f"{name} must be finite, found {int(np.sum(~np.isfinite(c)))} NaN/Inf values")


def check_positive(name: str, x) -> None:
    """Raise if a concrete `x` has a value that is not > 0 (or not finite)."""
    check_finite(name, x)
    c = concrete(x)
    if c is not None and np.any(c <= 0):
        raise ValueError(f"{name} must be > 0, got {c if c.size < 8 else c.min()}")


def check_choice(name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {tuple(choices)}, got {value!r}")
