"""Small helpers shared by the caustic kernels (`caustics`, `footprint`, `_splat`).

- `materialized`: compute values once into buffers that later kernels read. XLA CPU
  duplicates cheap elementwise producers into every consumer fusion (and drops
  `optimization_barrier`); the copies may round differently (FMA), so a pixel index floored in
  one copy can disagree with weights computed in another. A conditional is a boundary XLA does
  not fuse across.
- `scatter_add`: a flat scatter-add with in-bounds indices (callers guarantee them).
- `cell_corners` / `cell_mean` / `cell_area`: the cells of an `(N+1, N+1)` corner lattice;
  `cell_corners_transpose`, the transpose of `cell_corners`.
- `linear_call`: a linear map with a hand-written transpose (forward mode runs the map,
  reverse mode its transpose), for tangents whose automatic transpose is slow;
  `abstract_eval`, the shape rule of such equinox primitives (also `water_adjoint`'s).
"""

from __future__ import annotations

import contextlib
import contextvars

import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
from jax import lax
from jax._src.interpreters import batching as _batching  # (batch_jaxpr: which outputs a map batches)
from jax.interpreters import ad, batching

_DN = lax.ScatterDimensionNumbers(
    update_window_dims=(), inserted_window_dims=(0,), scatter_dims_to_operand_dims=(0,)
)


def materialized(fn, predicate, *args):
    """`fn(*args)`, computed once into buffers (see the module docstring).

    `predicate` is a traced boolean, true for valid input and never a constant XLA could fold;
    where it is false (invalid input) the result is NaN (zeros for integers).
    """
    shapes = jax.eval_shape(fn, *args)

    def fallback(*_):
        def fill(s):
            return jnp.full(s.shape, jnp.nan if jnp.issubdtype(s.dtype, jnp.floating) else 0, s.dtype)

        return jax.tree.map(fill, shapes)

    return lax.cond(predicate, fn, fallback, *args)


def scatter_add(image, index, values):
    """`image.ravel().at[index].add(values)` for flat, in-bounds `index` (any shape)."""
    return lax.scatter_add(
        image, index.reshape(-1, 1), values.reshape(-1), _DN,
        indices_are_sorted=False, unique_indices=False,
        mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS,
    )


def cell_corners(c):
    """Each cell's corners 00, 01, 10, 11 (z, x) of `(N+1, N+1)` corner values: four `(N, N)`."""
    return c[:-1, :-1], c[:-1, 1:], c[1:, :-1], c[1:, 1:]


def cell_corners_transpose(c00, c01, c10, c11):
    """The transpose of `cell_corners`: four `(N, N)` arrays added into the `(N+1, N+1)`
    corners they were read from."""
    z = jnp.zeros((), c00.dtype)

    def put(c, top, left):
        return lax.pad(c, z, ((top, 1 - top, 0), (left, 1 - left, 0)))

    return put(c00, 0, 0) + put(c01, 0, 1) + put(c10, 1, 0) + put(c11, 1, 1)


def cell_mean(c):
    """The mean of each cell's four corner values, `(N, N)`."""
    c00, c01, c10, c11 = cell_corners(c)
    return 0.25 * (c00 + c01 + c10 + c11)


def cell_area(x, z):
    """Signed area of each cell's quad (corners 00, 01, 11, 10) of `(N+1, N+1)` corner
    positions `(x, z)`, `(N, N)` (half the cross product of the diagonals; positive for a grid
    with x along columns and z along rows)."""
    x00, x01, x10, x11 = cell_corners(x)
    z00, z01, z10, z11 = cell_corners(z)
    return 0.5 * ((x11 - x00) * (z10 - z01) - (x10 - x01) * (z11 - z00))


_DN_WINDOWS = lax.ScatterDimensionNumbers(
    update_window_dims=(0, 1), inserted_window_dims=(), scatter_dims_to_operand_dims=(0, 1)
)


