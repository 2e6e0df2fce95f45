"""Z-buffer triangle rasteriser: clip-space triangles → per-pixel triangle id, barycentrics, depth.

Pipeline (every stage vectorised over triangles, no Python loop over triangles or pixels):

1. **Near-plane clipping** in homogeneous space (`z + w ≥ 0`): each triangle becomes at most two
   sub-triangles (fixed-size arrays: `F` first pieces plus `max_clipped` compacted second
   pieces); triangles wholly behind the near plane are dropped; when no vertex is behind the
   plane a `lax.cond` skips the clipping work. A crossing edge's new vertex is always computed from its inside end to its outside
   end, so both triangles sharing the edge get bit-identical points.
2. **Work expansion** by prefix sums (`_expand`): each sub-triangle owns the rows of its
   bounding box, each row the pixels of a conservative span (`method="spans"`) or of the whole
   bounding-box width (`method="bbox"`). Work, and cost, grow with the triangles' pixel
   footprint, not triangles × pixels; the static budgets `max_rows`/`max_fragments` fix the
   array sizes (`Fragments.overflow` counts work that did not fit).
3. **Coverage** at pixel centres with exact edge functions: each edge is evaluated with its
   endpoints in a canonical (lexicographic) order, so the two triangles sharing an edge compute
   the same number with opposite sign; a centre exactly on an edge belongs to the side an
   infinitesimal shift by `(δ, δ²)` would put it on (a top-left-style rule). Shared edges and
   vertices neither crack nor double-cover.
4. **Visibility**: a two-pass scatter-min — the nearest NDC depth per pixel, then the smallest
   sub-triangle id among the fragments at that depth (works in float32 without int64).
5. **Resolve**: per pixel, perspective-correct barycentrics with respect to the *original*
   triangle and NDC depth, recomputed from the clip coordinates (differentiable with respect to
   them for fixed coverage).

There is no back-face culling: triangles are two-sided, so mirrored cameras need no care.
Fragments beyond the far plane (`z/w > 1`) are discarded.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .camera import Camera, project

METHODS = ("spans", "bbox")


class Fragments(eqx.Module):
    """The rasteriser's output, one entry per pixel of an `(H, W)` image (row 0 at the top).

    **Fields:**
    - `triangle_id`: `(H, W)` int32 index into `faces` of the visible triangle, −1 where none.
    - `barycentrics`: `(H, W, 3)` perspective-correct barycentric coordinates of the pixel centre
      with respect to the triangle's vertices `faces[id]` (zeros where none); they weight
      world-space (and clip-space) positions.
    - `depth`: `(H, W)` NDC depth `z/w` in [−1, 1] (near → −1), `+inf` where none.
      `render.linear_depth(camera, depth)` converts it to world units.
    - `overflow`: `()` int32, rows, pixel candidates and clipped second pieces that exceeded the
      static budgets (0 when the image is complete; otherwise raise `max_rows`,
      `max_fragments` or `max_clipped`).
    """

    triangle_id: jnp.ndarray
    barycentrics: jnp.ndarray
    depth: jnp.ndarray
    overflow: jnp.ndarray

    @property
    def covered(self) -> jnp.ndarray:
        """`(H, W)` bool, true where a triangle is visible."""
        return self.triangle_id >= 0


# ----------------------------------------------------------------------------- clipping
#
# Internally triangle data is "structure of arrays": a component array has shape (3, N), one
# row per corner, so that per-corner and per-edge arithmetic is plain elementwise work.


def _select(conds, values, default):
    """`values[k]` for the first true `conds[k]` (elementwise), else `default`: exact, no arithmetic."""
    out = default
    for c, v in zip(reversed(conds), reversed(values)):
        out = jnp.where(c, v, out)
    return out


def _clip_near_soa(p, n_second: int):
    """Near-plane clipping of `p` `(4, 3, F)` (component, corner, triangle) clip coordinates.

    A triangle with one vertex behind the plane becomes a quad: its second piece goes to one of
    `n_second` extra slots (compacted in face order).

    **Returns:** `(sub, bary, valid, face, overflow)` for `S = F + n_second` sub-triangles:
    `(4, 3, S)` clip coordinates (sub-triangle `f < F` is the first piece of face `f`),
    `(3, 3, S)` sub-vertex weights (corner, original vertex), `(S,)` bool, `(S,)` int32 source
    face, and `()` int32 second pieces that found no slot.
    """
    n = p.shape[-1]
    d = p[2] + p[3]  # (3, F) signed distance to the near plane z + w = 0
    inside = d >= 0
    one, zero = jnp.ones((n,), p.dtype), jnp.zeros((n,), p.dtype)
    unit = [[one if m == k else zero for m in range(3)] for k in range(3)]
    points, weights, keep = [], [], []
    for k in range(3):
        k1 = (k + 1) % 3
        a_in = inside[k]
        crosses = inside[k] != inside[k1]
        # From the inside end to the outside end, whichever order the face lists them in.
        p_in, p_out = jnp.where(a_in, p[:, k], p[:, k1]), jnp.where(a_in, p[:, k1], p[:, k])
        d_in, d_out = jnp.where(a_in, d[k], d[k1]), jnp.where(a_in, d[k1], d[k])
        t = jnp.where(crosses, d_in / jnp.where(crosses, d_in - d_out, 1.0), 0.0)
        w_in = [jnp.where(a_in, unit[k][m], unit[k1][m]) for m in range(3)]
        w_out = [jnp.where(a_in, unit[k1][m], unit[k][m]) for m in range(3)]
        points += [p[:, k], (1 - t) * p_in + t * p_out]
        weights += [jnp.stack(unit[k]), jnp.stack([(1 - t) * w_in[m] + t * w_out[m] for m in range(3)])]
        keep += [a_in, crosses]
    # Kept candidates in cyclic order (v0, e01, v1, e12, v2, e20) form a polygon of 0, 3 or 4 points.
    rank, ranks = jnp.zeros((n,), jnp.int32), []
    for k in keep:
        rank = rank + k
        ranks.append(rank)
    poly, poly_w = [], []
    for slot in range(4):
        conds = [k & (r == slot + 1) for k, r in zip(keep, ranks)]
        poly.append(_select(conds, points, points[0]))
        poly_w.append(_select(conds, weights, weights[0]))
    quad = rank == 4
    pos = _scan(jnp.add, quad.astype(jnp.int32)) - 1
    owner = jnp.full((n_second,), n, jnp.int32).at[jnp.where(quad, pos, n_second)].set(
        jnp.arange(n, dtype=jnp.int32), mode="drop")
    has_second = owner < n
    o = jnp.minimum(owner, n - 1)
    second = jnp.stack([jnp.stack([poly[c][comp][o] for c in (0, 2, 3)]) for comp in range(4)])
    second_w = jnp.stack([jnp.stack([poly_w[c][m][o] for m in range(3)]) for c in (0, 2, 3)])
    sub = jnp.concatenate([jnp.stack(poly[:3], axis=1), second], axis=-1)
    bary = jnp.concatenate([jnp.stack(poly_w[:3]), second_w], axis=-1)
    valid = jnp.concatenate([rank >= 3, has_second])
    face = jnp.concatenate([jnp.arange(n, dtype=jnp.int32), o])
    return sub, bary, valid, face, jnp.maximum(jnp.sum(quad) - n_second, 0).astype(jnp.int32)


def _no_clipping(p, n_second: int):
    """`_clip_near_soa` when no vertex is behind the near plane: the triangles themselves."""
    n = p.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(3, dtype=p.dtype)[:, :, None], (3, 3, n + n_second))
    face = jnp.concatenate([jnp.arange(n, dtype=jnp.int32), jnp.zeros((n_second,), jnp.int32)])
    return (jnp.concatenate([p, p[..., :1].repeat(n_second, axis=-1)], axis=-1), eye,
            jnp.concatenate([jnp.ones((n,), bool), jnp.zeros((n_second,), bool)]), face, jnp.int32(0))


def _clip_triangles(clip, faces, n_second: int):
    """`_clip_near_soa` of the triangles `faces` (skipped by a `lax.cond` when no vertex is behind
    the near plane), and `()` bool: whether clipping was needed."""
    comps = clip.T  # (4, V): gather single columns (row gathers are slow on XLA CPU)
    p = jnp.stack([jnp.stack([comps[c][faces[:, k]] for k in range(3)]) for c in range(4)])  # (4, 3, F)
    needed = jnp.any(comps[2] + comps[3] < 0)  # any vertex behind the near plane (used or not)
    clip_fn = functools.partial(_clip_near_soa, n_second=n_second)
    return (*lax.cond(needed, clip_fn, functools.partial(_no_clipping, n_second=n_second), p), needed)


def default_max_clipped(num_faces: int) -> int:
    """Default slots for second pieces of near-clipped triangles: all faces up to 1024, else F/8."""
    return min(num_faces, max(1024, num_faces // 8))


def clip_near(tri_clip, max_clipped: int | None = None):
    """Clip triangles against the near plane `z + w ≥ 0` in homogeneous space.

    **Arguments:** `tri_clip` `(F, 3, 4)` clip coordinates of each triangle's vertices;
    `max_clipped` (static) slots for the second piece of triangles with one vertex behind the
    plane (default `default_max_clipped(F)`).

    **Returns:** `(sub_clip, sub_bary, valid, face, overflow)` for `S = F + max_clipped`
    sub-triangles: `(S, 3, 4)` clip coordinates, `(S, 3, 3)` each sub-vertex's barycentric
    coordinates with respect to its original triangle (clip-space weights), `(S,)` bool, `(S,)`
    int32 source face, `()` int32 second pieces without a slot. Sub-triangle `f < F` is face f's
    first piece; a face wholly in front keeps its vertices exactly (identity weights). A
    crossing edge's new vertex is computed from its inside end, so neighbours sharing the edge
    agree bit for bit; faces wholly behind the plane are invalid.
    """
    tri_clip = jnp.asarray(tri_clip)
    n = tri_clip.shape[0]
    n_second = default_max_clipped(n) if max_clipped is None else max_clipped
    sub, bary, valid, face, overflow = _clip_near_soa(jnp.transpose(tri_clip, (2, 1, 0)), n_second)
    return jnp.transpose(sub, (2, 1, 0)), jnp.transpose(bary, (2, 0, 1)), valid, face, overflow


# ----------------------------------------------------------------------------- set-up


def _screen(sub, width, height):
    """Clip `(4, ...)` → pixel x, pixel y, NDC z, each `(...)` (w = 0 treated as 1: flagged invalid)."""
    w = jnp.where(sub[3] == 0, 1.0, sub[3])
    return (sub[0] / w * 0.5 + 0.5) * width, (0.5 - sub[1] / w * 0.5) * height, sub[2] / w


def _min3(a):
    """Min over the 3 corners of `(3, S)` (elementwise: an XLA CPU reduction over the leading axis is ~30× slower)."""
    return jnp.minimum(jnp.minimum(a[0], a[1]), a[2])


def _max3(a):
    """Max over the 3 corners of `(3, S)`."""
    return jnp.maximum(jnp.maximum(a[0], a[1]), a[2])


def _triangle_setup(sub, valid, width, height):
    """Coverage set-up per sub-triangle (not differentiated).

    **Returns:** a dict of `(S,)` arrays (structure of arrays: XLA CPU gathers single columns
    far faster than rows of a table): per edge `e` (opposite corner e) its canonical start
    `ax{e}, ay{e}`, direction times interior sign `gdx{e}, gdy{e}`, tie flag `tie{e}`; the depth
    plane `z = z0 + zx·(px − x0) + zy·(py − y0)`; int32 pixel-centre bounding box `j0, j1`,
    first row `i0` and row count `rows` (0 for triangles that draw nothing).
    """
    always = jnp.sum(valid) >= 0
    # Each stage is materialised once (`_once`): XLA would recompute shared terms per output.
    x, y, z = _once(always, lambda q: jnp.stack(_screen(q, width, height)), sub)  # (3, S) each
    for k in range(3):
        valid = valid & (sub[3, k] > 0) & jnp.isfinite(x[k]) & jnp.isfinite(y[k])

    def canonical_edges(x, y):
        edges = []
        for e in range(3):
            x1, y1, x2, y2 = x[(e + 1) % 3], y[(e + 1) % 3], x[(e + 2) % 3], y[(e + 2) % 3]
            first = (x1 < x2) | ((x1 == x2) & (y1 < y2))
            ax, ay = jnp.where(first, x1, x2), jnp.where(first, y1, y2)
            dx, dy = jnp.where(first, x2, x1) - ax, jnp.where(first, y2, y1) - ay
            edges.append(jnp.stack([ax, ay, dx, dy]))
        return jnp.stack(edges)  # (3 edges, 4, S)

    edges = _once(always, canonical_edges, x, y)
    out = {}
    for e in range(3):
        ax, ay, dx, dy = edges[e]
        prod_a, prod_b = dx * (y[e] - ay), dy * (x[e] - ax)  # side of the opposite corner
        g = jnp.where(prod_a > prod_b, 1.0, jnp.where(prod_a < prod_b, -1.0, 0.0)).astype(x.dtype)
        valid = valid & (g != 0)
        # A centre on the edge goes where a shift by (δ, δ²) would put it: gradient · (δ, δ²).
        tie = (g * jnp.where(dy != 0, -dy, dx)) > 0
        out.update({f"ax{e}": ax, f"ay{e}": ay, f"gdx{e}": g * dx, f"gdy{e}": g * dy, f"tie{e}": tie})
    ex1, ey1, ex2, ey2 = x[1] - x[0], y[1] - y[0], x[2] - x[0], y[2] - y[0]
    area = ex1 * ey2 - ey1 * ex2
    area = jnp.where(area == 0, 1.0, area)
    dz1, dz2 = z[1] - z[0], z[2] - z[0]
    out.update(x0=x[0], y0=y[0], z0=z[0], zx=(dz1 * ey2 - dz2 * ey1) / area, zy=(dz2 * ex1 - dz1 * ex2) / area)
    big = 4.0 * (width + height + 4)
    xmin, xmax = jnp.clip(_min3(x), -big, big), jnp.clip(_max3(x), -big, big)
    ymin, ymax = jnp.clip(_min3(y), -big, big), jnp.clip(_max3(y), -big, big)
    j0 = jnp.maximum(jnp.ceil(xmin - 0.5), 0).astype(jnp.int32)
    j1 = jnp.minimum(jnp.floor(xmax - 0.5), width - 1).astype(jnp.int32)
    i0 = jnp.maximum(jnp.ceil(ymin - 0.5), 0).astype(jnp.int32)
    i1 = jnp.minimum(jnp.floor(ymax - 0.5), height - 1).astype(jnp.int32)
    valid = valid & (j1 >= j0) & (i1 >= i0) & (_min3(z) <= 1)
    out.update(j0=j0, j1=j1, i0=i0, rows=jnp.where(valid, i1 - i0 + 1, 0))
    return _once(always, lambda o: o, out)


def _scan(op, x):
    """Inclusive prefix `op` along a 1-D array (an associative scan: ~4× faster than cumsum here)."""
    return lax.associative_scan(op, x)


def _expand(counts, budget: int):
    """Distribute `budget` work slots over items that each want `counts[k]` slots (prefix sums).

    **Returns:** `(owner, local, valid, overflow)`: per slot `(budget,)` the owning item, the
    slot's index within the item, whether the slot is used, and `()` the slots that did not fit.
    """
    counts = counts.astype(jnp.int32)
    ends = _scan(jnp.add, counts)
    starts = ends - counts
    total = ends[-1]
    start_slot = jnp.where(counts > 0, starts, budget)  # out of range: dropped
    item = jnp.arange(counts.shape[0], dtype=jnp.int32)
    owner = jnp.full((budget,), -1, jnp.int32).at[start_slot].max(item, mode="drop")
    owner = jnp.maximum(_scan(jnp.maximum, owner), 0)
    slot = jnp.arange(budget, dtype=jnp.int32)
    return owner, slot - starts[owner], slot < total, jnp.maximum(total - budget, 0)


def _row_spans(tri, owner, local, row_ok, method, width):
    """Per row slot: a dict of `(R,)` arrays for the pixel stage, and the pixel count per row.

    Per edge `ga{e} = g·dx·(py − ay)`, `gdy{e}`, `ax{e}`, `tie{e}`; the depth line
    `z = zrow + zx·(px − x0)`; int32 `row` and first column `col0`. Spans (`method="spans"`) are
    conservative: one pixel of slack each side of the row's exact interval.
    """
    row = tri["i0"][owner] + local
    py = row.astype(tri["x0"].dtype) + 0.5
    j0, j1 = tri["j0"][owner], tri["j1"][owner]
    lim = 2.0 * width + 4
    lo, hi = jnp.full(py.shape, -lim, py.dtype), jnp.full(py.shape, lim, py.dtype)
    out = {}
    for e in range(3):
        ax, ay, gdx, gdy = (tri[f"{k}{e}"][owner] for k in ("ax", "ay", "gdx", "gdy"))
        ga = gdx * (py - ay)
        out.update({f"ga{e}": ga, f"gdy{e}": gdy, f"ax{e}": ax, f"tie{e}": tri[f"tie{e}"][owner]})
        if method == "spans":  # g·C = ga − g·dy·(px − ax) is zero at px = ax + ga / g·dy
            cross = jnp.clip(ax + ga / jnp.where(gdy == 0, 1.0, gdy), -lim, lim)
            lo = jnp.where(gdy < 0, jnp.maximum(lo, cross), lo)
            hi = jnp.where(gdy > 0, jnp.minimum(hi, cross), hi)
    x0, y0 = tri["x0"][owner], tri["y0"][owner]
    out.update(zrow=tri["z0"][owner] + tri["zy"][owner] * (py - y0), zx=tri["zx"][owner], x0=x0)
    if method == "spans":
        j0 = jnp.maximum(j0, (jnp.ceil(lo - 0.5) - 1).astype(jnp.int32))
        j1 = jnp.minimum(j1, (jnp.floor(hi - 0.5) + 1).astype(jnp.int32))
    out.update(row=row, col0=j0)
    return out, jnp.where(row_ok, jnp.maximum(j1 - j0 + 1, 0), 0)


def _fragments(rows, owner, local, pix_ok, width, height):
    """Per pixel candidate: flat pixel index (`H·W` where not covered) and NDC depth."""
    col = rows["col0"][owner] + local
    px = col.astype(rows["x0"].dtype) + 0.5
    inside = pix_ok
    for e in range(3):
        # g · edge value = g·dx·(py − ay) − g·dy·(px − ax), decided by comparing the two rounded
        # products (a subtraction could be contracted into an FMA, which is not exactly zero at
        # vertices); the neighbour sharing the edge compares the same products, negated.
        ga, gb = rows[f"ga{e}"][owner], rows[f"gdy{e}"][owner] * (px - rows[f"ax{e}"][owner])
        inside = inside & ((ga > gb) | ((ga == gb) & rows[f"tie{e}"][owner]))
    depth = rows["zrow"][owner] + rows["zx"][owner] * (px - rows["x0"][owner])
    inside = inside & (depth <= 1)
    return jnp.where(inside, rows["row"][owner] * width + col, height * width), depth


def _once(pred, fn, *args):
    """`fn(*args)`, computed once into buffers: `pred` must be a data-dependent scalar that is true.

    XLA CPU copies cheap elementwise producers into every consumer fusion (a gather per column
    would recompute the whole set-up at every gathered index, and copies may round differently);
    a conditional's result is a materialised buffer. The other branch (zeros) is never taken.
    """
    shapes = jax.eval_shape(fn, *args)
    zeros = lambda _: jax.tree_util.tree_map(lambda a: jnp.zeros(a.shape, a.dtype), shapes)
    return lax.cond(pred, lambda a: fn(*a), zeros, args)


def _visibility(sub, valid, width, height, method, max_rows, max_fragments):
    """Sub-triangle index per pixel `(H·W,)` (`S` where none) and the budget overflow."""
    always = jnp.sum(valid) >= 0
    tri = _triangle_setup(sub, valid, width, height)
    owner, local, row_ok, over_rows = _expand(tri["rows"], max_rows)
    rows, count = _once(always, functools.partial(_row_spans, method=method, width=width), tri, owner, local,
                        row_ok)
    owner_px, local_px, pix_ok, over_px = _expand(count, max_fragments)
    n_pix = height * width

    def candidates(rows, owner, owner_px, local_px, pix_ok):
        flat, depth = _fragments(rows, owner_px, local_px, pix_ok, width, height)
        return flat, depth, owner[owner_px]

    # Materialised once, so both passes below see the same bits.
    flat, depth, sub_id = _once(always, candidates, rows, owner, owner_px, local_px, pix_ok)
    zbuf = jnp.full((n_pix,), jnp.inf, depth.dtype).at[flat].min(depth, mode="drop")
    at_min = depth <= zbuf[jnp.minimum(flat, n_pix - 1)]
    n_sub = sub.shape[-1]
    winner = jnp.full((n_pix,), n_sub, jnp.int32).at[jnp.where(at_min, flat, n_pix)].min(sub_id, mode="drop")
    return winner, over_rows + over_px


def _resolve(winner, sub, bary, clipped, width, height):
    """Per pixel: sub-triangle hit, perspective-correct barycentrics (original triangle), NDC depth."""
    n_sub = sub.shape[-1]
    hit = winner < n_sub
    x, y, z = _screen(sub, width, height)  # (3, S)
    cols = [x, y, z, 1 / jnp.where(sub[3] == 0, 1.0, sub[3])]
    table = jnp.concatenate(cols, axis=0)  # (12, S): x, y, z, 1/w per corner
    # Empty pixels see a harmless stand-in triangle (no NaN in values or gradients).
    stand_in = [0, 2, 0, 0, 0, 2, 0, 0, 0, 1, 1, 1]
    k = jnp.where(hit, winner, 0)
    t = [jnp.where(hit, table[c][k], v) for c, v in enumerate(stand_in)]
    flat = jnp.arange(height * width)
    px = (flat % width).astype(table.dtype) + 0.5
    py = (flat // width).astype(table.dtype) + 0.5
    rx, ry = [t[k] - px for k in range(3)], [t[3 + k] - py for k in range(3)]
    lam = [rx[(k + 1) % 3] * ry[(k + 2) % 3] - ry[(k + 1) % 3] * rx[(k + 2) % 3] for k in range(3)]
    total = lam[0] + lam[1] + lam[2]
    total = jnp.where(total == 0, 1.0, total)
    lam = [v / total for v in lam]
    persp = [lam[k] * t[9 + k] for k in range(3)]
    norm = persp[0] + persp[1] + persp[2]
    persp = [v / norm for v in persp]

    def through_clipping(persp, bary, k):  # sub-corner k's weight of original vertex m: bary[k, m]
        w = [[bary[c, m][k] for m in range(3)] for c in range(3)]
        return jnp.stack([sum(persp[c] * w[c][m] for c in range(3)) for m in range(3)], axis=-1)

    # Without clipping every sub-triangle is its triangle (identity weights): skip the gathers.
    out = lax.cond(clipped, through_clipping, lambda p, b, k: jnp.stack(p, axis=-1), persp, bary, k)
    depth = lam[0] * t[6] + lam[1] * t[7] + lam[2] * t[8]
    return hit, jnp.where(hit[:, None], out, 0.0), jnp.where(hit, depth, jnp.inf)


def default_budgets(num_faces: int, width: int, height: int) -> tuple[int, int]:
    """Default `(max_rows, max_fragments)`: room for small triangles plus a few screen-sized ones.

    Cost grows with these budgets; size them to the scene (see `work_needed`) for speed.
    """
    return 3 * num_faces + 16 * height, 3 * num_faces + 4 * width * height


def rasterize_clip(clip, faces, *, width: int, height: int, method: str = "spans",
                   max_rows: int | None = None, max_fragments: int | None = None,
                   max_clipped: int | None = None) -> Fragments:
    """Rasterise triangles given in clip space (the nvdiffrast-style primitive).

    **Arguments:**
    - `clip`: `(V, 4)` OpenGL clip coordinates of the vertices (`render.project`).
    - `faces`: `(F, 3)` int vertex indices.
    - `width`, `height`: image size in pixels (static).
    - `method` (static): `"spans"` (each row of a triangle's bounding box narrowed to a
      conservative span, default) or `"bbox"` (whole bounding-box rows).
    - `max_rows`, `max_fragments` (static): work budgets, see `default_budgets`.
    - `max_clipped` (static): slots for second pieces of near-clipped triangles, see
      `default_max_clipped`.

    **Returns:** `Fragments` for an `(height, width)` image. Barycentrics and depth are
    differentiable with respect to `clip` for fixed coverage; coverage is not.

    The defaults are filled in before the compiled program is looked up, so a call that
    leaves an option out and one that passes its default value share one program (`jax.jit`
    keys its cache on the keywords given, not their values).
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    clip = jnp.asarray(clip)
    faces = jnp.asarray(faces, jnp.int32)
    if clip.ndim != 2 or clip.shape[1] != 4:
        raise ValueError(f"clip must have shape (V, 4), got {clip.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {faces.shape}")
    rows_default, frag_default = default_budgets(faces.shape[0], width, height)
    return _rasterize_clip(
        clip, faces, width=int(width), height=int(height), method=method,
        max_rows=int(rows_default if max_rows is None else max_rows),
        max_fragments=int(frag_default if max_fragments is None else max_fragments),
        max_clipped=int(default_max_clipped(faces.shape[0]) if max_clipped is None else max_clipped))


