"""Gradients of the water time loop: the tangent scheme forward, the adjoint scheme backward.

`simulate` is linear in the initial state and in the droplets' profiles (drops enter
additively). In two-level form, with the carry `(h_prev, h)` and `A = (1 + λ) I + λk·L`
(`L` the 5-point Laplacian, symmetric for both boundaries), one update is::

    (h_prev, h) ← (h, A h − λ h_prev)

Its transpose maps the cotangents `(p, q)` of `(h_prev, h)` to `(−λ q, p + A q)`; writing
`p = −λ q_prev` this is `(q_prev, q) ← (q, A q − λ q_prev)`: **the same update**, run backwards
in time. So the vector–Jacobian product of `simulate` with respect to the initial state and
the drops is the adjoint scheme run through the same fused kernel
(`water_kernel._levels_steps`), seeded by the cotangents of the final state, with those of
the saved frames added to `q` at their times, and read out (`p + q`, pulled back through
`drop_profile`) at the steps where drops fell. It stores nothing per step: memory does not grow with `steps`.

How it is wired (so that every transformation keeps working: `jvp`/`jacfwd`, `grad`,
`linearize` + transpose as optimistix uses them, `vmap`, second order):

- `evolve` is a `jax.custom_jvp` (symbolic zeros). Its tangent with respect to `(h, v)` and
  the drops' centres/radii/strengths is `water_tangent_p` applied to those tangents: a linear
  primitive whose implementation is the forward scheme (forward mode costs one extra run)
  and whose transpose rule is the adjoint scheme above (reverse mode costs one extra run).
- The coefficients `k`, `λ` are different: their cotangents accumulate `⟨q_{t+1}, ∂A/∂k h_t⟩`
  along the run and need the forward trajectory. Running the scheme backwards to recover it
  is unstable for `λ < 1` (it amplifies by up to `1/λ` per step), so only when `k` or `λ`
  carries a tangent does the rule differentiate the time loop by plain autodiff, which is
  block-checkpointed (`O(sqrt(steps))` states, `water_kernel._advance`).
- Drop fall times (`Drops.step`) are integers: not differentiable (as before); fractional
  fall times are modelled by weighting strengths (`inverse.model`).
"""

from __future__ import annotations

import functools
import math

import equinox.internal as eqxi
import jax
import jax.numpy as jnp
from jax.interpreters import ad

from . import drop_fields, water, water_kernel
from ._kernels import abstract_eval


def _plain(boundary, steps, save_every, h, v, k, lam, drops, start, packed=False):
    """The time loop itself (`water_kernel._evolve`) with the drops' profiles as added fields.

    `packed`: the fast layout of the forward kernel (`water_kernel._to_levels`); the default
    (`False`) is the layout whose plain reverse-mode autodiff is fast (the `k`, `λ`
    cotangents), the same numbers bit for bit."""
    if drops is None:
        return water_kernel._evolve(h, v, k, lam, boundary, steps, save_every, start, None,
                                    None, packed)
    center, radius, strength, when = drops
    n, dtype = h.shape[0], h.dtype

    def field(t):
        return drop_fields.drops_at(n, when, t, center, radius, strength, dtype)

    return water_kernel._evolve(h, v, k, lam, boundary, steps, save_every, start, when, field,
                                packed)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 2))
def evolve(boundary, steps, save_every, h, v, k, lam, drops, start):
    """`simulate`'s time loop on arrays, with the gradient rules of this module.

    **Arguments:** static `boundary`, `steps`, `save_every` (as `simulate`); `h`, `v` `(N, N)`;
    scalars `k`, `λ` of the state's dtype; `drops` `None` or `(center (M, 2), radius (M,),
    strength (M,), step (M,) int)`; `start` int32 scalar.

    **Returns:** `(h, v)`, or `(h, v, frames)` with `frames` `(steps // save_every, N, N)`.
    """
    return _plain(boundary, steps, save_every, h, v, k, lam, drops, start, packed=True)