def scatter_add_windows(resolution: int, i0, j0, windows):
    """Add `(taps, taps)` windows into an `(R, R)` map at their top-left pixels `(i0, j0)`.

    **Arguments:** static `resolution` R; `i0, j0`, int32 window origins (any shape `S`);
    `windows`, `(taps, taps) + S` (row, column first: the cells' arrays stay contiguous, so
    that derivatives reduce over the window pixels by elementwise adds). Where `taps ≤ R` the
    origins must lie in `[0, R − taps]` (every window on the map; `footprint._axes` clamps
    them so): the windows go straight into the map. Otherwise (tiny maps) any origins are
    allowed: windows wholly off the map are dropped, and the caller must zero the window pixels
    past the map's edge.

    **Returns:** the `(R, R)` map, from one scatter of whole windows: on XLA CPU about twice as
    fast as `taps²` flat scatter-adds into a map that does not fit the cache, whose cost grows
    with the map's size at a fixed number of cells (measured at 512² → 1536²). Scattering into
    the map itself rather than into one padded by `taps` and cropped saves a pass over the map.
    """
    taps = windows.shape[0]
    r = resolution
    updates = windows.reshape(taps, taps, -1)
    if taps <= r:
        start = jnp.stack([i0, j0], -1)
        return lax.scatter_add(
            jnp.zeros((r, r), windows.dtype), start.reshape(-1, 2), updates, _DN_WINDOWS,
            indices_are_sorted=False, unique_indices=False,
            mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS,
        )
    pad = r + 2 * taps
    start = jnp.stack([jnp.clip(i0, -taps, r) + taps, jnp.clip(j0, -taps, r) + taps], -1)
    image = lax.scatter_add(
        jnp.zeros((pad, pad), windows.dtype), start.reshape(-1, 2), updates, _DN_WINDOWS,
        indices_are_sorted=False, unique_indices=False,
        mode=lax.GatherScatterMode.PROMISE_IN_BOUNDS,
    )
    return image[taps:taps + r, taps:taps + r]


def scatter_add_taps(resolution: int, i0, j0, windows):
    """`scatter_add_windows` as `taps²` flat scatter-adds, one per window pixel, each of
    contiguous `S`-shaped values: where the windows are computed by heavy elementwise code,
    this keeps that code vectorised over the cells (XLA CPU would otherwise transpose it into
    the window scatter's cell-major layout)."""
    taps = windows.shape[0]
    r = resolution
    image = jnp.zeros((r * r,), windows.dtype)
    for di in range(taps):
        for dj in range(taps):
            index = jnp.clip(i0 + di, 0, r - 1) * r + jnp.clip(j0 + dj, 0, r - 1)
            image = scatter_add(image, index, windows[di, dj])
    return image.reshape(r, r)


# --------------------------------------------------------------------------------------------
# Linear maps with a hand-written transpose


def linear_call(tangent_fn, cotangent_fn, statics, residuals, tangents, plain: bool = False):
    """`tangent_fn(statics, residuals, tangents)`, linear in `tangents`, as a primitive whose
    transpose is `cotangent_fn(statics, residuals, cotangents)`.

    **Arguments:** `tangent_fn`, `cotangent_fn`: module-level functions (they are static
    parameters of the primitive); `statics`: a tuple of static Python values; `residuals`,
    `tangents`: pytrees of arrays. `cotangent_fn(statics, residuals, cotangents, needed)`
    returns a pytree like `tangents`; `needed`, a pytree like it of Python bools, says which
    cotangents are wanted (the others may be anything of their shape: they are dropped).

    Called in a `custom_jvp` rule, this gives forward mode `tangent_fn` itself and reverse
    mode (`grad`, `linearize` + transpose) `cotangent_fn`: the way to replace JAX's
    transpose of a tangent (which on XLA CPU can be slow: gathers per scatter, elementwise
    chains recomputed in every stencil neighbour) while keeping `jvp`. `vmap` maps the
    functions; a tangent of the residuals (second order) is JAX's own JVP of `tangent_fn`.
    With static `plain`, `tangent_fn` is called as plain JAX code instead (see `forward_only`).
    """
    if plain:
        return tangent_fn(statics, residuals, tangents)
    # Every leaf an array (Python and literal scalars too): the primitive keeps non-array
    # leaves as static parameters, which must not carry (co)tangents.
    residuals, tangents = jax.tree_util.tree_map(jnp.asarray, (residuals, tangents))
    return eqxi.filter_primitive_bind(_linear_p, tangent_fn, cotangent_fn, statics, residuals, tangents)


_FORWARD_ONLY = contextvars.ContextVar("jaxcaustics_forward_only", default=False)


