"""Image losses and fit metrics.

A residual is what least-squares solvers see; the loss is its mean square:
`loss = mean(residual²)` over the `R²` pixels.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxcaustics._checks import as_float_array, check_bool
from jaxcaustics.metrics import caustic_error as caustic_error  # the library's one definition

PSNR_CAP = 100.0
"""PSNR (dB) reported for an exact match (scikit-image returns inf)."""


def normalise(image: jnp.ndarray) -> jnp.ndarray:
    """`image / mean(image)` (a black image stays black instead of NaN)."""
    m = jnp.mean(image)
    return image / jnp.where(m > 0, m, 1.0)


def _same_shape(image, target):
    image = as_float_array("image", image, finite=False)
    target = as_float_array("target", target, finite=False)
    if image.shape != target.shape:
        raise ValueError(f"image and target must have the same shape (no broadcasting), got "
                         f"{image.shape} and {target.shape}")
    return image, target


def residual(image, target, *, brightness_independent: bool = True) -> jnp.ndarray:
    """Pixel residual `(R²,)` scaled by `1/R` so that `sum(residual²) = mean((a − b)²)`.

    With `brightness_independent` it is `image/mean(image) − target/mean(target)` (Mitsuba 3's
    caustic loss), otherwise `image − target`. `image` and `target` must have the same shape
    (no broadcasting), for example `(R, R)`.
    """
    image, target = _same_shape(image, target)
    if check_bool("brightness_independent", brightness_independent):
        image, target = normalise(image), normalise(target)
    d = (image - target).ravel()
    return d / jnp.sqrt(jnp.asarray(d.size, d.dtype))


def loss(image, target, *, brightness_independent: bool = True) -> jnp.ndarray:
    """Scalar `mean((a − b)²)` (with the brightness-independent normalisation by default)."""
    r = residual(image, target, brightness_independent=brightness_independent)
    return jnp.sum(r * r)


def ssim_psnr(image, target) -> tuple[float, float]:
    """SSIM (scikit-image) and PSNR (dB, capped at `PSNR_CAP`) of `image` against `target`.

    The data range is the target's (at least 1e-6, so a constant target is well defined).
    PSNR is `10·log10(range² / mse)`, scikit-image's formula, computed here: its
    `peak_signal_noise_ratio` module imports `scipy.stats` (~0.5 s of a fit's run).
    """
    from skimage.metrics import structural_similarity  # lazily loads that submodule alone

    image, target = _same_shape(image, target)
    a, b = np.asarray(image, np.float64), np.asarray(target, np.float64)
    if a.ndim != 2:
        raise ValueError(f"image and target must be 2-D (R, R), got shape {a.shape}")
    data_range = max(float(b.max() - b.min()), 1e-6)
    win = min(7, a.shape[0] - (1 - a.shape[0] % 2))
    ssim = float(structural_similarity(b, a, data_range=data_range, win_size=max(win, 3)))
    mse = float(np.mean((a - b) ** 2))
    psnr = PSNR_CAP if mse == 0 else float(10.0 * np.log10(data_range**2 / mse))
    return ssim, min(psnr, PSNR_CAP)


def saturate(image, level) -> jnp.ndarray:
    """`image` clipped the way a saturated target was: at `L` with `L / mean(min(image, L))` ≈
    `level` (one fixed-point step from `L = level`), so that after normalising to mean 1 the
    clipped pixels sit at `level` like the target's. `level = inf` leaves `image` unchanged.

    A PNG keeps `[0, 2]` of the relative irradiance (`jaxcaustics.image.caustics_to_image`):
    the folds of strong drops are cut off there, and a fit must not try to reproduce them."""
    level = jnp.asarray(level, image.dtype)
    on = jnp.isfinite(level)
    safe = jnp.where(on, level, 1.0)  # no inf inside: min's JVP multiplies tangents by masks
    clipped = jnp.minimum(image, safe * jnp.mean(jnp.minimum(image, safe)))
    return jnp.where(on, clipped, image)


def pool(image: jnp.ndarray, factor: int) -> jnp.ndarray:
    """Box average of `(..., R, R)` by an integer `factor` dividing `R`: `(..., R/f, R/f)`."""
    if factor == 1:
        return image
    r = image.shape[-1]
    if r % factor:
        raise ValueError(f"factor must divide the image size {r}, got {factor}")
    s = image.shape[:-2] + (r // factor, factor, r // factor, factor)
    return jnp.mean(image.reshape(s), axis=(-3, -1))


def multiscale_loss(image, target, levels: int = 1) -> jnp.ndarray:
    """Sum over `levels` scales (`R, R/2, R/4, …`, box-averaged) of the brightness-independent
    `loss` (scalar). Coarse levels see where light must go; level 1 is `loss` itself.

    `levels` is static; scales that stop dividing `R` evenly, or fall below 4 pixels, are
    left out. `image`, `target`: `(R, R)`.
    """
    image, target = _same_shape(image, target)
    image, target = normalise(image), normalise(target)
    r, total, f = image.shape[-1], 0.0, 1
    for _ in range(max(int(levels), 1)):
        if r % f or r // f < 4:
            break
        d = pool(image, f) - pool(target, f)
        total = total + jnp.mean(d * d)
        f *= 2
    return total


def multiscale_residual(image, target, levels: int = 1) -> jnp.ndarray:
    """The residual vector of `multiscale_loss`: the scales' pixel differences, each scaled
    by `1/sqrt(pixels)`, concatenated, so that `sum(r²) = multiscale_loss(image, target,
    levels)` (for least-squares solvers)."""
    image, target = _same_shape(image, target)
    image, target = normalise(image), normalise(target)
    r, parts, f = image.shape[-1], [], 1
    for _ in range(max(int(levels), 1)):
        if r % f or r // f < 4:
            break
        d = (pool(image, f) - pool(target, f)).ravel()
        parts.append(d / jnp.sqrt(jnp.asarray(d.size, d.dtype)))
        f *= 2
    return jnp.concatenate(parts)


def flat_grain(image, target, *, window: int = 5, flat: float = 0.02) -> float:
    """Grain of a fitted caustic where the target is flat: the RMS of `image − mean3×3(image)`
    (both normalised to mean 1) over the pixels whose `window × window` neighbourhood of the
    target varies by less than `flat` (standard deviation); NaN without flat pixels.

    Salt-and-pepper noise across a logo's background scores high; a clean fit ~0.
    """
    from scipy.ndimage import uniform_filter

    image, target = _same_shape(image, target)
    a = np.asarray(image, np.float64)
    b = np.asarray(target, np.float64)
    a, b = a / max(a.mean(), 1e-12), b / max(b.mean(), 1e-12)
    mean = uniform_filter(b, window, mode="reflect")
    std = np.sqrt(np.maximum(uniform_filter(b * b, window, mode="reflect") - mean**2, 0.0))
    mask = std < flat
    if not mask.any():
        return float("nan")
    high = a - uniform_filter(a, 3, mode="reflect")
    return float(np.sqrt(np.mean(high[mask] ** 2)))
