"""Exact triangle footprints (`jaxcaustics.triangles`): the overlap of known triangles with
pixel boxes against polygon clipping (slivers, triangles larger than the window, partly
outside it), the splat against a plain per-triangle implementation (folds, the floor's edge),
flat lattices exactly 1, flux conservation, degenerate footprints and gradient checks."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcaustics.triangles import MIN_AREA, triangle_areas, triangle_coverage, triangle_splat
from helpers import check_grads64, jittered_lattice


# --- a plain reference: Sutherland–Hodgman clipping of each triangle against each pixel -------


def _clip(poly, axis, bound, keep_above):
    out = []
    for p, q in zip(poly, poly[1:] + poly[:1]):
        p_in = p[axis] >= bound if keep_above else p[axis] <= bound
        q_in = q[axis] >= bound if keep_above else q[axis] <= bound
        if p_in:
            out.append(p)
        if p_in != q_in:
            out.append(p + (bound - p[axis]) / (q[axis] - p[axis]) * (q - p))
    return out


def _area(poly):
    if len(poly) < 3:
        return 0.0
    return 0.5 * sum(p[0] * q[1] - q[0] * p[1] for p, q in zip(poly, poly[1:] + poly[:1]))


def clipped_area(tri, x0, z0):
    """Signed area of triangle `tri` ((3, 2) array of (x, z)) inside `[x0, x0+1] × [z0, z0+1]`."""
    poly = [np.asarray(v, np.float64) for v in tri]
    for axis, bound, above in ((0, x0, True), (0, x0 + 1, False), (1, z0, True), (1, z0 + 1, False)):
        poly = _clip(poly, axis, bound, above)
    return _area(poly)


def reference_coverage(tri, taps):
    return np.array([[clipped_area(tri, k, l) for k in range(taps)] for l in range(taps)])


def reference_splat(px, pz, flux, r):
    """Every triangle `(00, 01, 11)`, `(00, 11, 10)` of every cell, density flux / area, clipped
    against every pixel of the floor (pixel (i, j) = [j − ½, j + ½] × [i − ½, i + ½])."""
    px, pz, flux = (np.asarray(a, np.float64) for a in (px, pz, flux))
    image = np.zeros((r, r))
    m = flux.shape[-1]
    for a in range(m):
        for b in range(m):
            c = {key: np.array([px[a + di, b + dj], pz[a + di, b + dj]]) + 0.5
                 for key, (di, dj) in dict(c00=(0, 0), c01=(0, 1), c10=(1, 0), c11=(1, 1)).items()}
            for t, tri in enumerate(((c["c00"], c["c01"], c["c11"]), (c["c00"], c["c11"], c["c10"]))):
                area = _area(list(tri))
                for i in range(r):
                    for j in range(r):
                        image[i, j] += flux[t, a, b] * clipped_area(tri, j, i) / area
    return image


# --- coverage of known triangles ------------------------------------------------------------


def coverage(tri, taps):
    tri = jnp.asarray(tri, jnp.float64)
    return np.asarray(triangle_coverage(tri[:, 0], tri[:, 1], taps))


def test_known_triangles():
    # Half a pixel, both orientations.
    np.testing.assert_allclose(coverage([[0, 0], [1, 0], [1, 1]], 2), [[0.5, 0], [0, 0]], atol=1e-15)
    np.testing.assert_allclose(coverage([[0, 0], [1, 1], [1, 0]], 2), [[-0.5, 0], [0, 0]], atol=1e-15)
    # A triangle much larger than the window covers every pixel completely.
    np.testing.assert_allclose(coverage([[-50, -50], [80, -50], [-50, 80]], 4), np.ones((4, 4)), atol=1e-12)
    # Entirely outside: nothing.
    np.testing.assert_array_equal(coverage([[5, 5], [7, 5], [5, 7]], 3), np.zeros((3, 3)))
    # A horizontal sliver along a row boundary: its area, split between the columns it spans.
    thin = (1.0 + 1e-9) - 1.0  # the representable height (exact difference)
    c = coverage([[0.25, 1.0], [2.75, 1.0], [0.25, 1.0 + thin]], 3)
    np.testing.assert_allclose(c.sum(), 0.5 * 2.5 * thin, rtol=0, atol=1e-15)  # ~eps absolute
    np.testing.assert_allclose(c[0], 0.0, atol=1e-15)  # on the boundary, in the row above


@pytest.mark.parametrize("kind", ["random", "sliver", "flat", "vertical", "large", "outside"])
def test_coverage_matches_polygon_clipping(kind):
    rng = np.random.default_rng(len(kind))
    taps = 5
    worst = 0.0
    for _ in range(40):
        tri = rng.uniform(-1, taps + 1, size=(3, 2))
        if kind == "sliver":  # a needle: third vertex almost on the first edge
            tri[2] = tri[0] + rng.uniform(0.2, 0.9) * (tri[1] - tri[0]) + rng.normal(size=2) * 1e-6
        elif kind == "flat":  # nearly horizontal edges
            tri[:, 1] = tri[0, 1] + rng.normal(size=3) * 1e-4
        elif kind == "vertical":  # two vertices on one column
            tri[1, 0] = tri[0, 0]
        elif kind == "large":  # larger than the window
            tri = rng.uniform(-30, 30 + taps, size=(3, 2))
        elif kind == "outside":  # partly off the window
            tri = rng.uniform(-4, 2, size=(3, 2))
        got = coverage(tri, taps)
        want = reference_coverage(tri, taps)
        worst = max(worst, np.abs(got - want).max())
        np.testing.assert_allclose(got.sum(), want.sum(), atol=1e-11)
    assert worst < 1e-11


def test_coverage_float32_sums_to_the_area():
    rng = np.random.default_rng(3)
    tri = jnp.asarray(rng.uniform(0, 6, size=(3, 200)), jnp.float32), jnp.asarray(rng.uniform(0, 6, size=(3, 200)), jnp.float32)
    cov = triangle_coverage(*tri, 7)
    assert cov.dtype == jnp.float32
    x, z = (np.asarray(a, np.float64) for a in tri)
    area = 0.5 * ((x[1] - x[0]) * (z[2] - z[0]) - (x[2] - x[0]) * (z[1] - z[0]))
    np.testing.assert_allclose(np.asarray(cov, np.float64).sum(axis=(0, 1)), area, atol=2e-5)


# --- the splat ----------------------------------------------------------------------------------


def random_cells(m, r, seed, spread, margin=0.0):
    px, pz = jittered_lattice(m, r, seed, spread, margin)
    flux = np.random.default_rng(seed + 1).uniform(0.5, 1.5, size=(2, m, m))
    return tuple(jnp.asarray(a) for a in (px, pz, flux))


def taps_for(m, r):
    return -(-r // m) + 2


_splat_jit = jax.jit(triangle_splat, static_argnums=(3, 4))


def _inverted_triangles(px, pz):
    corners = lambda a: (a[:-1, :-1], a[:-1, 1:], a[1:, :-1], a[1:, 1:])  # noqa: E731
    return int(jnp.sum(triangle_areas(*corners(px), *corners(pz)) < 0))


@pytest.mark.parametrize("spread,margin,kind", [
    (0.15, 0.0, "unfolded"),
    (0.6, 0.0, "folded"),   # inverted triangles add up
    (0.2, 1.5, "off"),      # partly off the floor: that part is lost
])
def test_splat_matches_reference(spread, margin, kind):
    # One shape for every case (each program compiles once): 4² cells over a 6² map, windows
    # of 6 (unrolled) and 10 (`lax.scan` over the window pixels), both wide enough that
    # nothing is shrunk (checked).
    m, r = 4, 6
    px, pz, flux = random_cells(m, r, seed=7, spread=spread, margin=margin)
    assert (_inverted_triangles(px, pz) > 0) == (kind == "folded")
    if kind == "off":
        assert float(jnp.min(px)) < -1.5 and float(jnp.max(pz)) > r + 0.5
    xs = jnp.stack([px[:-1, :-1], px[:-1, 1:], px[1:, :-1], px[1:, 1:]])
    zs = jnp.stack([pz[:-1, :-1], pz[:-1, 1:], pz[1:, :-1], pz[1:, 1:]])
    extent = float(jnp.max(jnp.maximum(jnp.ptp(xs, axis=0), jnp.ptp(zs, axis=0))))
    assert extent < 6 - 1 - 0.05  # the widest quadrilateral fits a window of 6
    want = reference_splat(px, pz, flux, r)
    for taps in (6, 10):
        got = _splat_jit(px, pz, flux, r, taps)
        np.testing.assert_allclose(np.asarray(got), want, rtol=1e-11, atol=1e-11)


def test_flat_lattice_is_exactly_one():
    for m, r in [(8, 8), (8, 20), (12, 8), (7, 30)]:
        c = jnp.linspace(-0.5, r - 0.5, m + 1)
        pz, px = jnp.meshgrid(c, c, indexing="ij")
        area = triangle_areas(*(a[s] for a in (px, pz) for s in (
            (slice(None, -1), slice(None, -1)), (slice(None, -1), slice(1, None)),
            (slice(1, None), slice(None, -1)), (slice(1, None), slice(1, None)))))
        image = triangle_splat(px, pz, area, r, taps_for(m, r))
        np.testing.assert_allclose(np.asarray(image), 1.0, rtol=0, atol=1e-12)


def test_triangle_larger_than_the_map_and_partly_off_the_floor():
    r = 6
    # One cell, its quad covering [−4, 9]² ⊃ the floor [−½, 5½]²: the floor holds the fraction
    # of its area that lies on it, uniformly.
    px = jnp.array([[-4.0, 9.0], [-4.0, 9.0]])
    pz = jnp.array([[-4.0, -4.0], [9.0, 9.0]])
    flux = jnp.full((2, 1, 1), 13.0 * 13.0 / 2)
    image = triangle_splat(px, pz, flux, r, 15)
    np.testing.assert_allclose(np.asarray(image), 1.0, atol=1e-12)
    # Half of a cell off the left edge: half its flux lands.
    px = jnp.array([[-1.5, 0.5], [-1.5, 0.5]])
    pz = jnp.array([[3.0, 3.0], [5.0, 5.0]])
    image = triangle_splat(px, pz, jnp.ones((2, 1, 1)), 8, 4)
    np.testing.assert_allclose(float(jnp.sum(image)), 1.0, rtol=1e-12)


def test_wide_quads_are_shrunk_and_keep_their_flux():
    px, pz, flux = random_cells(4, 16, seed=2, spread=0.05)
    mid = 11.5  # cells ~5.6 px wide, windows of 5 (4 px fit), all on the 24² floor
    px, pz = mid + 1.4 * (px + 4 - mid), mid + 1.4 * (pz + 4 - mid)
    assert all(float(jnp.min(a)) > -0.5 and float(jnp.max(a)) < 23.5 for a in (px, pz))
    image = triangle_splat(px, pz, flux, 24, 5)
    np.testing.assert_allclose(float(jnp.sum(image)), float(jnp.sum(flux)), rtol=1e-12)


def test_degenerate_footprints_are_finite_and_keep_their_flux():
    m, r = 4, 8
    px = jnp.full((m + 1, m + 1), 3.3)
    pz = jnp.full((m + 1, m + 1), 4.7)
    flux = jnp.ones((2, m, m))
    image = triangle_splat(px, pz, flux, r, taps_for(m, r))
    assert np.isfinite(np.asarray(image)).all()
    np.testing.assert_allclose(float(jnp.sum(image)), 2 * m * m, rtol=1e-12)
    grads = jax.grad(lambda *a: jnp.sum(triangle_splat(*a, r, taps_for(m, r)) ** 2), argnums=(0, 1, 2))(px, pz, flux)
    assert all(np.isfinite(np.asarray(g)).all() for g in grads)
    # A sliver just above MIN_AREA keeps its exact shape and flux.
    px = jnp.array([[1.0, 4.0], [1.0, 4.0]])
    pz = jnp.array([[2.0, 2.0], [2.0 + 3 * MIN_AREA, 2.0 + 3 * MIN_AREA]])
    image = triangle_splat(px, pz, jnp.ones((2, 1, 1)), 8, 6)
    np.testing.assert_allclose(float(jnp.sum(image)), 2.0, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(image[2, 1:5]), [1 / 3, 2 / 3, 2 / 3, 1 / 3], rtol=1e-12)


def test_vmap_matches_loop():
    r, m = 8, 4
    batch = [random_cells(m, r, seed=s, spread=0.3) for s in range(3)]
    px, pz, flux = (jnp.stack(a) for a in zip(*batch))
    f = lambda px, pz, flux: triangle_splat(px, pz, flux, r, taps_for(m, r), valid=True)  # noqa: E731
    out = jax.vmap(f)(px, pz, flux)
    for k, args in enumerate(batch):
        np.testing.assert_allclose(np.asarray(out[k]), np.asarray(f(*args)), atol=1e-13)


def _splat_4_8(px, pz, flux):
    return triangle_splat(px, pz, flux, 8, taps_for(4, 8))


def _splat_wide(px, pz, flux):
    return triangle_splat(px, pz, flux, 4, 7)  # wider than UNROLL_TAPS: the lax.scan path


@pytest.mark.parametrize("spread", [0.1, 0.6])  # away from folds / folded
def test_check_grads(spread):
    px, pz, flux = random_cells(4, 8, seed=7, spread=spread)
    assert (_inverted_triangles(px, pz) > 0) == (spread > 0.5)
    check_grads64(_splat_4_8, (px, pz, flux), modes=("rev",))  # reverse mode only (custom VJP)


def test_check_grads_wide_windows():
    px, pz, flux = random_cells(2, 4, seed=0, spread=0.5, margin=0.5)
    assert _inverted_triangles(px, pz) > 0
    check_grads64(_splat_wide, (px, pz, flux), modes=("rev",))