@contextlib.contextmanager
def forward_only():
    """Code traced inside this context promises forward mode only: `caustics.floor_caustics`
    (and `floor_flux`) called in it give their custom rules' tangents as plain JAX code
    (`linear_call(..., plain=True)`, no primitive), for tangents that are never transposed,
    such as a Jacobian built by `jax.jacfwd`. The same numbers; traced and lowered without
    the primitive's batching rule, which traces the map again: the droplet fits' stage
    programs traced in 4.5–4.9 s with the primitive against ~2 s without. The context is read
    once, when `floor_caustics` is called, into a static argument of its jitted program, so
    the two variants are separate programs (JAX caches the JVP of a jitted program per
    program); a reverse-mode pass over the plain variant still works (JAX's own transpose)."""
    token = _FORWARD_ONLY.set(True)
    try:
        yield
    finally:
        _FORWARD_ONLY.reset(token)


def forward_only_active() -> bool:
    """Whether the caller is inside `forward_only`."""
    return _FORWARD_ONLY.get()


def _linear_impl(tangent_fn, cotangent_fn, statics, residuals, tangents):
    return tangent_fn(statics, residuals, tangents)


def _to_struct(x):
    if isinstance(x, jax.core.ShapedArray):
        return jax.ShapeDtypeStruct(x.shape, x.dtype)
    return x


def abstract_eval(fn):
    """The abstract evaluation rule (`eqxi.create_vprim`) of a primitive that computes
    `fn(*inputs)`: the shapes and dtypes `fn` gives for the inputs' (by `eqx.filter_eval_shape`)."""

    @eqxi.filter_primitive_def
    def rule(*inputs):
        inputs = jax.tree_util.tree_map(_to_struct, inputs)
        out = eqx.filter_eval_shape(fn, *inputs)
        return jax.tree_util.tree_map(lambda s: jax.core.ShapedArray(s.shape, s.dtype), out)

    return rule


_linear_abstract = abstract_eval(_linear_impl)


def _is_float(x):
    return jnp.issubdtype(jnp.result_type(x), jnp.inexact)


@eqxi.filter_primitive_jvp
def _linear_jvp(primals, tangents):
    tangent_fn, cotangent_fn, statics, residuals, lin = primals
    t_res, t_lin = tangents[3], tangents[4]
    out = eqxi.filter_primitive_bind(_linear_p, *primals)
    t_out = None
    if any(t is not None for t in jax.tree_util.tree_leaves(t_lin)):
        t_lin = jax.tree_util.tree_map(
            lambda t, x: jnp.zeros_like(x) if t is None else t, t_lin, lin, is_leaf=lambda t: t is None
        )
        t_out = eqxi.filter_primitive_bind(_linear_p, tangent_fn, cotangent_fn, statics, residuals, t_lin)
    leaves, tree = jax.tree_util.tree_flatten(residuals)
    t_leaves = jax.tree_util.tree_flatten(t_res, is_leaf=lambda t: t is None)[0]
    where = [i for i, (x, t) in enumerate(zip(leaves, t_leaves)) if t is not None and _is_float(x)]
    if where:  # second order: JAX's own JVP of the map in its residuals

        def f(*floats):
            full = list(leaves)
            for i, v in zip(where, floats):
                full[i] = v
            return tangent_fn(statics, jax.tree_util.tree_unflatten(tree, full), lin)

        t2 = jax.jvp(f, tuple(leaves[i] for i in where), tuple(t_leaves[i] for i in where))[1]
        t_out = t2 if t_out is None else jax.tree_util.tree_map(jnp.add, t_out, t2)
    return out, t_out


@eqxi.filter_primitive_transpose(materialise_zeros=True)
def _linear_transpose(inputs, cts_out):
    tangent_fn, cotangent_fn, statics, residuals, lin = inputs
    undefined = lambda x: isinstance(x, ad.UndefinedPrimal)  # noqa: E731
    for x in jax.tree_util.tree_leaves(residuals, is_leaf=undefined):
        assert not undefined(x), "linear_call: a residual is a linear input"
    needed = jax.tree_util.tree_map(undefined, lin, is_leaf=undefined)
    cts = cotangent_fn(statics, residuals, cts_out, needed)

    # Inputs that were arrays when bound can come back as literals (constants folded into the
    # jaxpr), which `filter_primitive_transpose` would count as static: give those a zero.
    def other(x):
        return None if eqx.is_array(x) else jnp.zeros(jnp.shape(x), jnp.result_type(x))

    cts = jax.tree_util.tree_map(lambda x, c: c if undefined(x) else other(x), lin, cts, is_leaf=undefined)
    return None, None, jax.tree_util.tree_map(lambda _: None, statics), jax.tree_util.tree_map(other, residuals), cts