@functools.partial(jax.jit, static_argnames=("width", "height", "method", "max_rows", "max_fragments",
                                             "max_clipped"))
def _rasterize_clip(clip, faces, *, width, height, method, max_rows, max_fragments, max_clipped):
    sub, bary, valid, sub_face, over_clip, clipped = _clip_triangles(clip, faces, max_clipped)
    winner, overflow = _visibility(lax.stop_gradient(sub), valid, width, height, method, max_rows, max_fragments)
    overflow = overflow + over_clip
    hit, bary, depth = _resolve(winner, sub, bary, clipped, width, height)
    face = jnp.where(hit, sub_face[jnp.where(hit, winner, 0)], -1)
    face, bary, depth = face.reshape(height, width), bary.reshape(height, width, 3), depth.reshape(height, width)
    return Fragments(face, bary, depth, overflow.astype(jnp.int32))


def rasterize(camera: Camera, vertices, faces, *, method: str = "spans", max_rows: int | None = None,
              max_fragments: int | None = None, max_clipped: int | None = None) -> Fragments:
    """Rasterise a triangle mesh seen by `camera` into a `(camera.height, camera.width)` image.

    **Arguments:**
    - `camera`: a `render.Camera`.
    - `vertices`: `(V, 3)` world positions; `faces`: `(F, 3)` int vertex indices.
    - `method`, `max_rows`, `max_fragments`, `max_clipped`: as for `rasterize_clip` (defaults
      filled in before the compiled program is looked up, as there).

    **Returns:** `Fragments`. Triangles are two-sided; near-plane clipping, z-buffered.
    """
    vertices = jnp.asarray(vertices)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {vertices.shape}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    num_faces = np.shape(faces)[0]
    rows_default, frag_default = default_budgets(num_faces, camera.width, camera.height)
    return _rasterize(
        camera, vertices, faces, method=method,
        max_rows=int(rows_default if max_rows is None else max_rows),
        max_fragments=int(frag_default if max_fragments is None else max_fragments),
        max_clipped=int(default_max_clipped(num_faces) if max_clipped is None else max_clipped))


