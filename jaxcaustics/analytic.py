"""Test surfaces for the caustic tracers: analytic heights with analytic slopes, and sampled
heightfields through a smooth interpolant.

Every surface is an equinox Module (a pytree whose physical parameters are array leaves) with

- `height(x, z)` → heights, world units, vectorised over arrays of any common shape;
- `gradient(x, z)` → `(∂h/∂x, ∂h/∂z)`, same shapes;
- `bound()` → a scalar upper bound of `|h|` everywhere (used to bracket ray intersections);
- `sample(n)` → `(n, n)` heights on the cell-centre grid of DESIGN.md.

Analytic: `Flat`, `GaussianBump`, `SumOfSines` (plane waves), `PoolModes` (standing waves of the
reflecting pool). Sampled: `Interpolated(heights, interpolant)` — the C² cubic B-spline
interpolant (`"bicubic"`, default) or the C¹ Catmull-Rom interpolant (`"catmull-rom"`), both with
half-sample symmetric (mirrored) extension about the pool edge, which is what the water
simulation's clamped (reflecting) edges mean. `droplet_ring(n, ...)` runs the water simulation
from one paper-profile drop. `default_suite(n)` is the accuracy suite; `paraxial_intensity` and
`jacobian_det` evaluate the exact refraction map's Jacobian with `jax.jacfwd`.
"""

from __future__ import annotations

import abc
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import grid
from ._checks import check_choice, check_finite, check_positive, check_square_field

INTERPOLANTS = ("bicubic", "catmull-rom")


def _f(x, dtype=None):
    return jnp.asarray(x, dtype=dtype if dtype is not None else jnp.result_type(float))


class Surface(eqx.Module):
    """Base class: a water surface `y = h(x, z)` over (and beyond) the pool square."""

    @abc.abstractmethod
    def height(self, x, z):
        """Heights `h(x, z)`, world units, vectorised over arrays of a common shape."""

    @abc.abstractmethod
    def gradient(self, x, z):
        """Slopes `(∂h/∂x, ∂h/∂z)`, same shapes as `x, z`."""

    @abc.abstractmethod
    def bound(self):
        """A scalar upper bound of `|h|` everywhere (brackets ray intersections)."""

    def sample(self, n: int, dtype=None) -> jnp.ndarray:
        """`(n, n)` heights at the cell centres (row `i` along z, column `j` along x)."""
        if int(n) < 2:
            raise ValueError(f"n must be >= 2, got {n}")
        dtype = dtype or jnp.result_type(float)
        x, z = grid.mesh(int(n), dtype)
        return self.height(x, z).astype(dtype)

    @property
    def dtype(self):
        leaves = [l for l in jax.tree_util.tree_leaves(self) if hasattr(l, "dtype")]
        return jnp.result_type(*leaves) if leaves else jnp.result_type(float)


class Flat(Surface):
    """Water at rest, `h = offset` (default 0)."""

    offset: jnp.ndarray

    def __init__(self, offset=0.0):
        check_finite("offset", offset)
        self.offset = _f(offset)

    def height(self, x, z):
        return jnp.zeros_like(x) + jnp.zeros_like(z) + self.offset

    def gradient(self, x, z):
        zero = jnp.zeros_like(x) + jnp.zeros_like(z)
        return zero, zero

    def bound(self):
        return jnp.abs(self.offset)


class GaussianBump(Surface):
    """`h = amplitude · exp(−|p − center|² / (2 width²))`, `p = (x, z)`."""

    center: jnp.ndarray
    amplitude: jnp.ndarray
    width: jnp.ndarray

    def __init__(self, center=(0.0, 0.0), amplitude=0.02, width=0.2):
        if np.shape(center) != (2,):
            raise ValueError(f"center must have shape (2,) = (x, z), got {np.shape(center)}")
        check_finite("center", center)
        check_finite("amplitude", amplitude)
        check_positive("width", width)
        self.center, self.amplitude, self.width = _f(center), _f(amplitude), _f(width)

    def _g(self, x, z):
        dx, dz = x - self.center[0], z - self.center[1]
        return dx, dz, self.amplitude * jnp.exp(-(dx * dx + dz * dz) / (2 * self.width**2))

    def height(self, x, z):
        return self._g(x, z)[2]

    def gradient(self, x, z):
        dx, dz, g = self._g(x, z)
        s = -g / self.width**2
        return s * dx, s * dz

    def bound(self):
        return jnp.abs(self.amplitude)