_linear_p = eqxi.create_vprim(
    "jaxcaustics_linear", eqxi.filter_primitive_def(_linear_impl), _linear_abstract, _linear_jvp,
    _linear_transpose,
)


def _linear_batch(axis_data, inputs, batch_axes, **params):
    """`vmap`: the same primitive over the functions mapped, outputs batched exactly where
    they depend on a batched input (as JAX batches the primal the rule belongs to), and the
    transpose summing the batch out of the cotangent of an unbatched tangent."""
    dynamic = iter(range(len(inputs)))
    flat = [next(dynamic) if x is _MISSING else x for x in params["static"]]
    tangent_fn, cotangent_fn, statics, residuals, tangents = jax.tree_util.tree_unflatten(
        params["treedef"], flat)
    # `residuals`, `tangents`: trees of input positions (every leaf is an array, `linear_call`).
    moved = [x if b is None else jnp.moveaxis(x, b, 0) for x, b in zip(inputs, batch_axes)]
    axis = lambda i: None if batch_axes[i] is None else 0  # noqa: E731
    res_axes, lin_axes = (jax.tree_util.tree_map(axis, t) for t in (residuals, tangents))
    res, lin = (jax.tree_util.tree_map(lambda i: moved[i], t) for t in (residuals, tangents))

    # The inputs are the residuals' leaves, then the tangents' (`linear_call`).
    structure = jax.tree_util.tree_structure((residuals, tangents))

    def fn(*xs):
        return tangent_fn(statics, *jax.tree_util.tree_unflatten(structure, xs))

    unbatched = _structs(list(range(len(inputs))), inputs, batch_axes)
    closed = jax.make_jaxpr(lambda *xs: jax.tree_util.tree_leaves(fn(*xs)))(*unbatched)
    _, out_batched = _batching.batch_jaxpr(closed, axis_data, [b is not None for b in batch_axes], False)
    out_tree = jax.tree_util.tree_structure(jax.eval_shape(fn, *unbatched))
    out_axes = jax.tree_util.tree_unflatten(out_tree, [0 if b else None for b in out_batched])
    mapped = (tangent_fn, cotangent_fn, statics, res_axes, lin_axes, out_axes, axis_data.size)
    out = linear_call(_mapped_tangent, _mapped_cotangent, mapped, res, lin)
    return params["flatten"](out), [0 if b else None for b in out_batched]


def _structs(tree, inputs, batch_axes):
    def one(i):
        shape = list(jnp.shape(inputs[i]))
        if batch_axes[i] is not None:
            del shape[batch_axes[i]]
        return jax.ShapeDtypeStruct(tuple(shape), inputs[i].dtype)

    return jax.tree_util.tree_map(one, tree)


def _mapped_tangent(mapped, residuals, tangents):
    tangent_fn, _, statics, res_axes, lin_axes, out_axes, size = mapped
    fn = lambda r, t: tangent_fn(statics, r, t)  # noqa: E731
    return jax.vmap(fn, in_axes=(res_axes, lin_axes), out_axes=out_axes, axis_size=size)(residuals, tangents)


def _mapped_cotangent(mapped, residuals, cts, needed):
    _, cotangent_fn, statics, res_axes, lin_axes, out_axes, size = mapped
    fn = lambda r, c: cotangent_fn(statics, r, c, needed)  # noqa: E731

    # The cotangent of an unbatched output goes to one member of the batch (the map is linear):
    # given to each, the sum below would count it `size` times.
    def batch(c, a):
        return c if a is not None else jnp.zeros((size,) + c.shape, c.dtype).at[0].set(c)

    cts = jax.tree_util.tree_map(batch, cts, out_axes, is_leaf=lambda a: a is None)
    out = jax.vmap(fn, in_axes=(res_axes, 0), out_axes=0, axis_size=size)(residuals, cts)
    return jax.tree_util.tree_map(lambda c, a: c if a is not None else jnp.sum(c, 0), out, lin_axes,
                                  is_leaf=lambda a: a is None)


_MISSING = eqxi.filter_primitive_bind.__globals__["_missing_dynamic"]  # (equinox's placeholder)
batching.fancy_primitive_batchers[_linear_p] = _linear_batch
