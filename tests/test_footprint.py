"""The fast box splat (`jaxcaustics.footprint.box_splat`, custom JVP) against a plain
implementation: same map, same derivatives (forward and reverse), at the floor's edges, for
degenerate and clipped widths, and its own rule under `check_grads`."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from jaxcaustics.footprint import MIN_WIDTH, box_splat, box_weights, deposit
from helpers import jittered_lattice


def reference_box(px, pz, flux, r, taps):
    """Each cell's rectangle (centroid, mean extents clipped to [MIN_WIDTH, taps − 1]),
    integrated exactly against every pixel of the (R, R) floor, written the obvious way."""
    x00, x01, x10, x11 = px[:-1, :-1], px[:-1, 1:], px[1:, :-1], px[1:, 1:]
    z00, z01, z10, z11 = pz[:-1, :-1], pz[:-1, 1:], pz[1:, :-1], pz[1:, 1:]
    cx, cz = (x00 + x01 + x10 + x11) / 4, (z00 + z01 + z10 + z11) / 4
    wx = jnp.clip(jnp.abs((x01 - x00 + x11 - x10) / 2), MIN_WIDTH, taps - 1.0)
    wz = jnp.clip(jnp.abs((z10 - z00 + z11 - z01) / 2), MIN_WIDTH, taps - 1.0)
    edges = jnp.arange(r, dtype=px.dtype) - 0.5  # pixel k covers [edges[k], edges[k] + 1]

    def overlap(c, w):  # (M, M, R): fraction of [c ± w/2] in each pixel
        lo, hi = (c - w / 2)[..., None], (c + w / 2)[..., None]
        return jnp.maximum(jnp.minimum(hi, edges + 1) - jnp.maximum(lo, edges), 0.0) / w[..., None]

    return jnp.einsum("ab,abi,abj->ij", flux, overlap(cz, wz), overlap(cx, wx))


def random_footprints(m, r, seed, spread=0.3, margin=0.0, scale=1.0):
    """Corners of a jittered (folded where `spread` is large) lattice over the floor, partly off
    it when `margin` > 0, its cells scaled about their centres by `scale`; random fluxes."""
    px, pz = jittered_lattice(m, r, seed, spread, margin)
    mid = (r - 1) / 2
    px, pz = mid + scale * (px - mid), mid + scale * (pz - mid)
    flux = np.random.default_rng(seed + 1).uniform(0.5, 1.5, size=(m, m))
    return tuple(jnp.asarray(a) for a in (px, pz, flux))


def taps_for(m, r):
    return -(-r // m) + 2


CASES = [  # (m, r, spread, margin, scale)
    (8, 8, 0.2, 0.0, 1.0),
    (8, 16, 0.3, 0.0, 1.0),
    (6, 16, 0.3, 2.0, 1.0),  # rectangles past the floor's edge
    (12, 8, 0.6, 0.0, 1.0),  # folded
    (8, 16, 0.1, 1.0, 3.0),  # wide footprints: widths clipped to taps − 1
    (8, 16, 0.1, 0.0, 0.02),  # nearly degenerate footprints
]


@pytest.mark.parametrize("m,r,spread,margin,scale", CASES + [
    (3, 4, 0.2, 1.5, 1.0),  # taps = R: every window clamped to start at pixel 0
    (2, 3, 0.2, 1.5, 1.0),  # taps > R: the padded map (windows cannot be clamped onto it)
])
def test_matches_reference(m, r, spread, margin, scale):
    px, pz, flux = random_footprints(m, r, seed=m * r, spread=spread, margin=margin, scale=scale)
    taps = taps_for(m, r)
    fast = jax.jit(box_splat, static_argnums=(3, 4))(px, pz, flux, r, taps)
    ref = reference_box(px, pz, flux, r, taps)
    np.testing.assert_allclose(np.asarray(fast), np.asarray(ref), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(deposit(*box_weights(px, pz, taps, r), flux, r)), np.asarray(ref), atol=1e-12)


# Module-level programs (compiled once per shape, shared by the cases of that shape).
@functools.partial(jax.jit, static_argnums=(2, 3))
def _splat_jvp(primals, tangents, r, taps):
    return jax.jvp(lambda *a: box_splat(*a, r, taps), primals, tangents)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _splat_vjp(primals, cotangent, r, taps):
    return jax.vjp(lambda *a: box_splat(*a, r, taps), *primals)[1](cotangent)


@functools.lru_cache(maxsize=None)
def _splat_fn(r, taps):
    return functools.partial(_splat_static, r=r, taps=taps)


def _splat_static(px, pz, flux, r, taps):
    return box_splat(px, pz, flux, r, taps)


@pytest.mark.parametrize("m,r,spread,margin,scale", CASES)
def test_derivatives_match_reference(m, r, spread, margin, scale):
    px, pz, flux = random_footprints(m, r, seed=m + r, spread=spread, margin=margin, scale=scale)
    taps = taps_for(m, r)
    ref = lambda *a: reference_box(*a, r, taps)  # noqa: E731
    rng = np.random.default_rng(1)
    tangents = tuple(jnp.asarray(rng.normal(size=a.shape)) for a in (px, pz, flux))
    _, jf = _splat_jvp((px, pz, flux), tangents, r, taps)
    _, jr = jax.jvp(ref, (px, pz, flux), tangents)
    np.testing.assert_allclose(np.asarray(jf), np.asarray(jr), rtol=1e-10, atol=1e-10)
    ct = jnp.asarray(rng.normal(size=(r, r)))
    vf = _splat_vjp((px, pz, flux), ct, r, taps)
    vr = jax.vjp(ref, px, pz, flux)[1](ct)
    for a, b in zip(vf, vr):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("m,r,spread,margin,scale", [CASES[1], CASES[2], CASES[4]])
def test_check_grads(m, r, spread, margin, scale):
    px, pz, flux = random_footprints(m, r, seed=3, spread=spread, margin=margin, scale=scale)
    f = jax.jit(_splat_fn(r, taps_for(m, r)))  # the same program for cases of one shape
    check_grads(f, (px, pz, flux), order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-6, rtol=1e-6)


def test_flat_lattice_is_exactly_one_and_conserves_flux():
    for m, r in [(8, 8), (8, 20), (12, 8), (7, 30)]:
        c = jnp.linspace(-0.5, r - 0.5, m + 1)
        pz, px = jnp.meshgrid(c, c, indexing="ij")
        cell = (r / m) ** 2
        image = box_splat(px, pz, jnp.full((m, m), cell), r, taps_for(m, r))
        np.testing.assert_allclose(np.asarray(image), 1.0, rtol=0, atol=1e-12)


def test_rectangle_inside_keeps_its_flux_and_outside_part_is_lost():
    px, pz, flux = random_footprints(6, 16, seed=5, spread=0.2, scale=0.8)
    image = box_splat(px, pz, flux, 16, taps_for(6, 16))
    np.testing.assert_allclose(float(jnp.sum(image)), float(jnp.sum(flux)), rtol=1e-12)
    # A single cell straddling the left edge, half of it off the floor.
    px = jnp.array([[-1.5, 0.5], [-1.5, 0.5]])
    pz = jnp.array([[3.0, 3.0], [5.0, 5.0]])
    image = box_splat(px, pz, jnp.ones((1, 1)), 8, 4)
    np.testing.assert_allclose(float(jnp.sum(image)), 0.5, rtol=1e-12)


def test_degenerate_footprints_are_finite():
    m, r = 4, 8
    px = jnp.full((m + 1, m + 1), 3.3)
    pz = jnp.full((m + 1, m + 1), 4.7)
    flux = jnp.ones((m, m))
    f = lambda px, pz, flux: jnp.sum(box_splat(px, pz, flux, r, taps_for(m, r)) ** 2)  # noqa: E731
    image = box_splat(px, pz, flux, r, taps_for(m, r))
    assert np.isfinite(np.asarray(image)).all()
    np.testing.assert_allclose(float(jnp.sum(image)), m * m, rtol=1e-9)  # (b − a) / 1e-4 rounds
    grads = jax.grad(f, argnums=(0, 1, 2))(px, pz, flux)
    assert all(np.isfinite(np.asarray(g)).all() for g in grads)


def test_vmap_matches_loop():
    r, m = 16, 8
    batch = [random_footprints(m, r, seed=s) for s in range(3)]
    px, pz, flux = (jnp.stack(a) for a in zip(*batch))
    f = lambda px, pz, flux: box_splat(px, pz, flux, r, taps_for(m, r), valid=True)  # noqa: E731
    out = jax.vmap(f)(px, pz, flux)
    for k, args in enumerate(batch):
        np.testing.assert_allclose(np.asarray(out[k]), np.asarray(reference_box(*args, r, taps_for(m, r))), atol=1e-12)
    g = jax.vmap(jax.grad(lambda *a: jnp.sum(f(*a) ** 2), argnums=(0, 1, 2)))(px, pz, flux)
    for k, args in enumerate(batch):
        gr = jax.grad(lambda *a: jnp.sum(reference_box(*a, r, taps_for(m, r)) ** 2), argnums=(0, 1, 2))(*args)
        for a, b in zip(g, gr):
            np.testing.assert_allclose(np.asarray(a[k]), np.asarray(b), rtol=1e-10, atol=1e-10)


def test_reverse_mode_of_vmap_with_shared_corners():
    """Unbatched corners, batched fluxes: the corners' cotangent sums the batch (the hand-written
    transpose mapped by `_kernels.linear_call`'s batching rule), as the reference's does."""
    r, m = 16, 8
    px, pz, _ = random_footprints(m, r, seed=4)
    flux = jnp.stack([random_footprints(m, r, seed=s)[2] for s in range(3)])
    taps = taps_for(m, r)
    loss = lambda splat: lambda px, pz, flux: jnp.sum(  # noqa: E731
        jnp.sin(jax.vmap(lambda f: splat(px, pz, f, r, taps), out_axes=-1)(flux)))
    g = jax.grad(loss(box_splat), argnums=(0, 1, 2))(px, pz, flux)
    gr = jax.grad(loss(reference_box), argnums=(0, 1, 2))(px, pz, flux)
    for a, b in zip(g, gr):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-10)


def test_float32_matches_reference():
    px, pz, flux = (a.astype(jnp.float32) for a in random_footprints(16, 32, seed=1, margin=2.0))
    fast = box_splat(px, pz, flux, 32, taps_for(16, 32))
    assert fast.dtype == jnp.float32
    ref = reference_box(*(a.astype(jnp.float64) for a in (px, pz, flux)), 32, taps_for(16, 32))
    np.testing.assert_allclose(np.asarray(fast), np.asarray(ref), rtol=1e-4, atol=1e-4)
