"""A summary picture without matplotlib: fitted caustic | target | convergence plot.

Drawn with numpy and `skimage.draw`; returned as an `(H, W, 3)` float image in `[0, 1]`.
"""

from __future__ import annotations

import numpy as np


def _grey(image: np.ndarray, vmax: float) -> np.ndarray:
    g = np.clip(np.asarray(image, np.float64) / vmax, 0, 1)
    return np.repeat(g[..., None], 3, axis=2)


def convergence_plot(history, size: int, stage_ends=()) -> np.ndarray:
    """`(size, size, 3)` plot of `log10(history)` against the iteration, stage ends marked."""
    from skimage.draw import line

    img = np.ones((size, size, 3))
    h = np.asarray(history, np.float64)
    h = h[np.isfinite(h)]
    pad = max(4, size // 16)
    x0, x1, y0, y1 = pad, size - pad - 1, pad, size - pad - 1
    for r0, c0, r1, c1 in ((y1, x0, y1, x1), (y0, x0, y1, x0)):  # axes
        rr, cc = line(r0, c0, r1, c1)
        img[rr, cc] = 0.0
    if h.size < 2:
        return img
    v = np.log10(np.maximum(h, 1e-30))
    lo, hi = v.min(), v.max()
    span = hi - lo if hi > lo else 1.0
    xs = x0 + np.round(np.arange(h.size) / (h.size - 1) * (x1 - x0)).astype(int)
    ys = y1 - np.round((v - lo) / span * (y1 - y0)).astype(int)
    for e in stage_ends[:-1]:
        if 0 <= e < h.size:
            rr, cc = line(y0, xs[e], y1, xs[e])
            img[rr, cc] = (0.7, 0.7, 0.7)
    for k in range(h.size - 1):
        rr, cc = line(ys[k], xs[k], ys[k + 1], xs[k + 1])
        img[rr, cc] = (0.8, 0.1, 0.1)
    # decade ticks on the y axis
    for d in range(int(np.ceil(lo)), int(np.floor(hi)) + 1):
        y = int(y1 - round((d - lo) / span * (y1 - y0)))
        rr, cc = line(y, x0 - 3, y, x0)
        img[rr, cc] = 0.0
    return img


def summary_image(image, target, history, stage_ends=(), *, scale: int = 2) -> np.ndarray:
    """`(S, 3S, 3)`: fitted caustic | target (both on `[0, max(target)]`) | convergence."""
    image, target = np.asarray(image), np.asarray(target)
    vmax = max(float(target.max()), 1e-6)
    a = np.kron(_grey(image, vmax), np.ones((scale, scale, 1)))
    b = np.kron(_grey(target, vmax), np.ones((scale, scale, 1)))
    c = convergence_plot(history, a.shape[0], stage_ends)
    sep = np.ones((a.shape[0], 2, 3))
    return np.concatenate([a, sep, b, sep, c], axis=1)
