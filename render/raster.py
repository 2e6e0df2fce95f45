"""Z-buffer triangle rasteriser: clip-space triangles → per-pixel triangle id, barycentrics, depth.

Pipeline (every stage vectorised over triangles, no Python loop over triangles or pixels):

1. **Near-plane clipping** in homogeneous space (`z + w ≥ 0`): each triangle becomes at most two
   sub-triangles (fixed-size arrays, `2F` slots); triangles wholly behind the near plane are
   dropped. A crossing edge's new vertex is always computed from its inside end to its outside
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
    - `overflow`: `()` int32, rows plus pixel candidates that exceeded the static budgets
      (0 when the image is complete; otherwise raise `max_rows`/`max_fragments`).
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


def clip_near(tri_clip):
    """Clip triangles against the near plane `z + w ≥ 0` in homogeneous space.

    **Arguments:** `tri_clip` `(F, 3, 4)` clip coordinates of each triangle's vertices.

    **Returns:** `(sub_clip, sub_bary, valid)`: `(F, 2, 3, 4)` clip coordinates of up to two
    sub-triangles per triangle, `(F, 2, 3, 3)` each sub-vertex's barycentric coordinates with
    respect to the original triangle (clip-space weights), and `(F, 2)` bool. A triangle wholly
    in front keeps its vertices exactly (sub-triangle 0, identity weights).
    """
    d = tri_clip[..., 2] + tri_clip[..., 3]  # (F, 3) signed distance to the near plane
    inside = d >= 0
    eye3 = jnp.eye(3, dtype=tri_clip.dtype)
    nxt = jnp.array([1, 2, 0])
    a, b = tri_clip, tri_clip[:, nxt]  # edge k runs from vertex k to vertex k+1
    da, db = d, d[:, nxt]
    crosses = inside != inside[:, nxt]
    # From the inside end to the outside end, whichever order the face lists them in.
    a_in = inside[..., None]
    p_in, p_out = jnp.where(a_in, a, b), jnp.where(a_in, b, a)
    d_in, d_out = jnp.where(inside, da, db), jnp.where(inside, db, da)
    t = jnp.where(crosses, d_in / jnp.where(crosses, d_in - d_out, 1.0), 0.0)
    edge_pt = (1 - t)[..., None] * p_in + t[..., None] * p_out  # (F, 3, 4)
    w_in = jnp.where(a_in, eye3[None], eye3[nxt][None])
    w_out = jnp.where(a_in, eye3[nxt][None], eye3[None])
    edge_w = (1 - t)[..., None] * w_in + t[..., None] * w_out  # (F, 3, 3)
    # Polygon candidates in cyclic order: v0, e01, v1, e12, v2, e20.
    cand = jnp.stack([a, edge_pt], axis=2).reshape(-1, 6, 4)
    cand_w = jnp.stack([jnp.broadcast_to(eye3, edge_w.shape), edge_w], axis=2).reshape(-1, 6, 3)
    keep = jnp.stack([inside, crosses], axis=2).reshape(-1, 6)
    count = keep.sum(-1)  # 0, 3 or 4
    rank = jnp.cumsum(keep, axis=-1)
    # Index of the (k+1)-th kept candidate, k = 0..3.
    pick = jnp.sum(rank[:, None, :] <= jnp.arange(4)[None, :, None], axis=-1)
    pick = jnp.minimum(pick, 5)
    poly = jnp.take_along_axis(cand, pick[..., None], axis=1)  # (F, 4, 4)
    poly_w = jnp.take_along_axis(cand_w, pick[..., None], axis=1)
    fan = jnp.array([[0, 1, 2], [0, 2, 3]])
    sub_clip = poly[:, fan]  # (F, 2, 3, 4)
    sub_bary = poly_w[:, fan]
    valid = jnp.stack([count >= 3, count == 4], axis=1)
    return sub_clip, sub_bary, valid


# ----------------------------------------------------------------------------- set-up


def _screen(clip, width, height):
    """Clip `(..., 4)` → pixel x, pixel y, NDC z, each `(...)`."""
    w = clip[..., 3]
    return ((clip[..., 0] / w) * 0.5 + 0.5) * width, (0.5 - (clip[..., 1] / w) * 0.5) * height, clip[..., 2] / w


def _edge_value(ax, ay, dx, dy, px, py):
    """Edge function of the canonical edge `a → a + d` at `p` (the one formula everyone uses)."""
    return dx * (py - ay) - dy * (px - ax)


def _triangle_setup(sub_clip, valid, width, height):
    """Per sub-triangle data for coverage and depth (coverage only, not differentiated).

    **Returns:** a dict of `(S,)`/`(S, 3)` arrays: canonical edges (`ax, ay, dx, dy`), the
    interior sign `g` and tie flag per edge, the depth plane and the pixel bounding box.
    """
    x, y, z = _screen(sub_clip, width, height)  # (S, 3)
    valid = valid & jnp.all(sub_clip[..., 3] > 0, axis=-1) & jnp.all(jnp.isfinite(x) & jnp.isfinite(y), axis=-1)
    i1, i2 = jnp.array([1, 2, 0]), jnp.array([2, 0, 1])  # edge e runs between vertices e+1, e+2
    x1, y1, x2, y2 = x[:, i1], y[:, i1], x[:, i2], y[:, i2]
    first = (x1 < x2) | ((x1 == x2) & (y1 < y2))
    ax, ay = jnp.where(first, x1, x2), jnp.where(first, y1, y2)
    dx, dy = jnp.where(first, x2, x1) - ax, jnp.where(first, y2, y1) - ay
    g = jnp.sign(_edge_value(ax, ay, dx, dy, x, y))  # side of the opposite vertex
    valid = valid & jnp.all(g != 0, axis=-1)
    tie_dir = jnp.where(dy != 0, -dy, dx)  # gradient · (δ, δ²)
    tie = (g * tie_dir) > 0
    # Depth plane z = z0 + zx·(px − x0) + zy·(py − y0), from vertex 0.
    ex1, ey1, ex2, ey2 = x[:, 1] - x[:, 0], y[:, 1] - y[:, 0], x[:, 2] - x[:, 0], y[:, 2] - y[:, 0]
    area = ex1 * ey2 - ey1 * ex2
    area = jnp.where(area == 0, 1.0, area)
    dz1, dz2 = z[:, 1] - z[:, 0], z[:, 2] - z[:, 0]
    zx = (dz1 * ey2 - dz2 * ey1) / area
    zy = (dz2 * ex1 - dz1 * ex2) / area
    # Pixel-centre bounding box [j0, j1] × [i0, i1] (centre of column j is j + 0.5).
    big = 4.0 * (width + height + 4)
    xmin, xmax = jnp.clip(x.min(-1), -big, big), jnp.clip(x.max(-1), -big, big)
    ymin, ymax = jnp.clip(y.min(-1), -big, big), jnp.clip(y.max(-1), -big, big)
    j0 = jnp.maximum(jnp.ceil(xmin - 0.5), 0).astype(jnp.int32)
    j1 = jnp.minimum(jnp.floor(xmax - 0.5), width - 1).astype(jnp.int32)
    i0 = jnp.maximum(jnp.ceil(ymin - 0.5), 0).astype(jnp.int32)
    i1 = jnp.minimum(jnp.floor(ymax - 0.5), height - 1).astype(jnp.int32)
    valid = valid & (j1 >= j0) & (i1 >= i0) & (z.min(-1) <= 1)
    rows = jnp.where(valid, i1 - i0 + 1, 0)
    return dict(ax=ax, ay=ay, dx=dx, dy=dy, g=g, tie=tie, x0=x[:, 0], y0=y[:, 0], z0=z[:, 0],
                zx=zx, zy=zy, j0=j0, j1=j1, i0=i0, rows=rows)


def _expand(counts, budget: int):
    """Distribute `budget` work slots over items that each want `counts[k]` slots (prefix sums).

    **Returns:** `(owner, local, valid, overflow)`: per slot `(budget,)` the owning item, the
    slot's index within the item, whether the slot is used, and `()` the slots that did not fit.
    """
    counts = counts.astype(jnp.int32)
    ends = jnp.cumsum(counts)
    starts = ends - counts
    total = ends[-1]
    start_slot = jnp.where(counts > 0, starts, budget)  # out of range: dropped
    item = jnp.arange(counts.shape[0], dtype=jnp.int32)
    owner = jnp.full((budget,), -1, jnp.int32).at[start_slot].max(item, mode="drop")
    owner = jnp.maximum(lax.cummax(owner), 0)
    slot = jnp.arange(budget, dtype=jnp.int32)
    return owner, slot - starts[owner], slot < total, jnp.maximum(total - budget, 0)


def _row_spans(s, owner, local, row_ok, method, width):
    """Per row slot: pixel row, first column and column count (conservative for `spans`)."""
    row = s["i0"][owner] + local
    py = row.astype(s["ax"].dtype) + 0.5
    j0, j1 = s["j0"][owner], s["j1"][owner]
    if method == "spans":
        ax, ay, dx, dy, g = (s[k][owner] for k in ("ax", "ay", "dx", "dy", "g"))
        r = dx * (py[:, None] - ay)
        safe = jnp.where(dy == 0, 1.0, dy)
        cross = jnp.clip(ax + r / safe, -2.0 * width - 4, 2.0 * width + 4)  # where C = 0
        lower = (g * dy < 0) & (dy != 0)
        upper = (g * dy > 0) & (dy != 0)
        lo = jnp.max(jnp.where(lower, cross, -2.0 * width - 4), axis=-1)
        hi = jnp.min(jnp.where(upper, cross, 2.0 * width + 4), axis=-1)
        j0 = jnp.maximum(j0, (jnp.ceil(lo - 0.5) - 1).astype(jnp.int32))
        j1 = jnp.minimum(j1, (jnp.floor(hi - 0.5) + 1).astype(jnp.int32))
    count = jnp.where(row_ok, jnp.maximum(j1 - j0 + 1, 0), 0)
    return row, j0, count


def _fragments(s, row, col0, owner_row, local, pix_ok, width, height):
    """Per pixel candidate: flat pixel index (`H·W` where not covered) and NDC depth."""
    t = owner_row
    px = (col0[t] + local).astype(s["ax"].dtype) + 0.5
    py = row[t].astype(s["ax"].dtype) + 0.5
    sub = s["sub_of_row"][t]
    ax, ay, dx, dy, g, tie = (s[k][sub] for k in ("ax", "ay", "dx", "dy", "g", "tie"))
    c = _edge_value(ax, ay, dx, dy, px[:, None], py[:, None])
    inside = jnp.all((g * c > 0) | ((c == 0) & tie), axis=-1)
    depth = s["z0"][sub] + s["zx"][sub] * (px - s["x0"][sub]) + s["zy"][sub] * (py - s["y0"][sub])
    inside = inside & pix_ok & (depth <= 1)
    flat = row[t] * width + col0[t] + local
    return jnp.where(inside, flat, height * width), depth, sub


def _visibility(sub_clip, valid, width, height, method, max_rows, max_fragments):
    """Sub-triangle index per pixel `(H·W,)` (`S` where none) and the budget overflow."""
    s = _triangle_setup(sub_clip, valid, width, height)
    owner, local, row_ok, over_rows = _expand(s["rows"], max_rows)
    row, col0, count = _row_spans(s, owner, local, row_ok, method, width)
    s["sub_of_row"] = owner
    owner_row, local_px, pix_ok, over_px = _expand(count, max_fragments)

    n_pix = height * width

    def candidates(_):
        return _fragments(s, row, col0, owner_row, local_px, pix_ok, width, height)

    def nothing(_):  # never taken; the data-dependent cond materialises the candidates once,
        # so both passes below see the same bits (XLA would otherwise recompute them per pass)
        return (jnp.full((max_fragments,), n_pix, jnp.int32), jnp.zeros((max_fragments,), s["z0"].dtype),
                jnp.zeros((max_fragments,), jnp.int32))

    flat, depth, sub = lax.cond(over_px >= 0, candidates, nothing, None)
    zbuf = jnp.full((n_pix,), jnp.inf, depth.dtype).at[flat].min(depth, mode="drop")
    at_min = depth <= zbuf[jnp.minimum(flat, n_pix - 1)]
    n_sub = sub_clip.shape[0]
    winner = jnp.full((n_pix,), n_sub, jnp.int32).at[jnp.where(at_min, flat, n_pix)].min(
        sub.astype(jnp.int32), mode="drop")
    return winner, over_rows + over_px


def _resolve(winner, sub_clip, sub_bary, sub_face, width, height):
    """Per pixel: face id, perspective-correct barycentrics (original triangle) and NDC depth."""
    n_sub = sub_clip.shape[0]
    hit = winner < n_sub
    k = jnp.where(hit, winner, 0)
    # Empty pixels see a harmless stand-in triangle (no NaN in values or gradients).
    stand_in = jnp.array([[-1.0, -1, 0, 1], [3, -1, 0, 1], [-1, 3, 0, 1]], sub_clip.dtype)
    q = jnp.where(hit[:, None, None], sub_clip[k], stand_in)  # (P, 3, 4)
    x, y, z = _screen(q, width, height)
    flat = jnp.arange(height * width)
    px = (flat % width).astype(x.dtype) + 0.5
    py = (flat // width).astype(x.dtype) + 0.5
    rx, ry = x - px[:, None], y - py[:, None]
    i1, i2 = jnp.array([1, 2, 0]), jnp.array([2, 0, 1])
    lam = rx[:, i1] * ry[:, i2] - ry[:, i1] * rx[:, i2]  # twice the signed sub-areas
    total = jnp.sum(lam, axis=-1, keepdims=True)
    lam = lam / jnp.where(total == 0, 1.0, total)
    persp = lam / q[..., 3]
    persp = persp / jnp.sum(persp, axis=-1, keepdims=True)
    bary = jnp.einsum("pk,pki->pi", persp, sub_bary[k])
    depth = jnp.sum(lam * z, axis=-1)
    face = jnp.where(hit, sub_face[k], -1)
    bary = jnp.where(hit[:, None], bary, 0.0)
    depth = jnp.where(hit, depth, jnp.inf)
    return face.reshape(height, width), bary.reshape(height, width, 3), depth.reshape(height, width)


def default_budgets(num_faces: int, width: int, height: int) -> tuple[int, int]:
    """Default `(max_rows, max_fragments)`: room for small triangles plus a few screen-sized ones.

    Cost grows with these budgets; size them to the scene (see `work_needed`) for speed.
    """
    return 3 * num_faces + 16 * height, 3 * num_faces + 4 * width * height


@functools.partial(jax.jit, static_argnames=("width", "height", "method", "max_rows", "max_fragments"))
def rasterize_clip(clip, faces, *, width: int, height: int, method: str = "spans",
                   max_rows: int | None = None, max_fragments: int | None = None) -> Fragments:
    """Rasterise triangles given in clip space (the nvdiffrast-style primitive).

    **Arguments:**
    - `clip`: `(V, 4)` OpenGL clip coordinates of the vertices (`render.project`).
    - `faces`: `(F, 3)` int vertex indices.
    - `width`, `height`: image size in pixels (static).
    - `method` (static): `"spans"` (each row of a triangle's bounding box narrowed to a
      conservative span, default) or `"bbox"` (whole bounding-box rows).
    - `max_rows`, `max_fragments` (static): work budgets, see `default_budgets`.

    **Returns:** `Fragments` for an `(height, width)` image. Barycentrics and depth are
    differentiable with respect to `clip` for fixed coverage; coverage is not.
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
    max_rows = rows_default if max_rows is None else max_rows
    max_fragments = frag_default if max_fragments is None else max_fragments
    sub_clip, sub_bary, valid = clip_near(clip[faces])
    n_face = faces.shape[0]
    sub_clip = sub_clip.reshape(2 * n_face, 3, 4)
    sub_bary = sub_bary.reshape(2 * n_face, 3, 3)
    sub_face = jnp.repeat(jnp.arange(n_face, dtype=jnp.int32), 2)
    winner, overflow = _visibility(lax.stop_gradient(sub_clip), valid.reshape(-1), width, height,
                                   method, max_rows, max_fragments)
    face, bary, depth = _resolve(winner, sub_clip, sub_bary, sub_face, width, height)
    return Fragments(face, bary, depth, overflow.astype(jnp.int32))


