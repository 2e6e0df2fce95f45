"""Ring-detection starts for drop fits: centres and fall times from the target's caustic rings.

A drop throws concentric caustic rings centred on where it fell; the outermost bright ring
(the first fold of the leading wave) travels at the scheme's group velocity, so its radius
tells the time since the drop fell. A circle Hough transform (scikit-image `hough_circle`,
`hough_circle_peaks`) on the target's bright ridges finds the rings; votes are normalised by
the part of each circle that lies inside the pool (a ring that has partly left the pool still
scores). Circles with nearly the same centre are one drop (its inner rings); the outermost
ring of each gives its age. numpy/scikit-image only: nothing here is traced or compiled.
"""

from __future__ import annotations

import numpy as np

RING_OFFSET = 0.35
"""Outermost bright ring of a bump = `RING_OFFSET · radius + v_g · age` (world units), measured
on the paper's scheme at 128² and 256² (`tests/test_inverse_drops.py` checks it); a dent's
outermost bright ring lies about one drop radius further out."""


def group_velocity(coupling, wavenumber) -> float:
    """Group velocity (cells per update) of the paper's scheme for a wave of `wavenumber`
    (radians per cell, along a grid axis): from the dispersion relation
    `sin(ω/2) = √k · sin(κ/2)`, `dω/dκ = √k cos(κ/2) / √(1 − k sin²(κ/2))`."""
    k = float(coupling)
    kappa = float(wavenumber)
    return float(np.sqrt(k) * np.cos(kappa / 2) / np.sqrt(1 - k * np.sin(kappa / 2) ** 2))


def ring_speed(coupling, n: int, radius: float) -> float:
    """Speed of a drop's leading ring in world units per update on an `(n, n)` grid: the group
    velocity at the drop's own wavenumber `κ = π / (radius in cells)`."""
    cells = radius * n / 2.0
    return group_velocity(coupling, np.pi / max(cells, 1.0)) * 2.0 / n


def ring_radius(age, coupling, n: int, radius: float) -> np.ndarray:
    """World radius of a bump's outermost bright caustic ring `age` updates after it fell."""
    return RING_OFFSET * radius + ring_speed(coupling, n, radius) * np.asarray(age, np.float64)


def ring_age(ring, coupling, n: int, radius: float) -> np.ndarray:
    """Inverse of `ring_radius`: updates since the drop fell (not clipped)."""
    return (np.asarray(ring, np.float64) - RING_OFFSET * radius) / ring_speed(coupling, n, radius)


def _visible_fraction(centers: np.ndarray, radii: np.ndarray, angles: int = 48) -> np.ndarray:
    """`(K, R, R)` fraction of each circle (radius `radii[k]`, centre on the grid `centers`,
    world units) that lies inside the pool square."""
    a = np.linspace(0.0, 2 * np.pi, angles, endpoint=False)
    ca, sa = np.cos(a), np.sin(a)
    # the fraction of a circle inside |x| < 1 is a product-free count: x and z tested together
    out = np.empty((radii.size, centers.size, centers.size))
    for k, rw in enumerate(radii):
        inx = np.abs(centers[:, None] + rw * ca[None, :]) < 1  # (R, A): x per column j
        inz = np.abs(centers[:, None] + rw * sa[None, :]) < 1  # (R, A): z per row i
        out[k] = (inz.astype(np.float64) @ inx.T.astype(np.float64)) / angles
    return out


def ridges(image, *, quantile: float = 0.9, sigma: float = 3.0) -> np.ndarray:
    """Boolean `(R, R)` mask of bright ridges: pixels whose excess over a Gaussian-blurred copy
    (`sigma` pixels) is in the top `1 − quantile` and positive (the bright caustic folds)."""
    from scipy.ndimage import gaussian_filter

    img = np.asarray(image, np.float64)
    hp = img - gaussian_filter(img, sigma, mode="nearest")
    level = np.quantile(hp, quantile)
    return (hp > max(level, 1e-3 * float(np.std(img)) + 1e-12))


def detect_rings(target, *, max_radius: float, min_radius: float = 0.06, quantile: float = 0.9,
                 resolution: int = 128, peaks: int = 40, min_visible: float = 0.25):
    """Circle Hough transform on the bright ridges of a caustic target.

    **Arguments:** `target` `(R, R)` with mean 1 (flat water = 1); `max_radius`,
    `min_radius`: world radii searched; `quantile`: see `ridges`; `resolution`: the Hough
    runs at most at this size (box-averaged); circles less than `min_visible` inside the pool
    are not considered.

    **Returns:** `(K, 4)` rows `(x, z, ring radius, score)` in world units, best first; the
    score is the lit fraction of the circle's visible part.
    """
    from skimage.transform import downscale_local_mean, hough_circle, hough_circle_peaks

    t = np.asarray(target, np.float64)
    f = max(1, t.shape[0] // resolution)
    while t.shape[0] % f:
        f -= 1
    img = downscale_local_mean(t, (f, f)) if f > 1 else t
    r = img.shape[0]
    px = 2.0 / r
    edges = ridges(img, quantile=quantile)
    lo = max(4, int(np.ceil(min_radius / px)))  # smaller "circles" are blobs, not rings
    hi = max(lo + 1, int(np.ceil(max_radius / px)))
    radii = np.arange(lo, hi + 1)
    if not edges.any():
        return np.zeros((0, 4))
    acc = hough_circle(edges, radii, normalize=True)
    centers = -1 + (np.arange(r) + 0.5) * px
    vis = _visible_fraction(centers, radii * px)
    score = np.where(vis >= min_visible, acc / np.maximum(vis, min_visible), 0.0)
    d = max(2, int(round(0.03 / px)))
    s, cx, cz, rr = hough_circle_peaks(score, radii, min_xdistance=d, min_ydistance=d,
                                       total_num_peaks=peaks)
    return np.column_stack([centers[cx], centers[cz], rr * px, s]) if len(s) else np.zeros((0, 4))


def ring_drops(target, n_drops: int, steps: int, n: int, *, coupling=0.5, radius: float = 0.08,
               separation: float = 0.12, center_limit: float = 0.9, **hough):
    """Drop candidates from the rings: `(K, 3)` rows `(x, z, fall_time)`, best first (at most
    `n_drops` when `n_drops` is given, else all distinct centres found).

    Circles whose centres lie within `separation` (world units) of a better one are that
    drop's inner rings or echoes (the best circle of a drop is its outermost, brightest ring);
    each drop's fall time is `steps − ring_age(outermost ring)`,
    clipped to `[0, steps − 1]`. `radius` is the assumed drop radius (world units).
    """
    v_max = ring_radius(steps, coupling, n, radius) + radius
    circles = detect_rings(target, max_radius=float(v_max), **hough)
    drops = []  # [x, z, ring, score]
    for x, z, ring, score in circles:
        if abs(x) > center_limit or abs(z) > center_limit:
            continue
        for d in drops:
            if np.hypot(x - d[0], z - d[1]) < separation:
                break
        else:
            drops.append([x, z, ring, score])
        if n_drops is not None and len(drops) > 4 * n_drops:
            break
    drops = drops[:n_drops] if n_drops is not None else drops
    out = np.zeros((len(drops), 3))
    for k, (x, z, ring, _) in enumerate(drops):
        age = ring_age(ring, coupling, n, radius)
        out[k] = (x, z, np.clip(steps - age, 0, max(steps - 1, 0)))
    return out