def _is_zero(t):
    return t is None or isinstance(t, jax.custom_derivatives.SymbolicZero)


def _materialise(t, primal):
    return jnp.zeros_like(primal) if _is_zero(t) else t


def _evolve_jvp(boundary, steps, save_every, primals, tangents):
    h, v, k, lam, drops, start = primals
    th, tv, tk, tlam, tdrops, _ = tangents
    if _is_zero(tk) and _is_zero(tlam):
        out, t_out = _plain(boundary, steps, save_every, *primals, packed=True), None
    else:  # the coefficients need the forward trajectory: checkpointed autodiff (module doc)
        out, t_out = jax.jvp(
            lambda k, lam: _plain(boundary, steps, save_every, h, v, k, lam, drops, start),
            (k, lam),
            (_materialise(tk, k), _materialise(tlam, lam)),
        )
    lin = [th, tv] + ([] if drops is None else list(tdrops[:3]))
    if not all(_is_zero(t) for t in lin):
        t_drops = None
        if drops is not None:
            t_drops = tuple(_materialise(t, x) for t, x in zip(tdrops[:3], drops[:3]))
        t_lin = eqxi.filter_primitive_bind(
            water_tangent_p, boundary, steps, save_every, k, lam, drops, start,
            _materialise(th, h), _materialise(tv, v), t_drops,
        )
        t_out = t_lin if t_out is None else jax.tree_util.tree_map(jnp.add, t_out, t_lin)
    if t_out is None:
        t_out = jax.tree_util.tree_map(jnp.zeros_like, out)
    return out, t_out


evolve.defjvp(_evolve_jvp, symbolic_zeros=True)


# --------------------------------------------------------------------------------------------
# The linear primitive: tangent scheme forward, adjoint scheme as its transpose


def _tangent(boundary, steps, save_every, k, lam, drops, start, th, tv, tdrops):
    """Forward mode: the scheme applied to the tangents `(ṫh, ṫv)`, adding the drops' profile
    tangents `∂profile/∂(c, r, s) · (ċ, ṙ, ṡ)` where they fall. Linear in `(th, tv, tdrops)`."""
    if drops is None:
        return water_kernel._evolve(th, tv, k, lam, boundary, steps, save_every, start, None, None)
    center, radius, strength, when = drops
    n, dtype = th.shape[0], th.dtype

    def field(t):
        def profiles(c, r, s):
            return drop_fields.drops_at(n, when, t, c, r, s, dtype)

        return jax.jvp(profiles, (center, radius, strength), tdrops)[1]

    return water_kernel._evolve(th, tv, k, lam, boundary, steps, save_every, start, when, field)


