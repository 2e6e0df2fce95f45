"""The exact reference photon tracer `jaxcaustics.reference.floor_caustics` and the test surfaces."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcaustics import grid
from jaxcaustics import reference as ref
from jaxcaustics import analytic as S

IOR = 1.333


# --------------------------------------------------------------------------------------------
# independent numpy optics


def np_refract(l, n, ior):
    """Snell refraction (numpy), rows of unit `l` and unit normals `n`."""
    eta = 1.0 / ior
    ci = -np.sum(l * n, -1)
    ct = np.sqrt(1 - eta**2 * (1 - ci**2))
    return eta * l + (eta * ci - ct)[:, None] * n, ci, ct


def np_fresnel(ci, ct, ior):
    rs = (ci - ior * ct) / (ci + ior * ct)
    rp = (ior * ci - ct) / (ior * ci + ct)
    return 1 - 0.5 * (rs**2 + rp**2)


def np_gauss(c, a, w):
    def h(x, z):
        return a * np.exp(-((x - c[0]) ** 2 + (z - c[1]) ** 2) / (2 * w * w))

    def g(x, z):
        v = h(x, z) / (w * w)
        return -v * (x - c[0]), -v * (z - c[1])

    return h, g


def np_trace(h, g, x0, z0, l, depth, ior):
    """Floor points by plain bisection (numpy, 200 halvings) on f(y) = y − h(line(y))."""
    l = np.asarray(l, float) / np.linalg.norm(l)
    ax, az = l[0] / l[1], l[2] / l[1]
    lo, hi = np.full_like(x0, -1.0), np.full_like(x0, 1.0)  # |h| < 1 here: f(-1) < 0 < f(1)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        pos = mid - h(x0 + mid * ax, z0 + mid * az) > 0
        hi, lo = np.where(pos, mid, hi), np.where(pos, lo, mid)
    y = 0.5 * (lo + hi)
    px, pz = x0 + y * ax, z0 + y * az
    gx, gz = g(px, pz)
    n = np.stack([-gx, np.ones_like(gx), -gz], -1) / np.sqrt(1 + gx**2 + gz**2)[:, None]
    t, ci, ct = np_refract(np.broadcast_to(l, n.shape), n, ior)
    s = (-depth - y) / t[:, 1]
    return px + s * t[:, 0], pz + s * t[:, 2], np_fresnel(ci, ct, ior), t


# --------------------------------------------------------------------------------------------
# flat water


@pytest.mark.parametrize("height", ["samples", "flat", "float32"])
def test_flat_vertical_is_exactly_one(height):
    if height == "samples":
        h = jnp.zeros((16, 16))
    elif height == "float32":
        h = jnp.zeros((16, 16), jnp.float32)
    else:
        h = S.Flat()
    a = ref.floor_caustics(h, resolution=16, photons_per_pixel=16)
    assert a.shape == (16, 16)
    assert a.dtype == (jnp.float32 if height == "float32" else jnp.float64)
    np.testing.assert_array_equal(np.asarray(a), 1.0)


def _flat_shift(l, depth, ior, c=0.0):
    """Horizontal floor displacement of the sun beam through flat water at height `c`."""
    l = np.asarray(l, float) / np.linalg.norm(l)
    t, _, _ = np_refract(l[None], np.array([[0.0, 1.0, 0.0]]), ior)
    t = t[0]
    return (c * l[0] / l[1] - (depth + c) * t[0] / t[1], c * l[2] / l[1] - (depth + c) * t[2] / t[1])


def _lit_masks(r, sx, sz):
    """Pixels fully inside / fully outside the pool square shifted by (sx, sz)."""
    edges = np.linspace(-1, 1, r + 1)
    lo, hi = edges[:-1], edges[1:]
    in_x, out_x = (lo >= -1 + sx) & (hi <= 1 + sx), (hi <= -1 + sx) | (lo >= 1 + sx)
    in_z, out_z = (lo >= -1 + sz) & (hi <= 1 + sz), (hi <= -1 + sz) | (lo >= 1 + sz)
    return in_z[:, None] & in_x[None, :], out_z[:, None] | out_x[None, :]


@pytest.mark.parametrize("offset", [0.0, 0.1])
def test_flat_tilted_lit_and_dark_strips(offset):
    """Tilted sun on flat water (at rest, or raised by 0.1): 1 where lit, exactly 0 on the strip
    the beam cannot reach, total flux = the lit area. The raised case needs the exact surface
    intersection (entering at y = 0.1, not y = 0): its shift differs by 0.011 from y = 0's."""
    l, depth, r = (0.4, -1.0, 0.2), 0.8, 32
    a = np.asarray(ref.floor_caustics(S.Flat(offset), resolution=r, light_dir=l, depth=depth,
                                      photons_per_pixel=16, seed=3))
    sx, sz = _flat_shift(l, depth, IOR, offset)
    lit, dark = _lit_masks(r, sx, sz)
    assert lit.sum() > 0.5 * r * r and dark.sum() > 2 * r
    np.testing.assert_array_equal(a[dark], 0.0)
    assert abs(a[lit].mean() - 1) < 3e-3
    assert np.abs(a[lit] - 1).max() < 0.4  # 16 photons a pixel, strata not aligned with pixels
    flux = a.sum() / r**2
    area = (1 - abs(sx) / 2) * (1 - abs(sz) / 2)
    assert abs(flux - area) < 1.5e-3
    if offset:
        nx, nz = _flat_shift(l, depth, IOR, 0.0)  # what ignoring the intersection would give
        assert abs((1 - abs(nx) / 2) * (1 - abs(nz) / 2) - area) > 4e-3


