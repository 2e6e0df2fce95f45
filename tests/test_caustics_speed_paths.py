"""The fast splat kernel (`jaxcaustics._splat.splat_cells`) against a plain implementation:
same map, same derivatives (forward and reverse), under vmap, at the map's edges."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcaustics._splat import splat_cells
from helpers import check_grads64, jittered_lattice


def reference_splat(px, pz, wc, cw, samples, r):
    """Tent splat of every cell's samples² bilinear points, written the obvious way."""
    u = (jnp.arange(samples, dtype=px.dtype) + 0.5) / samples

    def sub(c):
        uz, ux = u[:, None, None, None], u[None, :, None, None]
        top = c[:-1, :-1] + (c[:-1, 1:] - c[:-1, :-1]) * ux
        bottom = c[1:, :-1] + (c[1:, 1:] - c[1:, :-1]) * ux
        return top + (bottom - top) * uz

    x, z, w = sub(px).ravel(), sub(pz).ravel(), (cw * sub(wc)).ravel()
    inside = (x >= -0.5) & (x <= r - 0.5) & (z >= -0.5) & (z <= r - 0.5)
    w = jnp.where(inside, w, 0.0)
    x, z = jnp.clip(x, 0, r - 1), jnp.clip(z, 0, r - 1)
    j0, i0 = jnp.minimum(jnp.floor(x), r - 2), jnp.minimum(jnp.floor(z), r - 2)
    fx, fz = x - j0, z - i0
    i0, j0 = i0.astype(int), j0.astype(int)
    image = jnp.zeros((r, r), w.dtype)
    image = image.at[i0, j0].add(w * (1 - fz) * (1 - fx))
    image = image.at[i0, j0 + 1].add(w * (1 - fz) * fx)
    image = image.at[i0 + 1, j0].add(w * fz * (1 - fx))
    return image.at[i0 + 1, j0 + 1].add(w * fz * fx)


def random_cells(n, r, seed, spread=0.3, margin=0.0):
    """Corner positions of a jittered, folded lattice over the map (some points off the map
    when `margin` > 0), random positive corner and cell weights."""
    px, pz = jittered_lattice(n, r, seed, spread, margin)
    rng = np.random.default_rng(seed + 1)
    wc = rng.uniform(0.2, 1.0, size=px.shape)
    cw = rng.uniform(0.5, 1.5, size=(n, n))
    return tuple(jnp.asarray(a) for a in (px, pz, wc, cw))


@pytest.mark.parametrize("n,r,samples", [(8, 8, 1), (8, 16, 2), (6, 16, 3), (12, 8, 2)])
@pytest.mark.parametrize("margin", [0.0, 3.0])
def test_matches_reference(n, r, samples, margin):
    args = random_cells(n, r, seed=n * r + samples, margin=margin)
    fast = jax.jit(splat_cells, static_argnums=(4, 5))(*args, samples, r)
    ref = reference_splat(*args, samples, r)
    np.testing.assert_allclose(np.asarray(fast), np.asarray(ref), rtol=1e-12, atol=1e-12)
    if margin == 0:  # everything lands: flux is conserved
        np.testing.assert_allclose(float(jnp.sum(fast)), float(jnp.sum(ref)), rtol=1e-12)


def test_float32_matches_reference():
    args = tuple(a.astype(jnp.float32) for a in random_cells(16, 32, seed=1, margin=2.0))
    fast = splat_cells(*args, 2, 32)
    ref = reference_splat(*args, 2, 32)
    assert fast.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(fast), np.asarray(ref), rtol=1e-5, atol=1e-5)


def test_flat_lattice_is_uniform():
    """Points on the pixel-centre lattice (N·S = R) give exactly the cell weights."""
    n, s = 8, 2
    r = n * s
    c = jnp.linspace(-0.5, r - 0.5, n + 1)
    pz, px = jnp.meshgrid(c, c, indexing="ij")
    image = splat_cells(px, pz, jnp.ones_like(px), jnp.ones((n, n)), s, r)
    np.testing.assert_array_equal(np.asarray(image), 1.0)


@pytest.mark.parametrize("samples", [1, 2])
def test_derivatives_match_reference(samples):
    n, r = 6, 12
    args = random_cells(n, r, seed=7, margin=1.0)
    fast = lambda *a: splat_cells(*a, samples, r)  # noqa: E731
    ref = lambda *a: reference_splat(*a, samples, r)  # noqa: E731
    cot = jnp.asarray(np.random.default_rng(0).normal(size=(r, r)))
    tangents = tuple(jnp.asarray(np.random.default_rng(k).normal(size=a.shape)) for k, a in enumerate(args))
    _, jf = jax.jvp(fast, args, tangents)
    _, jr = jax.jvp(ref, args, tangents)
    np.testing.assert_allclose(np.asarray(jf), np.asarray(jr), rtol=1e-10, atol=1e-10)
    gf = jax.vjp(fast, *args)[1](cot)
    gr = jax.vjp(ref, *args)[1](cot)
    for a, b in zip(gf, gr):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-10, atol=1e-10)


def test_check_grads():
    n, r = 5, 10
    args = random_cells(n, r, seed=3, margin=1.0)
    f = jax.jit(lambda *a: splat_cells(*a, 2, r))
    check_grads64(f, args, modes=("fwd", "rev"))


def test_vmap_matches_loop():
    n, r = 6, 12
    batch = [random_cells(n, r, seed=k, margin=1.0) for k in range(3)]
    stacked = tuple(jnp.stack(a) for a in zip(*batch))
    out = jax.vmap(lambda *a: splat_cells(*a, 2, r))(*stacked)
    for k, args in enumerate(batch):
        np.testing.assert_allclose(np.asarray(out[k]), np.asarray(reference_splat(*args, 2, r)), rtol=1e-12, atol=1e-12)
    g = jax.vmap(jax.grad(lambda *a: jnp.sum(splat_cells(*a, 2, r) ** 2)))(*stacked)
    g0 = jax.grad(lambda *a: jnp.sum(reference_splat(*a, 2, r) ** 2))(*batch[0])
    np.testing.assert_allclose(np.asarray(g[0]), np.asarray(g0), rtol=1e-10, atol=1e-10)