class SumOfSines(Surface):
    """Plane waves `h = Σ_k a_k · sin(kx_k·x + kz_k·z + φ_k)`.

    - `amplitudes`: `(K,)`, world units; `wavevectors`: `(K, 2)` rad per world unit;
      `phases`: `(K,)` rad (default 0).
    """

    amplitudes: jnp.ndarray
    wavevectors: jnp.ndarray
    phases: jnp.ndarray

    def __init__(self, amplitudes, wavevectors, phases=None):
        a = np.atleast_1d(np.asarray(amplitudes, float))
        k = np.atleast_2d(np.asarray(wavevectors, float))
        if a.ndim != 1 or k.shape != (a.shape[0], 2):
            raise ValueError(
                f"wavevectors must have shape (K, 2) for K={a.shape[0]} amplitudes, got {k.shape}"
            )
        p = np.zeros_like(a) if phases is None else np.broadcast_to(np.asarray(phases, float), a.shape)
        for name, v in (("amplitudes", a), ("wavevectors", k), ("phases", p)):
            check_finite(name, v)
        self.amplitudes, self.wavevectors, self.phases = _f(a), _f(k), _f(p)

    def _arg(self, x, z):
        x, z = jnp.asarray(x)[..., None], jnp.asarray(z)[..., None]
        return self.wavevectors[:, 0] * x + self.wavevectors[:, 1] * z + self.phases

    def height(self, x, z):
        return jnp.sum(self.amplitudes * jnp.sin(self._arg(x, z)), axis=-1)

    def gradient(self, x, z):
        c = self.amplitudes * jnp.cos(self._arg(x, z))
        return jnp.sum(c * self.wavevectors[:, 0], -1), jnp.sum(c * self.wavevectors[:, 1], -1)

    def bound(self):
        return jnp.sum(jnp.abs(self.amplitudes))


class PoolModes(Surface):
    """Standing waves of the reflecting pool: `h = Σ_k a_k cos(m_k π (x+1)/2) cos(n_k π (z+1)/2)`.

    Zero normal slope on the pool edges, so a sampled copy through the mirrored interpolant is the
    same surface right up to the edge. `modes` is `(K, 2)` integers `(m, n)`.
    """

    amplitudes: jnp.ndarray
    modes: jnp.ndarray

    def __init__(self, amplitudes, modes):
        a = np.atleast_1d(np.asarray(amplitudes, float))
        m = np.atleast_2d(np.asarray(modes, float))
        if m.shape != (a.shape[0], 2):
            raise ValueError(f"modes must have shape (K, 2) for K={a.shape[0]} amplitudes, got {m.shape}")
        check_finite("amplitudes", a)
        check_finite("modes", m)
        self.amplitudes, self.modes = _f(a), _f(m)

    def _parts(self, x, z):
        kx, kz = self.modes[:, 0] * jnp.pi / 2, self.modes[:, 1] * jnp.pi / 2
        ux, uz = kx * (jnp.asarray(x)[..., None] + 1), kz * (jnp.asarray(z)[..., None] + 1)
        return kx, kz, ux, uz

    def height(self, x, z):
        _, _, ux, uz = self._parts(x, z)
        return jnp.sum(self.amplitudes * jnp.cos(ux) * jnp.cos(uz), -1)

    def gradient(self, x, z):
        kx, kz, ux, uz = self._parts(x, z)
        gx = jnp.sum(-self.amplitudes * kx * jnp.sin(ux) * jnp.cos(uz), -1)
        gz = jnp.sum(-self.amplitudes * kz * jnp.cos(ux) * jnp.sin(uz), -1)
        return gx, gz

    def bound(self):
        return jnp.sum(jnp.abs(self.amplitudes))


# --------------------------------------------------------------------------------------------
# Sampled heightfields