# --------------------------------------------------------------------------------------------
# flux


def test_flux_conserved_centred_bump():
    """Nothing leaves the square: fresnel=False conserves flux exactly (also past the fold);
    with Fresnel the flux equals Σ T/T_flat of the same photons (independent numpy)."""
    r, ppp = 32, 16
    for amp in (0.05, 0.2):  # 0.2: past the fold
        bump = S.GaussianBump((0.0, 0.0), amp, 0.2)
        a = ref.floor_caustics(bump, resolution=r, photons_per_pixel=ppp, fresnel=False)
        assert abs(float(a.sum()) / r**2 - 1) < 1e-12
    x0, z0 = (np.asarray(v) for v in ref.entry_points(r, ppp, seed=0))
    assert x0.shape == (r * r * ppp,)
    h, g = np_gauss((0.0, 0.0), 0.2, 0.2)
    gx, gz = g(x0, z0)
    n = np.stack([-gx, np.ones_like(gx), -gz], -1) / np.sqrt(1 + gx**2 + gz**2)[:, None]
    _, ci, ct = np_refract(np.broadcast_to([0.0, -1.0, 0.0], n.shape), n, IOR)
    expected = np.sum(np_fresnel(ci, ct, IOR) / np_fresnel(1.0, 1.0, IOR)) / (r * r * ppp)
    a = ref.floor_caustics(bump, resolution=r, photons_per_pixel=ppp)
    assert abs(float(a.sum()) / r**2 - expected) < 1e-12
    assert expected < 1


