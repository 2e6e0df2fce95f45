"""The fused time loop of `simulate`: the whole-grid kernels, the packed layout and the chunked
loop that adds scheduled fields (drops) between chunks.

Pure array code on `(h_prev, h)` levels (two-level/leapfrog form of `water`'s update, `v = h −
h_prev`); `water.simulate` checks the inputs and `water_adjoint` wires the gradients. The
adjoint scheme runs backwards in time through the same kernel (`_levels_steps`), so everything
here is shared by the forward run, the tangent run and the adjoint run.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax import lax


# Steps per scan iteration (`_advance_levels`'s chunks). Measured on the 2-core CPU (float32,
# side by side in one process, `jaxcaustics bench water` and one-off scripts): XLA CPU keeps one
# vectorised loop per update as long as every update's output leaves the loop body (here: the
# three levels of the rotation below); with more updates per block it fuses them into loops that
# recompute the stencil cone, and optimisation barriers are dropped. Measured slower: halo'd
# K-step blocks, in-place edge rows, `reduce_window`, a convolution, transposed column passes,
# a `dynamic_update_slice` into ghosted buffers (XLA CPU runs that fusion on one thread, as a
# scalar loop), and an output pad with hp read through a slice (not in place: two copies per
# step).
_FUSE = 3
_FUSE_UNPACKED = 2
"""Steps per chunk of the unpacked carry `(h_prev, h)` (periodic edges, short runs): two
fresh outputs per scan iteration are written in place; one would swap buffers (two copies)."""


def _leapfrog_clamped(hp, h, k, lam):
    """One update in two-level form on the whole `(N, N)` grid with reflecting (clamped) edges.

    Returns `(h, h_new)`. The neighbours are zero-padded shifts and a missing neighbour (the
    cell itself, for clamped edges) is folded into the centre weight `4 − #missing`. In the
    interior the operations and their order are those of the periodic update and of `step`'s
    `h + v` form up to `v` being rounded once more, as `h − hp`; at the edges
    `(h + dn + …) − 4h` becomes `dn + … − 3h` (a rounding difference). Used for runs shorter
    than one chunk; longer runs take the packed layout (`_packed_update`, the same numbers).
    """
    n0, n1 = h.shape
    z = jnp.zeros((), h.dtype)
    up = lax.pad(h[:-1], z, ((1, 0, 0), (0, 0, 0)))
    dn = lax.pad(h[1:], z, ((0, 1, 0), (0, 0, 0)))
    lf = lax.pad(h[:, :-1], z, ((0, 0, 0), (1, 0, 0)))
    rt = lax.pad(h[:, 1:], z, ((0, 0, 0), (0, 1, 0)))
    v = lam * ((h - hp) + k * (up + dn + lf + rt - _edge_weight(n0, n1, n1, h.dtype) * h))
    return h, h + v


def _edge_weight(n0, n1, width, dtype):
    """`4 − #missing neighbours` of the `(n0, n1)` grid's cells, shape `(n0, width)`
    (`width ≥ n1`; columns past `n1` as column `n1 − 1`'s right neighbour: unused)."""
    i = lax.broadcasted_iota(jnp.int32, (n0, 1), 0)
    j = lax.broadcasted_iota(jnp.int32, (1, width), 1)
    e = lambda b: b.astype(dtype)  # noqa: E731
    return 4 - e(i == 0) - e(i == n0 - 1) - e(j == 0) - e(j == n1 - 1)


def _leapfrog_periodic(hp, h, k, lam):
    """One update in two-level form on the whole periodic `(N, N)` grid: `(h, h_new)`."""
    lap = jnp.roll(h, 1, 0) + jnp.roll(h, -1, 0) + jnp.roll(h, 1, 1) + jnp.roll(h, -1, 1) - 4 * h
    v = lam * ((h - hp) + k * lap)
    return h, h + v


# The packed layout (reflecting edges). A level `(N, N)` is stored as `(N + 2, N + 1)`: zero
# margin rows 0 and N + 1 and a zero gap column N. Every neighbour is then a plain slice of the
# row-major buffer seen flat (left/right at offsets ∓1 land on the gap column at the edges, up
# and down on the margins), so the update's loop has no per-element selects or masked loads:
# the zero-padded shifts along the minor axis that `_leapfrog_clamped` takes compile to masked
# vector loads and cost about two thirds of its time. The output is padded with the margin rows
# (XLA fills them with a memset) and the gap column is zeroed by a select. Because the output
# pad reads the old level through a slice, an update cannot overwrite its `h_prev` in place;
# three levels rotate instead (`_levels_steps`): each update writes the buffer that no longer
# holds a live level, with no copies. Measured against `_leapfrog_clamped` side by side
# (one process, interleaved, load average ~12): 1.1–1.4× at 128²…1024², the same numbers bit
# for bit.


def _pack(x):
    """`(N, N)` → the packed `(N + 2, N + 1)` layout (zero margin rows and gap column)."""
    return jnp.pad(x, ((1, 1), (0, 1)))


def _unpack(x):
    """The packed `(N + 2, N + 1)` layout → `(N, N)`."""
    return x[1:-1, :-1]


def _packed_update(xp, x, k, lam):
    """One update (reflecting edges) in the packed layout: `h_new` from `h_prev = xp`, `h = x`,
    both `(N + 2, N + 1)`; the same operations in the same order as `_leapfrog_clamped`."""
    rows, width = x.shape
    n = rows - 2
    size = n * width
    flat, flatp = x.reshape(-1), xp.reshape(-1)

    def at(f, offset):  # the (N, N + 1) window of rows 1..N, shifted by `offset` flat elements
        return f[width + offset: width + offset + size].reshape(n, width)

    c, hp = at(flat, 0), at(flatp, 0)
    up, dn, lf, rt = at(flat, -width), at(flat, width), at(flat, -1), at(flat, 1)
    w = _edge_weight(n, n, width, x.dtype)
    v = lam * ((c - hp) + k * (up + dn + lf + rt - w * c))
    j = lax.broadcasted_iota(jnp.int32, (1, width), 1)
    z = jnp.zeros((), x.dtype)
    new = jnp.where(j < n, c + v, z)
    return lax.pad(new, z, ((1, 1, 0), (0, 0, 0)))


def _to_levels(hp, h, boundary, steps: int, packed: bool = True):
    """The time loops' carry for `steps` updates from `(h_prev, h)` `(N, N)`: `(hp, h)`, or for
    reflecting edges, runs of at least one chunk and `packed` the packed `(hp, h, scratch)`.

    `packed=False` is for reverse-mode autodiff of the loop (the `k`, `λ` cotangents): the
    transposes of the packed layout's flat slices and output pad (pads of the flat cotangent)
    ran 1.4–4× slower than those of the zero-padded shifts (`bench water`, 128²…1024²)."""
    if boundary == "periodic" or steps < _FUSE or not packed:
        return hp, h
    p = _pack(hp)
    return p, _pack(h), jnp.zeros_like(p)


def _from_levels(c):
    """`(h_prev, h)` `(N, N)` from a carry of `_to_levels`."""
    return c if len(c) == 2 else (_unpack(c[0]), _unpack(c[1]))


def _add_to_levels(c, d):
    """Add `d` `(N, N)` to both levels (a drop: `v = h − h_prev` unchanged)."""
    if len(c) == 3:
        d = _pack(d)
    return (c[0] + d, c[1] + d) + tuple(c[2:])


def _levels_steps(c, k, lam, boundary, count: int):
    """`count` whole-grid updates of a `_to_levels` carry: one stencil, one output per update.

    Every update's output must leave the enclosing loop body (as `_advance_levels`'s chunks do)
    for XLA to keep one fused loop per update; see `_FUSE`. Packed: `(P, Q, S) → (Q, new, P)`,
    so three updates map the buffers onto themselves.
    """
    for _ in range(count):
        if len(c) == 3:
            c = (c[1], _packed_update(c[0], c[1], k, lam), c[0])
        elif boundary == "periodic":
            c = _leapfrog_periodic(*c, k, lam)
        else:
            c = _leapfrog_clamped(*c, k, lam)
    return c


def _leapfrog_steps(hp, h, k, lam, boundary, count: int):
    """`count` updates of `(h_prev, h)` `(N, N)` in two-level form (the fused kernel)."""
    return _from_levels(_levels_steps(_to_levels(hp, h, boundary, count), k, lam, boundary,
                                      count))


def _chunk(c):
    """Steps per chunk for a `_to_levels` carry `c`.

    Longer chunks with drops (one `lax.cond` per chunk, which copies the carry) were measured
    no faster side by side at 128² × 60 and 256² × 305 steps (6 and 12 against 3; load ~16)."""
    return _FUSE if len(c) == 3 else _FUSE_UNPACKED


def _fused_chunks(ct, count: int, fuse: int, direction: int, steps_fn):
    """`count` chunks of `fuse` fused updates of the carry `c` of `ct = (c, t)`, no
    conditionals (a block of chunks where no drop falls); the step index `t` moves by
    `direction · count · fuse`. `steps_fn(c, count=…)` is `_levels_steps` with its
    coefficients bound.

    One `lax.cond` per block of chunks instead of one per chunk: each conditional copies the
    carry (the levels), which at 128² × 60 steps cost the forward run with drops ~0.15 ms of
    0.5 ms and its adjoint ~0.25 ms."""
    c, t = ct
    c = jax.lax.scan(lambda c, _: (steps_fn(c, count=fuse), None), c, None, length=count)[0]
    return c, t + direction * count * fuse


def _advance_levels(c, k, lam, boundary, steps: int, t0, when=None, field=None):
    """`steps` updates of a `_to_levels` carry from step index `t0`, adding scheduled fields;
    checkpointed in blocks.

    `when` `(M,)` integer steps (or `None`: nothing is added) and `field(t)` → `(N, N)`: before
    update `t` the field is added to both levels when `any(when == t)` (the drops' profiles; the
    tangent run passes their tangents), which leaves `v = h − h_prev` unchanged.
    Updates run in fused chunks of `_chunk(c)` steps; a chunk with a drop falling at any of its
    steps takes single steps instead (`lax.cond`), and a block of chunks (the checkpointed
    blocks below) where no drop falls runs without the chunks' conditionals
    (`_fused_chunks`). Under plain autodiff (only the `k`, `λ`
    cotangents use it, see `water_adjoint`) memory is `O(sqrt(steps))` states: the outer scan
    stores one state per block (the two levels, not the scratch) and each block's inner chunks
    are recomputed on the way back.
    """
    if steps == 0:
        return c
    fuse = _chunk(c)
    steps_fn = functools.partial(_levels_steps, k=k, lam=lam, boundary=boundary)

    def drop_in(c, t):
        if when is None:
            return c

        def add(c):
            return _add_to_levels(c, field(t).astype(c[1].dtype))

        return jax.lax.cond(jnp.any(when == t), add, lambda c: c, c)

    def single(c, t):
        return _levels_steps(drop_in(c, t), k, lam, boundary, 1)

    def singles(c, t, count):  # `count` single steps from step t (one compiled body)
        def body(ct, _):
            return (single(*ct), ct[1] + 1), None

        return jax.lax.scan(body, (c, t), None, length=count)[0][0]

    def chunk(c, t):
        # One `lax.cond` per chunk: a chunk with a drop at any of its steps takes single steps
        # (one scanned body), the others fuse. The drops' profiles (`field`) are then traced at
        # one place per loop, inside `singles`. Adding a drop at a chunk's first step before
        # the fused branch (a second `lax.cond` and a second copy of the profiles) made the
        # programs with drops larger (the 7-drop test gradient: 30 838 against 18 869 HLO
        # lines, 7.2 against 3.9 CPU-s to compile) and was not faster (128² × 60 steps, 3
        # drops, forward and gradient, side by side: 0.97–1.08×, the same numbers bit for bit).
        def fast(c):
            return _levels_steps(c, k, lam, boundary, fuse)

        if when is None:
            return fast(c)
        falls = jnp.any((when >= t) & (when < t + fuse))
        return jax.lax.cond(falls, lambda c: singles(c, t, fuse), fast, c)

    # Step indices are carried (not scanned over as arrays): nothing here grows with `steps`.
    # The packed scratch level is not carried between blocks (nor stored by checkpointing).
    def run(levels, t, count):
        c = levels + tuple(jnp.zeros_like(x) for x in scratch)

        def body(ct, _):
            return (chunk(ct[0], ct[1]), ct[1] + fuse), None

        def per_chunk(ct):
            return jax.lax.scan(body, ct, None, length=count)[0]

        if when is None:
            c, t = per_chunk((c, t))
        else:  # a block with no drop falling runs its chunks without their conditionals
            falls = jnp.any((when >= t) & (when < t + count * fuse))
            c, t = jax.lax.cond(falls, per_chunk, lambda ct: _fused_chunks(ct, count, fuse, 1, steps_fn), (c, t))
        return c[:2], t

    scratch = c[2:]
    t = jnp.asarray(t0, jnp.int32)
    chunks, rest = divmod(steps, fuse)
    if chunks:
        block = max(1, int(math.isqrt(chunks)))
        n_blocks, tail = divmod(chunks, block)
        block_fn = jax.checkpoint(functools.partial(run, count=block))
        levels, t = jax.lax.scan(lambda ct, _: (block_fn(*ct), None), (c[:2], t), None,
                                 length=n_blocks)[0]
        if tail:
            levels, t = run(levels, t, tail)
        c = levels + tuple(scratch)
    if rest:
        c = singles(c, t, rest)
    return c


def _advance(h, v, k, lam, boundary, steps: int, t0, when=None, field=None, packed=True):
    """`steps` updates of `(h, v)` `(N, N)` from step index `t0` (see `_advance_levels`), in
    two-level (leapfrog) form: `v = h − h_prev`, converted on entry and exit. `packed`: as
    `_to_levels`."""
    if steps == 0:
        return h, v
    c = _advance_levels(_to_levels(h - v, h, boundary, steps, packed), k, lam, boundary, steps,
                        t0, when, field)
    hp, h = _from_levels(c)
    return h, h - hp


def _evolve(h, v, k, lam, boundary, steps: int, save_every: int | None, start, when, field,
            packed=True):
    """The time loop of `simulate` on arrays: `(h, v)` after `steps` updates from step index
    `start`, with `(steps // save_every, N, N)` frames appended when `save_every` is set.

    `when`, `field`: as `_advance`; `packed`: as `_to_levels`. Linear in `(h, v, field)` for
    fixed `k`, `λ`."""
    if save_every is None:
        return _advance(h, v, k, lam, boundary, steps, start, when, field, packed)
    if steps == 0:
        return h, v, jnp.zeros((0,) + h.shape, h.dtype)
    # The carry stays in the loop's layout across frames (packed when every frame is at least
    # one chunk); only each frame's height is unpacked.
    c = _to_levels(h - v, h, boundary, save_every, packed)

    def frame(c, t0):
        c = _advance_levels(c, k, lam, boundary, save_every, t0, when, field)
        return c, _from_levels(c)[1]

    n_frames = steps // save_every
    t0s = start + jnp.arange(n_frames, dtype=jnp.int32) * save_every
    c, frames = jax.lax.scan(frame, c, t0s)
    rest = steps - n_frames * save_every
    c = _advance_levels(c, k, lam, boundary, rest, start + n_frames * save_every, when, field)
    hp, h = _from_levels(c)
    return h, h - hp, frames
