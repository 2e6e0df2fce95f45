"""Exact grid solves by the DCT, and the max-normalised Adam of "Large Steps in Inverse Rendering".

The Laplacian here is the graph Laplacian of the `(N, N)` grid with reflecting (Neumann)
edges, `(L h)[i, j] = Σ_neighbours (h[i, j] − h[nb])` (the 4-neighbour sum, dimensionless:
no `1/dx²`). Its eigenvectors are the 2-D DCT-II basis, with eigenvalues
`μ_k + μ_l`, `μ_k = 2 − 2 cos(π k / N)`, so `(I + λL)⁻¹` and `L⁻¹` (on the zero-mean
subspace) are exact diagonal solves in the DCT basis (`jax.scipy.fft.dctn`, orthonormal).

Large Steps (Nicolet, Jacobson & Jakob 2021) optimises `u` with `h = (I + λL)⁻¹ u`: a
gradient step on `u` moves `h` by a smoothed step (the solve is symmetric, so
`∂f/∂u = (I + λL)⁻¹ ∂f/∂h`), which damps the high-frequency noise that plain descent on the
heights leaves in flat regions. Their Adam normalises by the *largest* second moment (one
scalar) instead of per entry, so the step keeps the smoothed gradient's shape.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.scipy.fft import dctn, idctn


def laplacian_eigenvalues(n: int, dtype=None) -> jnp.ndarray:
    """`(n, n)` eigenvalues `μ_k + μ_l` of the Neumann grid Laplacian `L` (dimensionless)."""
    dtype = dtype or jnp.result_type(float)
    mu = 2.0 - 2.0 * jnp.cos(jnp.pi * jnp.arange(n, dtype=dtype) / n)
    return mu[:, None] + mu[None, :]


def laplacian(h: jnp.ndarray) -> jnp.ndarray:
    """`L h` `(..., N, N)`: the 4-neighbour graph Laplacian with reflecting edges (positive
    semi-definite: `4h − Σ neighbours` in the interior)."""
    p = jnp.pad(h, [(0, 0)] * (h.ndim - 2) + [(1, 1), (1, 1)], mode="edge")
    return (4 * h - p[..., :-2, 1:-1] - p[..., 2:, 1:-1] - p[..., 1:-1, :-2]
            - p[..., 1:-1, 2:])


def smooth_solve(u: jnp.ndarray, lam) -> jnp.ndarray:
    """`h = (I + λL)⁻¹ u` for `u` `(..., N, N)`, exactly (DCT diagonal solve).

    `lam` ≥ 0 is a (traced) scalar; `lam = 0` returns `u`. Linear and symmetric in `u`.
    """
    n = u.shape[-1]
    eig = laplacian_eigenvalues(n, u.dtype)
    axes = (-2, -1)
    return idctn(dctn(u, axes=axes, norm="ortho") / (1.0 + lam * eig), axes=axes, norm="ortho")


def smooth_inverse(h: jnp.ndarray, lam) -> jnp.ndarray:
    """`u = (I + λL) h`, the inverse of `smooth_solve` (to start from given heights)."""
    return h + lam * laplacian(h)


def poisson_solve(f: jnp.ndarray, spacing) -> jnp.ndarray:
    """`φ` `(N, N)` with `∇²φ = f − mean(f)` on the grid (spacing `dx`, reflecting edges),
    `mean(φ) = 0` (the continuous Laplacian `−L/dx²`; exact DCT solve)."""
    n = f.shape[-1]
    eig = laplacian_eigenvalues(n, f.dtype)
    c = dctn(f, axes=(-2, -1), norm="ortho")
    safe = jnp.where(eig > 0, eig, 1.0)
    c = jnp.where(eig > 0, -c * spacing**2 / safe, 0.0)
    return idctn(c, axes=(-2, -1), norm="ortho")


def uniform_adam_step(u, g, m, v, t, lr, b1=0.9, b2=0.999, eps=1e-8):
    """One step of Large Steps' max-normalised Adam on `u` (any shape, step count `t` ≥ 0).

    The first moment is Adam's; the step divides it by `sqrt(max(v̂))`, one scalar over the
    whole array, so the step has the (smoothed) gradient's shape and length ≤ `lr`-ish.

    **Returns:** `(u, m, v)`.
    """
    m = b1 * m + (1 - b1) * g
    v = b2 * v + (1 - b2) * g * g
    mh = m / (1 - b1 ** (t + 1))
    vh = v / (1 - b2 ** (t + 1))
    return u - lr * mh / (jnp.sqrt(jnp.max(vh)) + eps), m, v


def adam_step(u, g, m, v, t, lr, b1=0.9, b2=0.999, eps=1e-8):
    """One step of plain (per-entry) Adam: `(u, m, v)`."""
    m = b1 * m + (1 - b1) * g
    v = b2 * v + (1 - b2) * g * g
    mh = m / (1 - b1 ** (t + 1))
    vh = v / (1 - b2 ** (t + 1))
    return u - lr * mh / (jnp.sqrt(vh) + eps), m, v