def _adjoint(boundary, steps, save_every, k, lam, drops, start, ct_h, ct_v, ct_frames):
    """Reverse mode: the cotangents of the initial `(h, v)` and of the drops' `(center, radius,
    strength)` from those of the outputs (`ct_frames` `(F, N, N)` or `None`), by the adjoint
    scheme run from the last update back to the first. Memory independent of `steps`."""
    n, dtype = ct_h.shape[0], ct_h.dtype
    when = None if drops is None else drops[3]

    def read(acc, levels, t):
        """Pull the cotangent `q − λ q_prev` of the fields added at step `t` (from `levels`, a
        `water_kernel._to_levels` carry, read only where a drop fell) back to the drops' parameters;
        accumulate into `acc`."""

        def pull(acc):
            center, radius, strength, _ = drops
            qp, q = water_kernel._from_levels(levels)
            dbar = q - lam * qp

            g = drop_fields.drops_pullback(n, when, t, center, radius, strength, dbar, dtype)
            return jax.tree_util.tree_map(jnp.add, acc, g)

        return jax.lax.cond(jnp.any(when == t), pull, lambda acc: acc, acc)

    def segment(p, q, acc, m: int, t_end):
        """Reverse the `m` updates that end at absolute step `t_end` (explicit `(p, q)` form on
        entry and exit; two-level `(q_prev, q)` with `p = −λ q_prev` inside)."""
        if m == 0:
            return p, q, acc
        lq = water._laplacian(q, boundary)
        qp, q = q, (p + q) + lam * (q + k * lq)  # (p, q) ← (−λ q, p + A q)
        if when is not None:
            acc = read(acc, (qp, q), t_end - 1)
        qp, q, acc = _retreat(qp, q, acc, k, lam, boundary, m - 1, t_end - 1, when, read)
        return -lam * qp, q, acc

    acc = None if drops is None else tuple(jnp.zeros_like(x) for x in drops[:3])
    p, q = -ct_v, ct_h + ct_v
    if save_every is None:
        p, q, acc = segment(p, q, acc, steps, start + steps)
    else:
        n_frames = steps // save_every
        p, q, acc = segment(p, q, acc, steps - n_frames * save_every, start + steps)

        def frame(carry, xs):
            p, q, acc = carry
            ct, t_end = xs
            return segment(p, q + ct.astype(dtype), acc, save_every, t_end), None

        t_ends = start + (jnp.arange(n_frames, dtype=jnp.int32) + 1) * save_every
        (p, q, acc), _ = jax.lax.scan(frame, (p, q, acc), (ct_frames, t_ends), reverse=True)
    return p + q, -p, acc


def _retreat(qp, q, acc, k, lam, boundary, steps: int, t_top, when, read):
    """Reverse `steps` updates in two-level form from absolute step `t_top` down to
    `t_top − steps`, calling `read(acc, levels, t)` after reversing update `t` where a drop
    fell. Fused in chunks of reversed updates through the forward kernel and its layout
    (`water_kernel._to_levels`, `water_kernel._levels_steps`); a chunk with a drop at any of
    its steps takes single steps (`lax.cond`), as `water_kernel._advance_levels`."""
    if steps == 0:
        return qp, q, acc
    c = water_kernel._to_levels(qp, q, boundary, steps)
    fuse = water_kernel._chunk(c)

    def single(cc, t):  # reverse update t, then read the drops that fell at t
        c, acc = cc
        c = water_kernel._levels_steps(c, k, lam, boundary, 1)
        if when is not None:
            acc = read(acc, c, t)
        return c, acc

    def singles(cc, t_hi, count):  # reverse updates t_hi − 1, …, t_hi − count (one body)
        def body(ct, _):
            return (single(ct[0], ct[1] - 1), ct[1] - 1), None

        return jax.lax.scan(body, (cc, t_hi), None, length=count)[0][0]

    def chunk(cc, t_hi):  # reverse updates t_hi − 1, …, t_hi − fuse
        def fast(cc):
            return water_kernel._levels_steps(cc[0], k, lam, boundary, fuse), cc[1]

        if when is None:
            return fast(cc)
        falls = jnp.any((when >= t_hi - fuse) & (when < t_hi))
        return jax.lax.cond(falls, lambda cc: singles(cc, t_hi, fuse), fast, cc)

    def run(cc, t, count):  # `count` chunks; without conditionals where no drop fell
        def body(ct, _):
            return (chunk(ct[0], ct[1]), ct[1] - fuse), None

        def per_chunk(ct):
            return jax.lax.scan(body, ct, None, length=count)[0]

        def fused(ct):
            (c, acc), t = ct
            c, t = water_kernel._fused_chunks((c, t), count, fuse, -1, steps_fn)
            return (c, acc), t

        if when is None:
            return fused((cc, t))
        falls = jnp.any((when >= t - count * fuse) & (when < t))
        return jax.lax.cond(falls, per_chunk, fused, (cc, t))

    steps_fn = functools.partial(water_kernel._levels_steps, k=k, lam=lam, boundary=boundary)
    chunks, rest = divmod(steps, fuse)
    cc, t = (c, acc), jnp.asarray(t_top, jnp.int32)
    # Step indices are carried, not scanned over as arrays: nothing grows with `steps`.
    # Blocks of √chunks chunks: one conditional per block (`water_kernel._fused_chunks`).
    if chunks:
        block = max(1, math.isqrt(chunks))
        n_blocks, tail = divmod(chunks, block)
        cc, t = jax.lax.scan(lambda ct, _: (run(*ct, block), None), (cc, t), None, length=n_blocks)[0]
        if tail:
            cc, t = run(cc, t, tail)
    if rest:
        cc = singles(cc, t, rest)
    c, acc = cc
    qp, q = water_kernel._from_levels(c)
    return qp, q, acc


