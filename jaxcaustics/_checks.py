"""Argument checks that run before any work: one set for the whole library.

Every check raises `TypeError` for a wrong kind of value (None, a string where a number is
meant, a float where an integer is meant, a non-callable callback) and `ValueError` for a
value outside its range, with a message that names the argument and the bound.

*Type and shape* checks always run, also under `jax.jit`/`grad`/`vmap` tracing (shapes and
dtypes are known there). *Value* checks (finite, ranges) run on concrete values only: inside a
trace the values are abstract, the checks skip them and the caller is responsible for valid
values.

The helpers (all return the checked, converted value):

- `check_int(name, value, *, minimum=None, maximum=None) -> int`
- `check_grid_size(name, n, *, minimum=2) -> int` (`check_int` with `maximum=MAX_GRID_SIZE`)
- `as_float_array(name, x, *, shape=None, ndim=None, finite=True, max_abs=None, dtype=None)
  -> jax.Array`
- `check_scalar(name, x, *, gt=None, ge=None, lt=None, le=None, finite=True, dtype=None)
  -> jax.Array` (0-d)
- `check_choice(name, value, choices) -> str`
- `check_bool(name, value) -> bool`
- `check_callable(name, value, *, optional=True)`
"""

from __future__ import annotations

import math
import operator

import jax
import jax.numpy as jnp
import numpy as np

MAX_GRID_SIZE = 16384
"""Largest grid side `N` accepted for an `(N, N)` field: `N² ≈ 2.7·10⁸` cells (1 GiB per
float32 field; flat indices stay far below the int32 limit `2³¹`, reached at `N = 46341`)."""

MAX_FIELD_MAGNITUDE = 1e12
"""Largest `|value|` accepted in water fields (heights, velocities; world units): squares and
sums over up to `MAX_GRID_SIZE²` cells then stay finite in float32 (`≤ 3.4·10³⁸`)."""


def is_traced(x) -> bool:
    """`True` when `x` (or any leaf of it) is a JAX tracer (inside jit/grad/vmap)."""
    return any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def concrete(x):
    """`x` as a numpy array, or `None` when it is (or holds) a tracer or is not numeric."""
    if is_traced(x):
        return None
    try:
        return np.asarray(x)
    except Exception:  # noqa: BLE001 - anything that is not concrete
        return None


def _describe(value) -> str:
    return f"{value!r} ({type(value).__name__})" if not hasattr(value, "shape") else (
        f"{type(value).__name__} of shape {np.shape(value)} and dtype {getattr(value, 'dtype', '?')}"
    )


# --------------------------------------------------------------------------------------------
# Integers, booleans, choices, callables


