"""Rasteriser: exact coverage, watertight edges, depth order, interpolation, clipping, budgets."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import render

# Every distinct (shapes, dtypes, image size, method, budgets) is a new XLA program of seconds
# of CPU: the coverage and `rasterize_clip` tests share one image size and pad their triangle
# lists to one vertex and face count (with triangles right of the screen, which cover nothing).
W = H = 32
VP, FP = 84, 128  # padded vertex and face counts (the largest mesh here: 81 vertices, 128 faces)


def _pad(clip, faces):
    """`clip` `(V, 4)`, `faces` `(F, 3)` padded to `(VP, 4)`, `(FP, 3)` int32: the extra faces are
    one triangle at x/w ∈ [3, 4] (off-screen, in front of the near plane), so coverage, the
    original faces' ids, clipping and overflow are unchanged."""
    clip, faces = np.asarray(clip), np.asarray(faces, np.int32)
    assert len(clip) <= VP - 3 and len(faces) <= FP
    off = np.array([[3, 0, 0, 1], [4, 0, 0, 1], [3, 0.5, 0, 1]], clip.dtype)
    clip = np.concatenate([clip, np.broadcast_to(off[0], (VP - 3 - len(clip), 4)), off]).astype(clip.dtype)
    faces = np.concatenate([faces, np.tile(np.arange(VP - 3, VP, dtype=np.int32), (FP - len(faces), 1))])
    return clip, faces


def _raster_clip(clip, faces, width=W, height=H, method="spans", **kw):
    """`render.rasterize_clip` on the padded triangle list (`method` always passed: jit's cache
    tells a default from the same value passed)."""
    return render.rasterize_clip(*_pad(clip, faces), width=width, height=height, method=method, **kw)


def _pixel_clip(xy, z=0.0, width=32, height=32):
    """Clip coordinates (w = 1) of points given in pixel coordinates (px, py)."""
    xy = np.asarray(xy, float)
    x = 2 * xy[..., 0] / width - 1
    y = 1 - 2 * xy[..., 1] / height
    z = np.broadcast_to(z, x.shape)
    return np.stack([x, y, z, np.ones_like(x)], -1)


def _centres(width, height):
    py, px = np.meshgrid(np.arange(height) + 0.5, np.arange(width) + 0.5, indexing="ij")
    return px, py


def _coverage_count(clip, faces, *, width=W, height=H):
    """How many triangles cover each pixel (each triangle rasterised alone): `(H, W)`. Each
    call is the padded `rasterize_clip` program the tests compile anyway (no program of its own)."""
    faces = np.asarray(faces)
    return sum(np.asarray(_raster_clip(clip, faces[k:k + 1], width=width, height=height).covered, int)
               for k in range(len(faces)))


def _edge_distance_and_inside(tri, px, py):
    """Float64 reference: inside mask and distance (pixels) of each centre to the triangle's edges."""
    inside = np.ones(px.shape, bool)
    dist = np.full(px.shape, np.inf)
    e1, e2 = tri[1] - tri[0], tri[2] - tri[0]
    area = e1[0] * e2[1] - e1[1] * e2[0]
    for k in range(3):
        a, b = tri[k], tri[(k + 1) % 3]
        e = b - a
        c = e[0] * (py - a[1]) - e[1] * (px - a[0])
        inside &= np.sign(c) == np.sign(area)
        dist = np.minimum(dist, np.abs(c) / np.linalg.norm(e))
    return inside, dist