def _split(inputs):
    (boundary, steps, save_every, k, lam, drops, start, th, tv, tdrops) = inputs
    return (boundary, steps, save_every, k, lam, drops, start), (th, tv, tdrops)


_abstract_eval = abstract_eval(_tangent)


@eqxi.filter_primitive_jvp
def _tangent_jvp(primals, tangents):
    """Linear in `(th, tv, tdrops)`; tangents of the other (non-linear) inputs — second order —
    go through plain autodiff of `_tangent`."""
    nonlin, lin = _split(primals)
    t_nonlin, t_lin = _split(tangents)
    out = eqxi.filter_primitive_bind(water_tangent_p, *primals)
    t_out = None
    if any(t is not None for t in jax.tree_util.tree_leaves(t_lin)):
        t_lin = jax.tree_util.tree_map(
            lambda t, x: (None if x is None else jnp.zeros_like(x)) if t is None else t,
            t_lin, lin,
            is_leaf=lambda t: t is None,
        )
        t_out = eqxi.filter_primitive_bind(water_tangent_p, *nonlin, *t_lin)
    _, _, _, k, lam, drops, start = nonlin
    _, _, _, tk, tlam, tdrops, _ = t_nonlin
    diff = [k, lam] + ([] if drops is None else list(drops[:3]))
    t_diff = [tk, tlam] + ([None] * 3 if tdrops is None else list(tdrops[:3]))
    if drops is None:
        t_diff = t_diff[:2]
    if any(t is not None for t in t_diff):
        t_diff = [jnp.zeros_like(x) if t is None else t for t, x in zip(t_diff, diff)]

        def f(k, lam, *dr):
            d = None if drops is None else (*dr, drops[3])
            return _tangent(*nonlin[:3], k, lam, d, start, *lin)

        t2 = jax.jvp(f, tuple(diff), tuple(t_diff))[1]
        t_out = t2 if t_out is None else jax.tree_util.tree_map(jnp.add, t_out, t2)
    return out, t_out


@eqxi.filter_primitive_transpose(materialise_zeros=True)
def _tangent_transpose(inputs, cts_out):
    nonlin, (th, tv, tdrops) = _split(inputs)
    for x in jax.tree_util.tree_leaves(nonlin, is_leaf=lambda x: isinstance(x, ad.UndefinedPrimal)):
        assert not isinstance(x, ad.UndefinedPrimal), "water tangent: non-linear input undefined"
    ct_frames = cts_out[2] if len(cts_out) == 3 else None
    ct_h, ct_v, ct_drops = _adjoint(*nonlin, cts_out[0], cts_out[1], ct_frames)

    def keep(x, ct):
        return ct if isinstance(x, ad.UndefinedPrimal) else None

    ct_th, ct_tv = keep(th, ct_h), keep(tv, ct_v)
    ct_td = None if tdrops is None else tuple(keep(x, c) for x, c in zip(tdrops, ct_drops))
    none = jax.tree_util.tree_map(lambda _: None, nonlin)
    return (*none, ct_th, ct_tv, ct_td)


water_tangent_p = eqxi.create_vprim(
    "water_tangent",
    eqxi.filter_primitive_def(_tangent),
    _abstract_eval,
    _tangent_jvp,
    _tangent_transpose,
)
"""Linear primitive: `simulate`'s tangent in the initial state and drops (see module doc)."""