def check_int(name: str, value, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """`value` as a Python `int`, refusing everything that is not an integer.

    Python and numpy integers (and 0-d integer arrays) pass; `bool`, floats (also `2.0`),
    strings, lists and traced values raise `TypeError`; values below `minimum` or above
    `maximum` raise `ValueError` naming the bound.
    """
    if isinstance(value, (bool, np.bool_)) or value is None or isinstance(value, (str, bytes)):
        raise TypeError(f"{name} must be an integer, got {_describe(value)}")
    if isinstance(value, jax.core.Tracer):
        raise TypeError(f"{name} must be a concrete (static) integer, got a traced value")
    dtype = getattr(value, "dtype", None)
    if dtype is not None and not np.issubdtype(dtype, np.integer):
        raise TypeError(f"{name} must be an integer, got {_describe(value)}")
    try:
        v = operator.index(value)
    except TypeError:
        raise TypeError(f"{name} must be an integer, got {_describe(value)}") from None
    if minimum is not None and v < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {v}")
    if maximum is not None and v > maximum:
        raise ValueError(f"{name} must be an integer <= {maximum}, got {v}")
    return v


def check_grid_size(name: str, n, *, minimum: int = 2) -> int:
    """A grid side `N` (`(N, N)` fields): an integer in `[minimum, MAX_GRID_SIZE]`."""
    return check_int(name, n, minimum=minimum, maximum=MAX_GRID_SIZE)


def check_bool(name: str, value) -> bool:
    """`value` as a Python `bool`; anything but `True`/`False` (numpy's too) raises `TypeError`
    (a string such as `"no"` is refused, not read as true)."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise TypeError(f"{name} must be True or False, got {_describe(value)}")


def check_choice(name: str, value, choices):
    """`value` if it is one of `choices` (strings): `TypeError` for a non-string, `ValueError`
    for an unknown option (never silently replaced by a default)."""
    choices = tuple(choices)
    if all(isinstance(c, str) for c in choices) and not isinstance(value, str):
        raise TypeError(f"{name} must be one of {choices}, got {_describe(value)}")
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value


def check_callable(name: str, value, *, optional: bool = True):
    """`value` if it is callable (or `None` when `optional`), else `TypeError`."""
    if value is None and optional:
        return None
    if not callable(value):
        raise TypeError(f"{name} must be callable{' or None' if optional else ''}, got {_describe(value)}")
    return value


# --------------------------------------------------------------------------------------------
# Float arrays and scalars


def _extremes(x) -> tuple[float, float]:
    """`(max, min)` of a numpy array as Python floats, `(0, 0)` if empty; NaN if any element is
    NaN (it propagates through both). Two reads and no temporaries: 5× faster than the exact
    passes over `isfinite` and `abs`, which `as_float_array` keeps for non-finite input."""
    if x.size == 0:
        return 0.0, 0.0
    return float(np.max(x)), float(np.min(x))


def as_float_array(name: str, x, *, shape=None, ndim=None, finite: bool = True,
                   max_abs: float | None = None, dtype=None) -> jax.Array:
    """`x` as a floating JAX array, with its kind, shape and (concrete) values checked.

    - `None`, strings, objects and non-numeric sequences raise `TypeError` naming `name`.
      Tuples and lists (also of traced scalars) are converted with `jnp.asarray` first.
    - Integer and boolean dtypes are converted to `dtype` (default: JAX's default float) —
      explicitly, so integer heights do not freeze the water; complex raises `TypeError`.
    - `shape` (a tuple, `-1` for any size) or `ndim` mismatches raise `ValueError` (always).
    - Concrete values: NaN/Inf raise `ValueError` when `finite`; `|x| > max_abs` raises
      `ValueError` (finite values that would overflow float32 work).
    """
    if x is None or isinstance(x, (str, bytes)):
        raise TypeError(f"{name} must be a number or an array of numbers, got {_describe(x)}")
    if not isinstance(x, (jax.Array, np.ndarray)):
        try:  # a tuple/list of traced scalars is a normal JAX input: stack it, then look
            x = jnp.asarray(x) if is_traced(x) else np.asarray(x)
        except Exception:  # noqa: BLE001
            raise TypeError(f"{name} must be a number or an array of numbers, got {_describe(x)}") from None
    kind = np.dtype(x.dtype).kind
    if kind not in "biuf":
        raise TypeError(f"{name} must be real numbers, got dtype {x.dtype}")
    if dtype is None:
        dtype = jnp.result_type(x) if kind == "f" else jnp.result_type(float)
    if ((kind == "f" and finite) or max_abs is not None) and not is_traced(x):
        c = np.asarray(x)
        hi, lo = _extremes(c)
        all_finite = math.isfinite(hi) and math.isfinite(lo)
        if kind == "f" and finite and not all_finite:
            raise ValueError(f"{name} must be finite, found {int(np.sum(~np.isfinite(c)))} NaN/Inf values")
        if c.size and (max_abs is not None or finite):
            big = max(hi, -lo) if all_finite else float(np.max(np.abs(np.where(np.isfinite(c), c, 0))))
            if max_abs is not None and big > max_abs:
                raise ValueError(f"{name} must satisfy |{name}| <= {max_abs:g}, got {big:g}")
            limit = float(jnp.finfo(dtype).max)
            if finite and big > limit:
                raise ValueError(f"{name} must satisfy |{name}| <= {limit:g} (the {jnp.dtype(dtype).name} "
                                 f"range), got {big:g}")
    # (An array already of `dtype` is passed through: `jnp.asarray` would dispatch a conversion.)
    out = x if isinstance(x, jax.Array) and x.dtype == dtype else jnp.asarray(x, dtype)
    if ndim is not None and out.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimension(s), got shape {out.shape}")
    if shape is not None:
        shape = tuple(shape)
        if len(shape) != out.ndim or any(s not in (-1, t) for s, t in zip(shape, out.shape)):
            want = "(" + ", ".join("M" if s == -1 else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
            raise ValueError(f"{name} must have shape {want}, got {out.shape}")
    return out


def check_scalar(name: str, x, *, gt=None, ge=None, lt=None, le=None, finite: bool = True,
                 dtype=None) -> jax.Array:
    """`x` as a 0-d floating JAX array (`as_float_array` with `shape=()`), and — when concrete —
    inside the bounds `> gt`, `>= ge`, `< lt`, `<= le` (`ValueError` naming the bound; NaN
    always fails)."""
    out = as_float_array(name, x, shape=(), finite=finite, dtype=dtype)
    c = concrete(x)
    if c is not None:
        v = float(c)
        for ok, text in ((gt is None or v > gt, f"> {gt}"), (ge is None or v >= ge, f">= {ge}"),
                         (lt is None or v < lt, f"< {lt}"), (le is None or v <= le, f"<= {le}")):
            if not ok:
                raise ValueError(f"{name} must be {text}, got {v}")
    return out


# --------------------------------------------------------------------------------------------
# Older helpers (kept: other modules call them)


def check_square_field(name: str, x) -> None:
    """Raise unless `x` is a 2-D square array of at least 2×2 finite values."""
    shape = np.shape(x)
    if len(shape) != 2:
        raise ValueError(f"{name} must be a 2-D (N, N) array, got shape {shape}")
    if shape[0] != shape[1]:
        raise ValueError(f"{name} must be square (N, N), got shape {shape}")
    if shape[0] < 2:
        raise ValueError(f"{name} must be at least 2×2, got shape {shape}")
    if shape[0] > MAX_GRID_SIZE:
        raise ValueError(f"{name} must be at most {MAX_GRID_SIZE}×{MAX_GRID_SIZE}, got shape {shape}")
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