@functools.partial(jax.jit, static_argnames=("method", "max_rows", "max_fragments"))
def rasterize(camera: Camera, vertices, faces, *, method: str = "spans", max_rows: int | None = None,
              max_fragments: int | None = None) -> Fragments:
    """Rasterise a triangle mesh seen by `camera` into a `(camera.height, camera.width)` image.

    **Arguments:**
    - `camera`: a `render.Camera`.
    - `vertices`: `(V, 3)` world positions; `faces`: `(F, 3)` int vertex indices.
    - `method`, `max_rows`, `max_fragments`: as for `rasterize_clip`.

    **Returns:** `Fragments`. Triangles are two-sided; near-plane clipping, z-buffered.
    """
    vertices = jnp.asarray(vertices)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape (V, 3), got {vertices.shape}")
    return rasterize_clip(project(camera, vertices), faces, width=camera.width, height=camera.height,
                          method=method, max_rows=max_rows, max_fragments=max_fragments)



@functools.partial(jax.jit, static_argnames=("width", "height"))
def _rows_needed(clip, faces, *, width, height):
    sub_clip, _, valid = clip_near(clip[faces])
    return jnp.sum(_triangle_setup(sub_clip.reshape(-1, 3, 4), valid.reshape(-1), width, height)["rows"])