@functools.partial(jax.jit, static_argnames=("method", "max_rows", "max_fragments", "max_clipped"))
def _rasterize(camera, vertices, faces, *, method, max_rows, max_fragments, max_clipped):
    return rasterize_clip(project(camera, vertices), faces, width=camera.width, height=camera.height,
                          method=method, max_rows=max_rows, max_fragments=max_fragments,
                          max_clipped=max_clipped)


@functools.partial(jax.jit, static_argnames=("width", "height"))
def _rows_needed(clip, faces, *, width, height):
    sub, _, valid, _, _, _ = _clip_triangles(clip, faces, default_max_clipped(faces.shape[0]))
    return jnp.sum(_triangle_setup(sub, valid, width, height)["rows"])


@functools.partial(jax.jit, static_argnames=("width", "height", "method", "max_rows"))
def _fragments_needed(clip, faces, *, width, height, method, max_rows):
    sub, _, valid, _, _, _ = _clip_triangles(clip, faces, default_max_clipped(faces.shape[0]))
    tri = _triangle_setup(sub, valid, width, height)
    owner, local, row_ok, _ = _expand(tri["rows"], max_rows)
    return jnp.sum(_row_spans(tri, owner, local, row_ok, method, width)[1])


def work_needed(clip, faces, *, width: int, height: int, method: str = "spans") -> tuple[int, int]:
    """`(rows, fragments)` the rasteriser needs for these triangles: the smallest budgets.

    Not jit-able (it returns Python ints). Pick static budgets with a margin, rounded so that a
    moving mesh does not recompile every frame.

    The fragment count's row budget (static) is `rows` rounded up to a power of two: slots past
    `rows` count nothing, and a new camera or mesh motion then rarely compiles a new program.
    """
    clip, faces = jnp.asarray(clip), jnp.asarray(faces, jnp.int32)
    rows = int(_rows_needed(clip, faces, width=width, height=height))
    budget = 1 << (max(rows, 1) - 1).bit_length()
    frags = _fragments_needed(clip, faces, width=width, height=height, method=method, max_rows=budget)
    return rows, int(frags)


@jax.jit
def interpolate(attributes, faces, fragments: Fragments) -> jnp.ndarray:
    """Perspective-correct interpolation of per-vertex attributes at every pixel.

    **Arguments:** `attributes` `(V, C)`; `faces` `(F, 3)` int (the faces that were rasterised);
    `fragments` from `rasterize`.

    **Returns:** `(H, W, C)`; zero where no triangle is visible. Differentiable with respect to
    `attributes` (and, through the barycentrics, the vertex positions).
    """
    attributes = jnp.asarray(attributes)
    faces = jnp.asarray(faces, jnp.int32)
    tri = fragments.triangle_id
    corners = faces[jnp.maximum(tri, 0)]  # (H, W, 3)
    b = fragments.barycentrics
    out = sum(b[..., k, None] * attributes[corners[..., k]] for k in range(3))
    return jnp.where((tri >= 0)[..., None], out, 0.0)