def _bspline_prefilter_matrix(n: int) -> np.ndarray:
    """Collocation matrix `A` (n×n): samples = A @ coefficients for the cubic B-spline with
    half-sample symmetric coefficients (`c[-1] = c[0]`, `c[n] = c[n-1]`)."""
    a = np.zeros((n, n))
    idx = np.arange(n)
    a[idx, idx] = 4.0 / 6.0
    a[idx[1:], idx[:-1]] = 1.0 / 6.0
    a[idx[:-1], idx[1:]] = 1.0 / 6.0
    a[0, 0] += 1.0 / 6.0
    a[-1, -1] += 1.0 / 6.0
    return a


def _weights(kind: str, t):
    """Cubic weights and their derivatives for taps `i0−1 … i0+2`, `t ∈ [0, 1)`; `(4, …)` each."""
    t2, t3 = t * t, t * t * t
    if kind == "bicubic":  # uniform cubic B-spline
        s = 1 - t
        w = jnp.stack([s**3 / 6, (3 * t3 - 6 * t2 + 4) / 6, (-3 * t3 + 3 * t2 + 3 * t + 1) / 6, t3 / 6])
        d = jnp.stack([-(s**2) / 2, 1.5 * t2 - 2 * t, (-3 * t2 + 2 * t + 1) / 2, t2 / 2])
    else:  # Catmull-Rom
        w = jnp.stack([(-t3 + 2 * t2 - t) / 2, (3 * t3 - 5 * t2 + 2) / 2, (-3 * t3 + 4 * t2 + t) / 2, (t3 - t2) / 2])
        d = jnp.stack([(-3 * t2 + 4 * t - 1) / 2, (9 * t2 - 10 * t) / 2, (-9 * t2 + 8 * t + 1) / 2, (3 * t2 - 2 * t) / 2])
    return w, d


class Interpolated(Surface):
    """A sampled `(N, N)` heightfield (cell-centre grid) through a smooth cubic interpolant.

    - `interpolant="bicubic"` (default): **cubic B-spline interpolation** — passes through the
      samples, C² (continuous curvature, hence a continuous caustic intensity away from folds),
      fourth-order accurate in height for smooth fields. The coefficients solve the tridiagonal
      prefilter `(c[k−1] + 4c[k] + c[k+1])/6 = h[k]` in both directions.
    - `interpolant="catmull-rom"`: the C¹ Catmull-Rom cubic (curvature jumps at cell edges).

    Both extend the field beyond the pool by mirroring about the pool edge (half-sample
    symmetric: `h[−1−k] = h[k]`), so the normal slope is zero on the edge, as the water
    simulation's clamped edges imply; the extension is periodic with period 4 world units.
    """

    coefficients: jnp.ndarray  # (N + 4, N + 4), symmetric-padded by 2
    kind: str = eqx.field(static=True)

    def __init__(self, heights, interpolant: str = "bicubic"):
        check_choice("interpolant", interpolant, INTERPOLANTS)
        check_square_field("height", heights)
        h = jnp.asarray(heights)
        if not jnp.issubdtype(h.dtype, jnp.floating):
            h = h.astype(jnp.result_type(float))
        n = h.shape[0]
        if interpolant == "bicubic":
            a = jnp.asarray(_bspline_prefilter_matrix(n), h.dtype)
            c = jnp.linalg.solve(a, h)  # along z (rows)
            c = jnp.linalg.solve(a, c.T).T  # along x (columns)
        else:
            c = h
        self.coefficients = jnp.pad(c, 2, mode="symmetric")
        self.kind = interpolant

    @property
    def n(self) -> int:
        return self.coefficients.shape[0] - 4

    def _eval(self, x, z, grad: bool):
        n = self.n
        dx = grid.spacing(n)
        x, z = jnp.broadcast_arrays(jnp.asarray(x, self.coefficients.dtype), jnp.asarray(z, self.coefficients.dtype))

        def fold(p):
            u = (p + 1.0) / dx  # in [0, n] inside the pool; sample k at u = k + 1/2
            v = jnp.mod(u, 2 * n)
            mirrored = v > n
            v = jnp.where(mirrored, 2 * n - v, v)
            u = v - 0.5
            i0 = jnp.clip(jnp.floor(u), -1, n - 1)
            return i0.astype(jnp.int32), u - i0, jnp.where(mirrored, -1.0, 1.0).astype(u.dtype)

        ix, tx, sx = fold(x)
        iz, tz, sz = fold(z)
        wx, dwx = _weights(self.kind, tx)
        wz, dwz = _weights(self.kind, tz)
        taps = jnp.arange(4)
        rows = (iz[..., None] + 1 + taps)[..., :, None]  # padded index of tap i0-1 is i0+1
        cols = (ix[..., None] + 1 + taps)[..., None, :]
        c = self.coefficients[rows, cols]  # (..., 4, 4)
        wx, dwx, wz, dwz = (jnp.moveaxis(w, 0, -1) for w in (wx, dwx, wz, dwz))
        cx = jnp.einsum("...ab,...b->...a", c, wx)
        h = jnp.einsum("...a,...a->...", cx, wz)
        if not grad:
            return h
        gz = jnp.einsum("...a,...a->...", cx, dwz) * (sz / dx)
        gx = jnp.einsum("...ab,...a,...b->...", c, wz, dwx) * (sx / dx)
        return h, gx, gz

    def height(self, x, z):
        return self._eval(x, z, False)

    def gradient(self, x, z):
        return self._eval(x, z, True)[1:]

    def height_and_gradient(self, x, z):
        return self._eval(x, z, True)

    def bound(self):
        m = jnp.max(jnp.abs(self.coefficients))
        # B-spline: convex hull of the coefficients; Catmull-Rom: Σ|w| ≤ 1.25 per direction.
        return m if self.kind == "bicubic" else 1.5625 * m