@functools.partial(jax.jit, static_argnames=("width", "height", "method", "max_rows"))
def _fragments_needed(clip, faces, *, width, height, method, max_rows):
    sub_clip, _, valid = clip_near(clip[faces])
    s = _triangle_setup(sub_clip.reshape(-1, 3, 4), valid.reshape(-1), width, height)
    owner, local, row_ok, _ = _expand(s["rows"], max_rows)
    return jnp.sum(_row_spans(s, owner, local, row_ok, method, width)[2])


def work_needed(clip, faces, *, width: int, height: int, method: str = "spans") -> tuple[int, int]:
    """`(rows, fragments)` the rasteriser needs for these triangles: the smallest budgets.

    Not jit-able (it returns Python ints). Pick static budgets with a margin, rounded so that a
    moving mesh does not recompile every frame.
    """
    clip, faces = jnp.asarray(clip), jnp.asarray(faces, jnp.int32)
    rows = int(_rows_needed(clip, faces, width=width, height=height))
    frags = _fragments_needed(clip, faces, width=width, height=height, method=method, max_rows=max(rows, 1))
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
    corners = attributes[faces[jnp.maximum(tri, 0)]]  # (H, W, 3, C)
    out = jnp.einsum("hwk,hwkc->hwc", fragments.barycentrics, corners)
    return jnp.where((tri >= 0)[..., None], out, 0.0)
