"""Target images: read, convert to luminance, resample to the map resolution, normalise.

Targets are `(R, R)` float arrays over the pool square (row `i` along z, as the floor caustics),
normalised to mean 1 like `floor_caustics` (flat water lights the floor with 1.0).
"""

from __future__ import annotations

import os

import numpy as np

import jaxcaustics as jc
from jaxcaustics._checks import check_grid_size, check_int, check_scalar
from jaxcaustics.water import _check_params

from .config import Optics

REC709 = np.array([0.2126, 0.7152, 0.0722])
"""Rec. 709 luminance weights of linear `(r, g, b)`."""


def check_image(name: str, image) -> np.ndarray:
    """Validate a target array before any work: `(H, H)` or `(H, H, C)`, finite, ≥ 0, mean > 0.

    **Returns:** the luminance `(H, H)` as float64 (Rec. 709 for RGB/RGBA, alpha dropped).
    """
    a = np.asarray(image)
    if a.dtype == object or not (np.issubdtype(a.dtype, np.number) or a.dtype == bool):
        raise TypeError(f"{name} must be a numeric array, got dtype {a.dtype}")
    a = a.astype(np.float64)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 3:
        if a.shape[2] not in (3, 4):
            raise ValueError(f"{name} must have 1, 3 or 4 channels, got shape {a.shape}")
        a = a[..., :3] @ REC709
    if a.ndim != 2:
        raise ValueError(f"{name} must be an (H, W) or (H, W, C) image, got shape {a.shape}")
    if a.shape[0] != a.shape[1]:
        raise ValueError(f"{name} must be square (it covers the square pool), got shape {a.shape}")
    if a.shape[0] < 4:
        raise ValueError(f"{name} must be at least 4×4 pixels, got shape {a.shape}")
    bad = ~np.isfinite(a)
    if bad.any():
        raise ValueError(f"{name} must be finite, found {int(bad.sum())} NaN/Inf pixels")
    if (a < 0).any():
        raise ValueError(f"{name} must be non-negative (irradiance), min pixel {a.min():.4g}")
    if a.mean() <= 0:
        raise ValueError(f"{name} must have a positive mean (an all-black image has no caustic)")
    return a


def resample(image: np.ndarray, resolution: int) -> np.ndarray:
    """Anti-aliased resample of a square `(H, H)` image to `(R, R)` (scikit-image).

    Integer down-scaling factors use the exact box average (the caustic maps' convention).
    """
    from skimage.transform import downscale_local_mean, resize

    h = image.shape[0]
    if h == resolution:
        return image
    if h > resolution and h % resolution == 0:
        f = h // resolution
        return downscale_local_mean(image, (f, f))
    return resize(image, (resolution, resolution), order=1, anti_aliasing=h > resolution,
                  mode="edge")


def prepare_target(image, resolution: int | None = None, *, name: str = "target") -> np.ndarray:
    """A target array → `(R, R)` float64 luminance with mean 1.

    **Arguments:** `image`, `(H, H)` or `(H, H, C)` non-negative finite values;
    `resolution`, the map size R (default H).

    **Returns:** `(R, R)`, mean exactly 1.
    """
    a = check_image(name, image)
    r = a.shape[0] if resolution is None else _check_resolution(resolution)
    a = resample(a, r)
    return a / a.mean()


def load_target(path, resolution: int | None = None) -> np.ndarray:
    """Read an image file (`jaxcaustics.read_image`) and `prepare_target` it: `(R, R)`, mean 1."""
    return prepare_target(jc.read_image(os.fspath(path)), resolution, name=f"target {os.fspath(path)!r}")


def _check_resolution(resolution) -> int:
    return check_grid_size("resolution", resolution, minimum=4)


def synthetic_target(
    drops,
    n: int,
    steps: int,
    *,
    water: jc.WaterParams | None = None,
    optics: Optics | None = None,
    resolution: int | None = None,
    dtype=None,
) -> np.ndarray:
    """The caustic that known drops throw: `floor_caustics(simulate(rest_state(n), …).height)`,
    refined as the fits model it (`jaxcaustics.caustics.model_refine`).

    **Arguments:** `drops`, a `jaxcaustics.Drops` schedule (world units) or a `(M, 4)` array
    of rows `(x, z, radius, strength)`; `n` water grid; `steps` updates; `resolution` R;
    `water` default `WaterParams()`, `optics` default `Optics()` (built at call time).

    **Returns:** `(R, R)` relative irradiance (not renormalised).
    """
    import jax.numpy as jnp

    from jaxcaustics.caustics import model_refine

    from .model import caustics

    n = check_grid_size("n", n)
    steps = check_int("steps", steps, minimum=0)
    resolution = n if resolution is None else _check_resolution(resolution)
    water = _check_params(water, "water")
    optics = Optics() if optics is None else optics
    if not isinstance(optics, Optics):
        raise TypeError(f"optics must be an inverse.Optics, got {type(optics).__name__}")
    if not isinstance(drops, jc.Drops):
        t = np.asarray(drops, dtype=np.float64)
        if t.ndim != 2 or t.shape[1] != 4:
            raise ValueError(f"drops must be a Drops or an (M, 4) array, got shape {t.shape}")
        drops = jc.Drops(t[:, :2], t[:, 2], t[:, 3])
    dtype = dtype or jnp.result_type(float)
    state = jc.rest_state(n, dtype)
    h = jc.simulate(state, water, steps, drops=drops).height
    return np.asarray(caustics(h, optics, resolution, refine=model_refine(n)))


def logo_target(resolution: int = 128, *, background: float = 0.3) -> np.ndarray:
    """A logo-like target: a ring and a bar (scikit-image drawing), `(R, R)`, mean 1.

    Drawn at 4× and box-averaged (anti-aliased), on a `background` floor level so that the
    water only has to redistribute part of the light. `background` is a level in `[0, 1]`.
    """
    from skimage.draw import disk, rectangle

    r = _check_resolution(resolution)
    background = float(check_scalar("background", background, ge=0, le=1))
    big = 4 * r
    img = np.zeros((big, big))
    c = big / 2
    rr, cc = disk((c, c), 0.30 * big, shape=img.shape)
    img[rr, cc] = 1.0
    rr, cc = disk((c, c), 0.20 * big, shape=img.shape)
    img[rr, cc] = 0.0
    rr, cc = rectangle((c - 0.04 * big, c - 0.38 * big), (c + 0.04 * big, c + 0.38 * big),
                       shape=img.shape)
    img[rr, cc] = 1.0
    img = resample(img, r) + background
    return img / img.mean()


def saturation_level(target, *, fraction: float = 2e-3, tolerance: float = 1e-3) -> float:
    """The level at which a mean-1 target was clipped (an 8/16-bit image whose brightest
    pixels all sit at its maximum), or `inf` when it was not.

    Clipped when at least `fraction` of the pixels (and 4) lie within `tolerance` (relative)
    of the maximum; a smooth caustic has only a few pixels at its peak."""
    t = np.asarray(target, np.float64)
    top = float(t.max())
    if top <= 1.0:
        return float("inf")
    at_top = int(np.sum(t >= top * (1 - tolerance)))
    return top if at_top >= max(4, fraction * t.size) else float("inf")