def height_and_gradient(surface: Surface, x, z):
    """`(h, ∂h/∂x, ∂h/∂z)` of any surface (sharing work where the surface can)."""
    if hasattr(surface, "height_and_gradient"):
        return surface.height_and_gradient(x, z)
    gx, gz = surface.gradient(x, z)
    return surface.height(x, z), gx, gz


# --------------------------------------------------------------------------------------------
# Water-simulation surfaces


def droplet_ring(
    n: int,
    *,
    steps: int | None = None,
    travel: float = 0.4,
    strength: float = 0.02,
    radius: float = 0.15,
    center=(0.0, 0.0),
    dtype=None,
) -> jnp.ndarray:
    """Heights `(n, n)` of the ring a paper-profile droplet spreads into.

    One drop `strength/2·(1 − cos(π·max(0, 1 − d/radius)))` at `center` on water at rest, then
    `steps` updates of the paper's scheme (`k = 0.5`, i.e. Courant number 1/√2, and
    attenuation `0.995^(128/n)`, i.e. 0.995 per step at n = 128 and the same damping per unit
    time at any `n`). Default `steps = round(travel · n / √2)`: the wavefront travels `travel`
    world units whatever `n` (36 steps at n = 128). Only available as samples: trace it through
    `Interpolated`.
    """
    from .water import Drops, WaterParams, rest_state, simulate

    n = int(n)
    if steps is None:
        steps = int(round(travel * n / math.sqrt(2.0)))
    dtype = dtype or jnp.result_type(float)
    params = WaterParams(0.5, 0.995 ** (128.0 / n))
    state = rest_state(n, dtype)
    drops = Drops(jnp.asarray([center], dtype), radius, strength)
    return simulate(state, params, steps, drops=drops).height


# --------------------------------------------------------------------------------------------
# The exact refraction map's Jacobian


@jax.jit
def _map_jacobian_jit(surface, x, z, depth, ior, light_dir):
    from .reference import floor_point

    def fp(p):
        xf, zf, _ = floor_point(surface, p[0], p[1], depth=depth, ior=ior, light_dir=light_dir)
        return jnp.stack([xf, zf])

    return jax.vmap(jax.jacfwd(fp))(jnp.stack([x.ravel(), z.ravel()], -1))