@pytest.mark.parametrize("size", [(17, 9), (1, 1)])  # odd, non-square; a single pixel
def test_full_screen_quad_covers_every_pixel_once(size):
    w, h = size
    clip = np.array([[-1, -1, 0, 1], [1, -1, 0, 1], [1, 1, 0, 1], [-1, 1, 0, 1]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    count = np.asarray(_coverage_count(clip, faces, width=w, height=h))
    assert count.sum() == w * h and np.all(count == 1)
    frag = _raster_clip(clip, faces, width=w, height=h)
    assert np.all(frag.covered) and int(frag.overflow) == 0


def test_axis_aligned_rectangle_exact_count():
    # x ∈ [2.3, 9.7] holds centres of columns 2..9, y ∈ [1.0, 6.0] (an edge through no centre)
    # holds rows 1..5; the diagonal passes exactly through centres, which must not double.
    w, h = W, H
    quad = _pixel_clip([[2.3, 1.0], [9.7, 1.0], [9.7, 6.0], [2.3, 6.0]], width=w, height=h)
    count = np.asarray(_coverage_count(quad, np.array([[0, 1, 2], [0, 2, 3]]), width=w, height=h))
    expected = np.zeros((h, w), int)
    expected[1:6, 2:10] = 1
    assert np.array_equal(count, expected)
    # Edges exactly on pixel centres: x ∈ [2.5, 6.5], y ∈ [3.5, 7.5] → centres on the boundary
    # go to one side only; a tiling of the plane by two such rectangles covers each once.
    left = _pixel_clip([[-1, 3.5], [6.5, 3.5], [6.5, 7.5], [-1, 7.5]], width=w, height=h)
    right = _pixel_clip([[6.5, 3.5], [w + 4, 3.5], [w + 4, 7.5], [6.5, 7.5]], width=w, height=h)
    both = np.concatenate([left, right])
    faces = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    count = np.asarray(_coverage_count(both, faces, width=w, height=h))
    assert count.max() == 1
    assert count[3:8].sum() == 4 * w  # rows 3..7 hold centres 3.5..7.5: one boundary row counted
    assert np.array_equal(count[4:7], np.ones((3, w), int))


def test_random_triangles_match_reference_coverage():
    w, h = W, H
    rng = np.random.default_rng(3)
    px, py = _centres(w, h)
    for _ in range(6):
        tri = rng.uniform([-8, -8], [w + 8, h + 8], size=(3, 2))
        clip = _pixel_clip(tri, width=w, height=h)
        for method in ("spans", "bbox"):
            frag = _raster_clip(clip, np.array([[0, 1, 2]]), method=method)
            inside, dist = _edge_distance_and_inside(tri, px, py)
            far = dist > 1e-7
            assert np.array_equal(np.asarray(frag.covered)[far], inside[far]), method
            assert int(frag.overflow) == 0


def _jittered_grid(n, lo, hi, rng, jitter, snap=False):
    """A triangulated grid of `n × n` vertices over the square [lo, hi]² in pixel coordinates."""
    t = np.linspace(lo, hi, n)
    y, x = np.meshgrid(t, t, indexing="ij")
    pts = np.stack([x, y], -1).reshape(-1, 2)
    interior = np.all((pts > lo) & (pts < hi), axis=-1)
    if snap:  # vertices exactly on pixel centres: edges and vertices through centres everywhere
        pts = np.floor(pts) + 0.5
        pts[~interior] = np.clip(pts[~interior], lo, hi)
        pts[np.isclose(pts, np.floor(lo) + 0.5)] = lo
    else:
        pts[interior] += rng.uniform(-jitter, jitter, size=(interior.sum(), 2))
    return pts, render.grid_faces(n)


@pytest.mark.parametrize("snap, dtype", [(False, np.float64), (True, np.float32)])
def test_grid_mesh_is_watertight(snap, dtype):
    w, h = W, H
    rng = np.random.default_rng(5)
    lo, hi = 4.0, 28.0
    pts, faces = _jittered_grid(9, lo, hi, rng, jitter=0.9, snap=snap)
    e1, e2 = pts[faces[:, 1]] - pts[faces[:, 0]], pts[faces[:, 2]] - pts[faces[:, 0]]
    orientation = np.sign(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    assert np.all(orientation == orientation[0])  # no folded triangles
    # Shuffle the faces and flip some windings: neither may matter.
    faces = faces[rng.permutation(len(faces))]
    flip = rng.random(len(faces)) < 0.5
    faces[flip] = faces[flip][:, ::-1]
    clip = _pixel_clip(pts, width=w, height=h).astype(dtype)
    count = np.asarray(_coverage_count(clip, faces, width=w, height=h))
    px, py = _centres(w, h)
    strictly_inside = (px > lo) & (px < hi) & (py > lo) & (py < hi)
    assert count.max() == 1
    assert np.all(count[strictly_inside] == 1)
    assert np.all(count[(px < lo) | (px > hi) | (py < lo) | (py > hi)] == 0)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_fan_around_a_pixel_centre_is_watertight(dtype):
    # 12 triangles meeting at a vertex exactly on a pixel centre: covered by exactly one.
    w, h = W, H
    c = np.array([12.5, 12.5])
    ang = np.linspace(0, 2 * np.pi, 13)[:-1]
    ring = c + 8 * np.stack([np.cos(ang), np.sin(ang)], -1)
    ring[::3] = np.round(ring[::3]) + 0.5  # some spokes through further centres
    pts = np.concatenate([c[None], ring])
    faces = np.array([[0, 1 + k, 1 + (k + 1) % 12] for k in range(12)])
    clip = _pixel_clip(pts, width=w, height=h).astype(dtype)
    count = np.asarray(_coverage_count(clip, faces, width=w, height=h))
    assert count.max() == 1 and count[12, 12] == 1
    assert np.all(count[9:16, 9:16] == 1)


def test_nearer_triangle_wins_regardless_of_order():
    w, h = W, H
    near_tri = _pixel_clip([[0, 0], [w, 0], [0, w]], z=-0.2, width=w, height=h)
    far_tri = _pixel_clip([[0, 0], [w, 0], [w, w]], z=0.5, width=w, height=h)
    for order in (0, 1):
        clip = np.concatenate([near_tri, far_tri] if order == 0 else [far_tri, near_tri])
        faces = np.array([[0, 1, 2], [3, 4, 5]])
        frag = _raster_clip(clip, faces)
        near_id = 0 if order == 0 else 1
        both = np.asarray(_coverage_count(clip, faces, width=w, height=h)) == 2
        assert both.sum() > 20
        assert np.all(np.asarray(frag.triangle_id)[both] == near_id)
        assert np.allclose(np.asarray(frag.depth)[both], -0.2)
        only_far = np.asarray(_raster_clip(clip, faces[1 - near_id: 2 - near_id]).covered) & ~both
        assert np.allclose(np.asarray(frag.depth)[only_far], 0.5)
    # Depth varying across triangles: two crossing planes, each wins where it is nearer.
    a = _pixel_clip([[0, 0], [2 * w, 0], [0, 2 * w]], z=np.array([-0.5, 0.5, -0.5]), width=w, height=h)
    b = _pixel_clip([[0, 0], [2 * w, 0], [0, 2 * w]], z=np.array([0.0, 0.0, 0.0]), width=w, height=h)
    frag = _raster_clip(np.concatenate([a, b]), np.array([[0, 1, 2], [3, 4, 5]]))
    px, _ = _centres(w, h)
    za = -0.5 + px / (2 * w)  # plane a's NDC depth at the centre
    ids = np.asarray(frag.triangle_id)
    assert np.all(ids[za < -1e-9] == 0) and np.all(ids[za > 1e-9] == 1)


def _perspective_scene(n=6):
    cam = render.look_at((0.4, 1.1, 2.2), (0.0, -0.3, 0.0), fov_y_deg=55.0, width=48, height=40, near=0.1,
                         far=10.0)
    # A tilted planar grid: y = -0.3 + 0.2 x - 0.1 z over [-1, 1]².
    t = np.linspace(-1, 1, n)
    z, x = np.meshgrid(t, t, indexing="ij")
    y = -0.3 + 0.2 * x - 0.1 * z
    verts = np.stack([x, y, z], -1).reshape(-1, 3)
    return cam, verts, render.grid_faces(n), np.array([-0.2, 1.0, 0.1]) / np.linalg.norm([-0.2, 1.0, 0.1])


def test_interpolated_position_equals_ray_plane_hit():
    cam, verts, faces, normal = _perspective_scene()
    frag = render.rasterize(cam, verts, faces)
    pos = np.asarray(render.interpolate(verts, faces, frag))
    cov = np.asarray(frag.covered)
    assert cov.sum() > 300
    px, py = _centres(cam.width, cam.height)
    origin, direction = (np.asarray(a) for a in render.pixel_ray(cam, px, py))
    point_on_plane = np.array([0.0, -0.3, 0.0])
    t = ((point_on_plane - origin) @ normal) / (direction @ normal)
    hit = origin + t[..., None] * direction
    assert np.max(np.abs(pos[cov] - hit[cov])) < 1e-9
    depth = np.asarray(render.linear_depth(cam, frag.depth))
    assert np.allclose(depth[cov], ((hit - np.asarray(cam.eye)) @ np.asarray(cam.forward))[cov], atol=1e-9)
    assert np.all(pos[~cov] == 0) and np.all(np.isinf(np.asarray(frag.depth)[~cov]))
    b = np.asarray(frag.barycentrics)[cov]
    assert np.allclose(b.sum(-1), 1) and b.min() > -1e-9
    # Coverage agrees with the analytic footprint: covered iff the hit lies in the square.
    inside = (np.abs(hit[..., 0]) < 1 - 1e-6) & (np.abs(hit[..., 2]) < 1 - 1e-6) & (t > 0)
    boundary = (np.abs(np.abs(hit[..., 0]) - 1) < 1e-6) | (np.abs(np.abs(hit[..., 2]) - 1) < 1e-6)
    assert np.array_equal(cov[~boundary], inside[~boundary])


def test_interpolation_float32():
    cam, verts, faces, normal = _perspective_scene()
    cam32 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), cam)
    frag = render.rasterize(cam32, jnp.asarray(verts, jnp.float32), faces)
    pos = np.asarray(render.interpolate(jnp.asarray(verts, jnp.float32), faces, frag))
    ref = np.asarray(render.interpolate(verts, faces, render.rasterize(cam, verts, faces)))
    cov = np.asarray(frag.covered)
    assert pos.dtype == np.float32 and cov.sum() > 300
    assert np.max(np.abs(pos[cov] - ref[cov])) < 2e-5


def _ray_triangle(origin, direction, tri):
    """Möller–Trumbore, float64: hit distance (inf where none) of rays with one triangle."""
    e1, e2 = tri[1] - tri[0], tri[2] - tri[0]
    p = np.cross(direction, e2)
    det = p @ e1
    s = origin - tri[0]
    u = np.sum(s * p, -1) / det
    q = np.cross(s, e1)
    v = np.sum(direction * q, -1) / det
    t = (q @ e2) / det
    ok = (u > 0) & (v > 0) & (u + v < 1)
    margin = np.minimum(np.minimum(u, v), 1 - u - v)
    return np.where(ok, t, np.inf), np.abs(margin)


@pytest.mark.parametrize("behind", [0, 1, 2, 3])
def test_near_plane_clipping(behind):
    """Vertices behind the camera: only the part in front of the near plane renders."""
    cam = render.look_at((0, 0, 0), (0, 0, -1), fov_y_deg=90.0, width=40, height=40, near=0.2, far=50.0)
    front = [[0.2, 0.3, -3.0], [-3.0, -1.0, -2.0], [2.0, 1.5, -1.5]]
    back = [[-2.0, -1.5, 1.5], [-3.0, -1.0, 2.0], [3.0, -1.0, 2.5]]
    tri = np.array(front[: 3 - behind] + back[3 - behind:])
    frag = render.rasterize(cam, tri, np.array([[0, 1, 2]]))
    px, py = _centres(40, 40)
    origin, direction = (np.asarray(a) for a in render.pixel_ray(cam, px, py))
    t, margin = _ray_triangle(origin, direction, tri)
    dist = t * (direction @ np.asarray(cam.forward))  # distance along the view axis
    expected = np.isfinite(t) & (t > 0) & (dist >= 0.2)
    clear = (margin > 1e-3) & (np.abs(dist - 0.2) > 1e-3)
    cov = np.asarray(frag.covered)
    assert np.array_equal(cov[clear], expected[clear])
    if behind < 3:
        assert expected.sum() > 20
    else:
        assert cov.sum() == 0
    pos = np.asarray(render.interpolate(tri, np.array([[0, 1, 2]]), frag))
    normal = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    t_plane = ((tri[0] - origin) @ normal) / (direction @ normal)
    hit = origin + t_plane[..., None] * direction
    assert np.all(np.isfinite(pos)) and np.all(np.isfinite(np.asarray(frag.barycentrics)))
    assert np.max(np.abs(pos[cov] - hit[cov]), initial=0) < 1e-8
    assert np.all(np.asarray(frag.depth)[cov] >= -1 - 1e-9)


def test_mesh_through_the_near_plane_is_watertight():
    """A floor grid reaching behind the camera: every pixel that sees it is covered once."""
    cam = render.look_at((0.1, 0.0, 0.0), (0.1, -0.3, -1.0), fov_y_deg=70.0, width=W, height=H, near=0.3,
                         far=50.0)
    rng = np.random.default_rng(2)
    n = 7
    t = np.linspace(-6, 6, n)
    z, x = np.meshgrid(t, t, indexing="ij")
    verts = np.stack([x, np.full_like(x, -1.0), z], -1).reshape(-1, 3)
    verts[:, [0, 2]] += rng.uniform(-0.4, 0.4, size=(n * n, 2)) * (np.abs(verts[:, [0, 2]]) < 5.9)
    faces = render.grid_faces(n)
    clip = render.project(cam, verts)
    count = np.asarray(_coverage_count(clip, faces))
    point, hit = render.unproject_to_plane(cam, *_centres(W, H), y=-1.0)
    point, hit = np.asarray(point), np.asarray(hit)
    on_grid = hit & np.all(np.abs(point[..., [0, 2]]) < 5.5, axis=-1)
    dist = np.where(hit[..., None], point - np.asarray(cam.eye), 0) @ np.asarray(cam.forward)
    assert count.max() == 1
    assert on_grid.sum() > 200
    assert np.all(count[on_grid & (dist > 0.31)] == 1)
    # Second pieces of clipped quads live in `max_clipped` slots: too few are reported.
    behind = np.asarray(clip[:, 2] + clip[:, 3] < 0)[faces].sum(-1)
    quads = int(np.sum(behind == 1))
    assert quads >= 2
    full = _raster_clip(clip, faces)
    exact = _raster_clip(clip, faces, max_clipped=quads)
    short = _raster_clip(clip, faces, max_clipped=quads - 1)
    assert int(full.overflow) == 0 and int(exact.overflow) == 0 and int(short.overflow) == 1
    assert np.array_equal(np.asarray(exact.triangle_id), np.asarray(full.triangle_id))


def test_mirrored_render_is_the_reflected_scene():
    cam, verts, faces, _ = _perspective_scene()
    verts = verts + [0, 0.8, 0]  # above the plane y = 0
    m = render.mirror(cam)
    reflected = verts * [1, -1, 1]
    a = render.rasterize(m, verts, faces)
    b = render.rasterize(cam, reflected, faces)
    assert np.asarray(a.covered).sum() > 300
    assert np.array_equal(np.asarray(a.triangle_id), np.asarray(b.triangle_id))
    assert np.allclose(np.asarray(a.barycentrics), np.asarray(b.barycentrics), atol=1e-9)
    # A scene symmetric about y = 0 looks the same from the mirrored camera.
    sym_v = np.concatenate([verts, reflected])
    sym_f = np.concatenate([faces, faces + len(verts)])
    c, d = render.rasterize(m, sym_v, sym_f), render.rasterize(cam, sym_v, sym_f)
    assert np.allclose(np.asarray(c.depth), np.asarray(d.depth), atol=1e-9)
    pos_c = np.asarray(render.interpolate(sym_v, sym_f, c))
    pos_d = np.asarray(render.interpolate(sym_v, sym_f, d))
    assert np.allclose(pos_c * [1, -1, 1], pos_d, atol=1e-9)


def test_budget_overflow_is_reported():
    cam, verts, faces, _ = _perspective_scene()
    rows, frags = render.work_needed(render.project(cam, verts), faces, width=cam.width, height=cam.height)
    full = render.rasterize(cam, verts, faces, max_rows=rows, max_fragments=frags)
    ref = render.rasterize(cam, verts, faces)
    assert int(full.overflow) == 0 and np.array_equal(np.asarray(full.triangle_id), np.asarray(ref.triangle_id))
    short = render.rasterize(cam, verts, faces, max_rows=rows, max_fragments=frags - 50)
    assert int(short.overflow) == 50
    bbox_rows, bbox_frags = render.work_needed(render.project(cam, verts), faces, width=cam.width,
                                               height=cam.height, method="bbox")
    assert bbox_rows == rows and bbox_frags > frags  # spans need less work than bounding boxes


def test_interpolate_gradients():
    cam, verts, faces, _ = _perspective_scene()  # the other tests' mesh: its programs are compiled
    frag = render.rasterize(cam, verts, faces)
    rng = np.random.default_rng(0)
    attrs = rng.normal(size=(len(verts), 2))
    weights = rng.normal(size=(cam.height, cam.width, 2))
    loss = lambda a, faces, frag, weights: jnp.sum(render.interpolate(a, faces, frag) * weights)
    g = np.asarray(jax.jit(jax.grad(loss))(attrs, faces, frag, weights))  # one program, no captured constants
    # Linear in the attributes: the gradient is the scatter of barycentric weights.
    b, ids = np.asarray(frag.barycentrics), np.asarray(frag.triangle_id)
    expected = np.zeros_like(attrs)
    cov = ids >= 0
    np.add.at(expected, faces[ids[cov]], b[cov][..., None] * weights[cov][:, None, :])
    assert np.allclose(g, expected, atol=1e-12)
    # Through the vertex positions (fixed coverage): matches central differences.
    def pos_loss(v, cam, faces, attrs, weights):
        return jnp.sum(render.interpolate(attrs, faces, render.rasterize(cam, v, faces)) * weights)

    gv = np.asarray(jax.jit(jax.grad(pos_loss))(jnp.asarray(verts), cam, faces, attrs, weights))
    direction = rng.normal(size=verts.shape)
    eps = 1e-6
    fd = (pos_loss(verts + eps * direction, cam, faces, attrs, weights)
          - pos_loss(verts - eps * direction, cam, faces, attrs, weights)) / (2 * eps)
    assert np.isfinite(gv).all() and np.any(gv != 0)
    assert np.isclose(np.sum(gv * direction), fd, rtol=1e-5, atol=1e-7)


def test_grid_mesh_shapes_and_placement():
    h = np.random.default_rng(0).normal(size=(5, 5))
    v, f = render.grid_mesh(h)
    assert v.shape == (25, 3) and f.shape == (32, 3) and f.dtype == np.int32
    assert np.allclose(np.asarray(v)[7], [-1 + 2.5 * 0.4, h[1, 2], -1 + 1.5 * 0.4])
    with pytest.raises(ValueError, match="height"):
        render.grid_mesh(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="faces"):
        render.rasterize_clip(np.zeros((3, 4)), np.zeros((2, 4), int), width=4, height=4)
    with pytest.raises(ValueError, match="method"):
        render.rasterize_clip(np.zeros((3, 4)), np.zeros((1, 3), int), width=4, height=4, method="tiles")


def test_new_camera_or_vertices_do_not_recompile():
    cam, verts, faces, _ = _perspective_scene()
    render.rasterize(cam, verts, faces)
    before = render.raster._rasterize._cache_size()
    other = render.look_at((-0.5, 0.9, 2.0), (0.1, -0.2, 0.0), fov_y_deg=40.0, width=cam.width, height=cam.height,
                           near=0.2, far=5.0)
    frag = render.rasterize(other, verts + 0.05, faces)
    assert render.raster._rasterize._cache_size() == before
    assert np.asarray(frag.covered).sum() > 100


# ----------------------------------------------------------------------------- heightfield rays
# The water surface is ray-cast per pixel (`render.heightfield`) instead of rasterised.


def _rays(n_side=24, eye=(0.3, 2.0, 1.6)):
    cam = render.look_at(eye, (0.0, 0.0, -0.1), fov_y_deg=50.0, width=n_side, height=n_side)
    jj, ii = jnp.meshgrid(jnp.arange(n_side) + 0.5, jnp.arange(n_side) + 0.5)
    return render.pixel_ray(cam, jj, ii)


def test_heightfield_hits_a_tilted_plane_exactly():
    # A plane is its own bilinear interpolant: hits, and normals away from the border, are exact.
    n = 16
    x, z = np.meshgrid(-1 + (np.arange(n) + 0.5) * 2 / n, -1 + (np.arange(n) + 0.5) * 2 / n)
    a, b, c = 0.05, -0.03, 0.01
    height = jnp.asarray(a * x + b * z + c)
    origin, direction = _rays()
    t, hit = render.heightfield.intersect(height, origin, direction)
    o, d = np.asarray(origin), np.asarray(direction)
    # Ray–plane y = a x + b z + c: (o + t d)·(−a, 1, −b) = c.
    normal = np.array([-a, 1.0, -b])
    t_exact = (c - o @ normal) / (d @ normal)
    p = o + t_exact[..., None] * d
    edge = 1 - 1 / n
    inside = (np.abs(p[..., 0]) <= edge) & (np.abs(p[..., 2]) <= edge)
    assert np.array_equal(np.asarray(hit)[inside], np.ones(inside.sum(), bool))
    assert not np.asarray(hit)[(np.abs(p[..., 0]) > edge + 0.02) | (np.abs(p[..., 2]) > edge + 0.02)].any()
    np.testing.assert_allclose(np.asarray(t)[inside], t_exact[inside], rtol=1e-9)
    interior = (np.abs(p[..., 0]) < edge - 2 / n) & (np.abs(p[..., 2]) < edge - 2 / n)
    got = render.heightfield.surface_normal(render.heightfield.slope_table(height), n, p[..., 0], p[..., 2])
    np.testing.assert_allclose(np.asarray(got)[interior], np.broadcast_to(normal / np.linalg.norm(normal),
                                                                           (interior.sum(), 3)), rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("eye", [(0.3, 2.0, 1.6), (0.2, -0.6, 0.5)])
def test_heightfield_hit_is_the_first_crossing_of_waves(eye):
    # Seen from above and from below: the hit lies on the surface, and the ray does not cross
    # the surface anywhere before it (densely sampled).
    n = 24
    x, z = np.meshgrid(-1 + (np.arange(n) + 0.5) * 2 / n, -1 + (np.arange(n) + 0.5) * 2 / n)
    height = jnp.asarray(0.02 * np.cos(7 * x + 1) * np.cos(5 * z))
    origin, direction = _rays(eye=eye)
    o, d = np.asarray(origin), np.asarray(direction)

    def residual(t):
        p = o + t[..., None] * d
        return p[..., 1] - np.asarray(render.heightfield.surface_height(height, p[..., 0], p[..., 2]))

    # The default refinements land within a few nanometres of a 2 cm wave; more converge fully.
    t_fast, hit_fast = (np.asarray(a) for a in render.heightfield.intersect(height, origin, direction))
    t, hit = (np.asarray(a) for a in render.heightfield.intersect(height, origin, direction, refine=10))
    assert hit.sum() > 100 and np.array_equal(hit, hit_fast)
    assert np.abs(residual(t_fast)[hit]).max() < 1e-6
    np.testing.assert_allclose(residual(t)[hit], 0.0, atol=1e-12)
    s = t[..., None] * np.linspace(0.0, 0.995, 400)
    q = o[..., None, :] + s[..., None] * d[..., None, :]
    gap = q[..., 1] - np.asarray(render.heightfield.surface_height(height, q[..., 0], q[..., 2]))
    start = np.sign(gap[..., :1])
    assert np.all((np.sign(gap) == start)[hit])
