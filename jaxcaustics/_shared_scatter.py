"""A flat scatter-add whose `vmap` over values with shared indices keeps the batch contiguous.

`scatter_add_shared(image, index, values)` is `image.ravel().at[index].add(values)` for flat,
in-bounds `index` (as `_kernels.scatter_add`). The difference is its batching rule. Forward-mode
Jacobians (`jax.jacfwd`: a `vmap` of tangents) scatter `T` tangent maps at indices that only
the primal decides. JAX's own rule for such a scatter makes the batch a window dimension at
the front: each index then adds `T` values `R²` elements apart in a `(T, R²)` map, and XLA CPU
first copies the values into cell-major order. This rule puts the batch last instead: one
scatter of contiguous `T`-vectors into an `(R², T)` map, transposed once at the end. Where the
indices themselves are batched it falls back to JAX's rule.

It is linear in `image` and `values`: its JVP is itself, its transpose the identity and a gather.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax
from jax.extend.core import Primitive
from jax.interpreters import ad, batching, mlir

_FLAT = lax.ScatterDimensionNumbers(
    update_window_dims=(), inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0,)
)
_TRAILING_BATCH = lax.ScatterDimensionNumbers(
    update_window_dims=(1,), inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0,)
)
_MODE = lax.GatherScatterMode.PROMISE_IN_BOUNDS


def _scatter(image, index, values):
    return lax.scatter_add(image, index.reshape(-1, 1), values.reshape(-1), _FLAT,
                           indices_are_sorted=False, unique_indices=False, mode=_MODE)


_p = Primitive("jaxcaustics_scatter_add_shared")
_p.def_impl(_scatter)
_p.def_abstract_eval(lambda image, index, values: jax.core.ShapedArray(image.shape, image.dtype))
mlir.register_lowering(_p, mlir.lower_fun(_scatter, multiple_results=False))


def scatter_add_shared(image, index, values):
    """`image.ravel().at[index].add(values)`: `image` `(P,)`, flat in-bounds int32 `index`
    and `values` of one shape. Returns `(P,)`."""
    return _p.bind(image, index, values.astype(image.dtype))


def _batch(args, dims):
    image, index, values = args
    d_image, d_index, d_values = dims
    if d_index is not None:  # indices differ per member: JAX's own rule
        size = index.shape[d_index]
        axes = dims
        return jax.vmap(_scatter, in_axes=axes, axis_size=size)(image, index, values), 0
    size = (image.shape[d_image] if d_image is not None
            else values.shape[d_values])
    if d_image is None:
        image = jnp.broadcast_to(image[:, None], (image.shape[0], size))
    else:
        image = jnp.moveaxis(image, d_image, -1)
    if d_values is None:
        values = jnp.broadcast_to(values[..., None], values.shape + (size,))
    else:
        values = jnp.moveaxis(values, d_values, -1)
    out = lax.scatter_add(image, index.reshape(-1, 1), values.reshape(-1, size), _TRAILING_BATCH,
                          indices_are_sorted=False, unique_indices=False, mode=_MODE)
    return out, 1


batching.primitive_batchers[_p] = _batch


def _jvp(primals, tangents):
    image, index, values = primals
    t_image, _, t_values = tangents
    t_image = ad.instantiate_zeros(t_image)
    t_values = ad.instantiate_zeros(t_values)
    return _p.bind(image, index, values), _p.bind(t_image, index, t_values)


ad.primitive_jvps[_p] = _jvp


def _transpose(ct, image, index, values):
    assert not ad.is_undefined_primal(index)
    ct = ad.instantiate_zeros(ct)
    ct_image = ct if ad.is_undefined_primal(image) else None
    ct_values = None
    if ad.is_undefined_primal(values):
        ct_values = ct.at[index].get(mode="promise_in_bounds").reshape(values.aval.shape)
    return ct_image, None, ct_values


ad.primitive_transposes[_p] = _transpose