def _map_jacobian(surface, x, z, depth, ior, light_dir):
    dtype = surface.dtype
    x, z = jnp.broadcast_arrays(jnp.asarray(x, dtype), jnp.asarray(z, dtype))
    jac = _map_jacobian_jit(surface, x, z, jnp.asarray(depth, dtype), jnp.asarray(ior, dtype),
                            jnp.asarray(light_dir, dtype))
    return jac, x.shape


def jacobian_det(surface, x, z, depth=1.0, ior=1.333, light_dir=(0.0, -1.0, 0.0)):
    """`det ∂(x_floor, z_floor)/∂(x0, z0)` of the exact refraction map, where `(x0, z0)` is where
    the sun ray's line crosses `y = 0` (the photon parameter). Negative past a caustic fold."""
    jac, shape = _map_jacobian(surface, x, z, depth, ior, light_dir)
    return jnp.linalg.det(jac).reshape(shape)


def paraxial_intensity(surface, x, z, depth=1.0, ior=1.333, light_dir=(0.0, -1.0, 0.0), *, fresnel=False):
    """Floor intensity (relative to flat water) carried by the ray entering at `(x, z)`:
    `1/|det J|` of the exact refraction map (times `T/T_flat` with `fresnel`).

    This is the intensity at the ray's floor point `floor_point(surface, x, z)`, exact where
    only one ray reaches that floor point (no folds).
    """
    from .optics import flat_transmittance
    from .reference import floor_point

    inten = 1.0 / jnp.abs(jacobian_det(surface, x, z, depth, ior, light_dir))
    if fresnel:
        _, _, t = floor_point(surface, x, z, depth=depth, ior=ior, light_dir=light_dir)
        inten = inten * t / flat_transmittance(jnp.asarray(light_dir, inten.dtype), ior)
    return inten


# --------------------------------------------------------------------------------------------
# The accuracy suite

SUITE_CONTRASTS = {
    # name: (max floor intensity, min det J of the refraction map, max slope); depth 1,
    # ior 1.333, vertical sun, Fresnel on, 256² map at 64 photons/pixel (n = 256 samples for
    # the droplets; at n = 128 the droplet maxima are 2.3 and 11.7).
    "flat": (1.0, 1.0, 0.0),
    "bump_weak": (1.41, 0.76, 0.06),
    "bump": (2.27, 0.45, 0.15),
    "bump_fold": (180.0, -0.07, 0.61),  # past the fold: a caustic ring and a focus at the centre
    "sines": (1.45, 0.74, 0.08),
    "sines_fold": (34.0, -0.08, 0.54),  # past the fold; a little light leaves the square (0.992)
    "droplet": (1.75, 0.35, 0.08),
    "droplet_fold": (11.0, -0.45, 0.20),  # past the fold
}
"""Contrast of each `default_suite` entry (measured with `reference.floor_caustics`)."""


_POOL_MODES = [[6, 1], [2, 5], [4, 4]]


def default_suite(n: int = 256, dtype=None) -> dict:
    """The accuracy suite, name → `Surface` (analytic) or `(n, n)` heights (sampled only).

    Contrasts run from 1.4× (`bump_weak`) to well past the first caustic fold (`*_fold`: the
    refraction map's Jacobian determinant changes sign), at depth 1, ior 1.333, vertical sun;
    the measured maximum intensities and minimum Jacobians are in `SUITE_CONTRASTS`. The
    analytic entries do not depend on `n`; the droplets are simulated at `n` (same physical
    wavefront travel, 0.4 world units, at every `n`).
    """
    n = int(n)
    return {
        "flat": Flat(),
        "bump_weak": GaussianBump((0.1, -0.05), 0.02, 0.2),
        "bump": GaussianBump((0.1, -0.05), 0.05, 0.2),
        "bump_fold": GaussianBump((0.1, -0.05), 0.2, 0.2),
        # Standing waves of the pool: zero slope at its walls, like every reflecting state.
        "sines": PoolModes([0.006, 0.0045, 0.003], _POOL_MODES),
        "sines_fold": PoolModes([0.04, 0.03, 0.02], _POOL_MODES),
        "droplet": droplet_ring(n, strength=0.03, dtype=dtype),
        "droplet_fold": droplet_ring(n, strength=0.08, dtype=dtype),
    }