def test_photon_strata_past_two_to_the_31():
    """Chunks of a photon grid with more than 2³¹ strata (R = 256 with 65 536 photons per
    pixel: m = 65 536, m² = 2³²) start where int64 arithmetic says, and their strata are the
    row-major ones: the chunk indices never overflow int32 (they did, in float32 mode)."""
    m, batch = 65536, ref.BATCH
    nb = -(-m * m // batch)
    rows, cols = ref._batch_starts(nb, batch, m)
    first = np.arange(nb, dtype=np.int64) * batch
    np.testing.assert_array_equal(rows.astype(np.int64) * m + cols, first)
    assert rows.dtype == cols.dtype == np.int32
    key = jax.random.PRNGKey(0)
    for b in (0, nb // 2 + 1, nb - 1):  # the middle one starts mid-row
        f = jax.jit(lambda k, b, r0, c0: ref._batch_entry_points(k, b, r0, c0, batch, m, jnp.float32))
        x0, z0, valid = (np.asarray(v) for v in f(key, b, rows[b], cols[b]))
        k = first[b] + np.arange(batch)
        np.testing.assert_array_equal(valid, k < m * m)
        cell = 2.0 / m
        np.testing.assert_array_equal(np.floor((x0 + 1.0) / cell)[valid], (k % m)[valid])
        np.testing.assert_array_equal(np.floor((z0 + 1.0) / cell)[valid], (k // m)[valid])


# --------------------------------------------------------------------------------------------
# accuracy


@functools.partial(jax.jit, static_argnames=("r", "sub"))
def _box_paraxial(surface, r, sub=4):
    """Box average over each floor pixel of the paraxial intensity (with Fresnel; depth 1,
    vertical sun), by inverting the refraction map at `sub × sub` points per pixel (fixed-point
    iteration, a contraction for a small bump)."""
    f = (jnp.arange(r * sub) + 0.5) / (r * sub) * 2 - 1
    zf, xf = jnp.meshgrid(f, f, indexing="ij")

    def body(_, c):
        x, z = c
        px, pz, _ = ref.floor_point(surface, x, z, ior=IOR)
        return x - (px - xf), z - (pz - zf)

    x, z = jax.lax.fori_loop(0, 30, body, (xf, zf))
    px, pz, _ = ref.floor_point(surface, x, z, ior=IOR)
    miss = jnp.maximum(jnp.abs(px - xf).max(), jnp.abs(pz - zf).max())
    inten = S.paraxial_intensity(surface, x, z, 1.0, IOR, fresnel=True)
    return ref.box_downsample(inten, sub), miss


def test_small_bump_matches_paraxial_intensity():
    """A small bump (max 1.6×): the histogram at 1024 photons/pixel matches the box-averaged
    1/|det J| (with Fresnel) to 3 % per pixel and 0.5 % RMS. The difference is photon noise:
    measured RMS 0.020, 0.0082, 0.0028, 0.0011 at 64, 256, 1024, 4096 photons/pixel."""
    bump = S.GaussianBump((0.05, -0.1), 0.03, 0.2)
    r = 32
    a = np.asarray(ref.floor_caustics(bump, resolution=r, photons_per_pixel=1024))
    b, miss = _box_paraxial(bump, r)
    b = np.asarray(b)
    assert float(miss) < 1e-12
    assert b.max() > 1.5
    err = a - b
    assert np.abs(err).max() < 0.03
    assert np.sqrt(np.mean(err**2)) < 0.005
    assert float(ref.caustic_error(a, b)) < 0.08  # measured 0.055: a weak caustic


def test_convergence_rate_in_photons():
    """RMS error vs a 1024-photons/pixel run falls like P^(-3/4) (stratified jitter; P^(-1/2)
    for independent photons; measured −0.68 to −0.70): fitted slope over P = 4, 16, 64 ≤ −0.6."""
    bump = S.GaussianBump((0.05, -0.1), 0.05, 0.2)
    r = 32
    best = np.asarray(ref.floor_caustics(bump, resolution=r, photons_per_pixel=1024, seed=99))
    ps = np.array([4, 16, 64])
    errs = []
    for p in ps:
        e = [np.sqrt(np.mean((np.asarray(ref.floor_caustics(bump, resolution=r, photons_per_pixel=int(p), seed=s)) - best) ** 2))
             for s in range(3)]
        errs.append(np.sqrt(np.mean(np.square(e))))
    slope = np.polyfit(np.log(ps), np.log(errs), 1)[0]
    assert slope < -0.6, (slope, errs)


@pytest.mark.parametrize(
    "surface",
    [S.GaussianBump((0.1, -0.05), 0.05, 0.2), S.PoolModes([0.01, 0.006], [[3, 2], [1, 5]])],
    ids=["bump", "pool_modes"],
)
def test_bicubic_interpolant_reproduces_analytic_caustics(surface):
    """128² samples through the cubic B-spline interpolant give the analytic surface's caustics
    (same photons): caustic error < 0.1 %; Catmull-Rom (C¹) is worse."""
    kw = dict(resolution=64, photons_per_pixel=16)
    exact = ref.floor_caustics(surface, **kw)
    h = surface.sample(128)
    bic = ref.floor_caustics(h, **kw)
    cr = ref.floor_caustics(h, interpolant="catmull-rom", **kw)
    e_bic, e_cr = float(ref.caustic_error(bic, exact)), float(ref.caustic_error(cr, exact))
    assert e_bic < 1e-3, e_bic  # measured ~1e-11 (bump) and ~1e-12 (pool modes); Catmull-Rom 0.04
    assert e_bic < e_cr
    assert float(ref.relative_error(bic, exact)) < 0.002


def test_interpolant_passes_through_samples_with_consistent_slopes():
    h = S.GaussianBump((0.2, 0.1), 0.05, 0.3).sample(24) + 0.01 * np.random.default_rng(0).normal(size=(24, 24))
    for kind in S.INTERPOLANTS:
        f = S.Interpolated(h, kind)
        x, z = grid.mesh(24, jnp.float64)
        height = jax.jit(lambda f, x, z: f.height(x, z))
        gradient = jax.jit(lambda f, x, z: f.gradient(x, z))
        np.testing.assert_allclose(np.asarray(height(f, x, z)), h, atol=1e-12)
        p = jnp.array([-1.3, -0.97, -0.2, 0.33, 0.99, 1.2])
        q = jnp.array([0.4, -1.1, 0.05, 0.97, -0.6, 1.05])
        gx, gz = gradient(f, p, q)
        eps = 1e-6
        np.testing.assert_allclose(gx, (height(f, p + eps, q) - height(f, p - eps, q)) / (2 * eps), atol=1e-6)
        np.testing.assert_allclose(gz, (height(f, p, q + eps) - height(f, p, q - eps)) / (2 * eps), atol=1e-6)
        # mirrored about both pool edges
        for e in (-1.0, 1.0):
            np.testing.assert_allclose(height(f, e + 0.03 + 0 * q, q), height(f, e - 0.03 + 0 * q, q), atol=1e-12)


# --------------------------------------------------------------------------------------------
# tilted light: the exact surface intersection


def test_tilted_light_uses_exact_intersection():
    """Floor points of tilted photons through a steep bump agree with a numpy bisection to 1e-10,
    and differ (by ≫ that) from entering at the y = 0 crossing."""
    c, amp, w = (0.1, 0.0), 0.15, 0.15
    bump = S.GaussianBump(c, amp, w)
    h, g = np_gauss(c, amp, w)
    rng = np.random.default_rng(1)
    x0, z0 = rng.uniform(-0.4, 0.6, 200), rng.uniform(-0.5, 0.5, 200)
    l, depth = (0.6, -1.0, -0.3), 1.3
    xf, zf, t, _ = np_trace(h, g, x0, z0, l, depth, IOR)
    jx, jz, jw = ref.trace(bump, x0, z0, depth=depth, ior=IOR, light_dir=l)
    np.testing.assert_allclose(np.asarray(jx), xf, atol=1e-10)
    np.testing.assert_allclose(np.asarray(jz), zf, atol=1e-10)
    ln = np.asarray(l) / np.linalg.norm(l)
    _, ci0, ct0 = np_refract(ln[None], np.array([[0.0, 1.0, 0.0]]), IOR)
    np.testing.assert_allclose(np.asarray(jw), t / np_fresnel(ci0, ct0, IOR), rtol=1e-10)
    # Entering at (x0, 0, z0) with the slope there would be far off.
    gx, gz = g(x0, z0)
    n = np.stack([-gx, np.ones_like(gx), -gz], -1) / np.sqrt(1 + gx**2 + gz**2)[:, None]
    tt, _, _ = np_refract(np.broadcast_to(ln, n.shape), n, IOR)
    naive = x0 + depth / -tt[:, 1] * tt[:, 0]
    assert np.abs(naive - xf).max() > 1e-2


def test_tilted_light_pattern_shifts_with_surface():
    """Shifting a bump horizontally by whole pixels shifts its tilted-light caustic by the same
    pixels (up to photon noise: caustic error 0.07 at 256 photons/pixel, against 0.73 for a
    one-pixel mismatch), and the pattern sits where the exact trace puts it."""
    l, r = (0.3, -1.0, 0.2), 32
    kw = dict(resolution=r, light_dir=l, photons_per_pixel=256)
    a = np.asarray(ref.floor_caustics(S.GaussianBump((-0.125, 0.0), 0.04, 0.15), **kw))
    b = np.asarray(ref.floor_caustics(S.GaussianBump((0.125, 0.125), 0.04, 0.15), **kw))
    # 0.25 world units = 4 pixels along x, 0.125 = 2 pixels along z
    sub_a = a[6:22, 6:22]
    assert float(ref.caustic_error(b[8:24, 10:26], sub_a)) < 0.12
    assert float(ref.caustic_error(b[8:24, 11:27], sub_a)) > 0.5
    # Brightest pixel at the floor point of the ray through the bump's top (within a pixel).
    h, g = np_gauss((-0.125, 0.0), 0.04, 0.15)
    xf, zf, _, _ = np_trace(h, g, np.array([-0.125]), np.array([0.0]), l, 1.0, IOR)
    i, j = np.unravel_index(np.argmax(a), a.shape)
    centres = np.asarray(grid.cell_centers(r))
    assert abs(centres[j] - xf[0]) < 2.5 * 2 / r and abs(centres[i] - zf[0]) < 2.5 * 2 / r


# --------------------------------------------------------------------------------------------
# chromatic


def test_chromatic_ior_channels_equal_scalar_runs():
    bump = S.GaussianBump((0.1, -0.05), 0.08, 0.2)
    iors = (1.331, 1.333, 1.338)
    kw = dict(resolution=16, photons_per_pixel=16, light_dir=(0.2, -1.0, 0.0))
    rgb = np.asarray(ref.floor_caustics(bump, ior=jnp.array(iors), **kw))
    assert rgb.shape == (16, 16, 3)
    for c, n in enumerate(iors):
        np.testing.assert_allclose(rgb[..., c], np.asarray(ref.floor_caustics(bump, ior=n, **kw)), atol=1e-12)
    assert np.abs(rgb[..., 0] - rgb[..., 2]).max() > 0  # dispersion moves photons


# --------------------------------------------------------------------------------------------
# the suite and its helpers


def test_default_suite_runs_and_folds_are_past_the_fold():
    suite = S.default_suite(32)
    assert set(suite) >= {"flat", "bump_weak", "bump_fold", "sines", "droplet"}
    x, z = grid.mesh(48, jnp.float64)
    for name, s in suite.items():
        a = ref.floor_caustics(s, resolution=16, photons_per_pixel=4)
        assert a.shape == (16, 16) and bool(jnp.all(jnp.isfinite(a))), name
        if isinstance(s, S.Surface) and name != "flat":
            det = S.jacobian_det(s, x, z)
            assert (float(det.min()) < 0) == name.endswith("_fold"), name
    d = S.droplet_ring(32)
    assert d.shape == (32, 32) and float(jnp.abs(d).max()) > 0


def test_paraxial_small_slope_formula():
    """For vertical light and a gentle bump, det J = (1 − (depth + A)·(1 − 1/ior)·A/w²)² at the top."""
    a, w = 0.002, 0.2
    det = float(S.jacobian_det(S.GaussianBump((0.0, 0.0), a, w), jnp.zeros(1), jnp.zeros(1))[0])
    approx = (1 - (1 + a) * (1 - 1 / IOR) * a / w**2) ** 2
    assert abs(det - approx) < 1e-10  # exact at the top, where the slope vanishes


def test_metrics():
    b = jnp.array([[1.0, 2.0], [0.5, 1.5]])
    assert float(ref.caustic_error(jnp.ones((2, 2)), b)) == pytest.approx(1.0)
    assert float(ref.relative_error(b, b)) == 0.0
    np.testing.assert_allclose(ref.box_downsample(b, 2), [[1.25]])
    with pytest.raises(ValueError, match="factor"):
        ref.box_downsample(jnp.ones((3, 3)), 2)


# --------------------------------------------------------------------------------------------
# bad input


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(light_dir=(0.0, 1.0, 0.0)), "light_dir"),
        (dict(light_dir=(1.0, 0.0, 0.0)), "light_dir"),
        (dict(light_dir=(0.0, -1.0)), "light_dir"),
        (dict(depth=0.0), "depth"),
        (dict(depth=-1.0), "depth"),
        (dict(ior=0.0), "ior"),
        (dict(ior=(1.33, 1.34)), "ior"),
        (dict(resolution=1), "resolution"),
        (dict(photons_per_pixel=8), "photons_per_pixel"),
        (dict(photons_per_pixel=0), "photons_per_pixel"),
        (dict(interpolant="linear"), "interpolant"),
    ],
)
def test_bad_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ref.floor_caustics(jnp.zeros((8, 8)), **kwargs)


@pytest.mark.parametrize(
    "height, match",
    [(np.zeros((8, 9)), "height must be square"), (np.zeros(8), "height must have 2 dimension"),
     (np.full((8, 8), np.nan), "height must be finite")],
)
def test_bad_heights(height, match):
    with pytest.raises(ValueError, match=match):
        ref.floor_caustics(height)


def test_surface_needs_resolution():
    with pytest.raises(ValueError, match="resolution"):
        ref.floor_caustics(S.Flat())
