"""From linear radiance to what is written: EXR keeps it, 8-bit images get tone mapping + sRGB.

`render_frame` returns linear RGB; nothing else in the pipeline clamps or encodes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

LINEAR_SUFFIXES = (".exr", ".hdr")

WHITE = 4.0
"""The linear radiance that the tone map takes to display white (and everything above)."""


def tone_map(rgb, exposure: float = 1.0) -> np.ndarray:
    """Exposure, then Reinhard's extended operator per channel, `x (1 + x/w²) / (1 + x)`:
    dark values pass almost unchanged, highlights roll off, and radiance `w = WHITE` (and above)
    maps to 1. `(…, 3)` → `[0, 1]`."""
    x = np.maximum(np.asarray(rgb, np.float64) * exposure, 0.0)
    return np.minimum(x * (1.0 + x / WHITE**2) / (1.0 + x), 1.0)


def srgb_encode(linear) -> np.ndarray:
    """The sRGB transfer function of values in `[0, 1]` (IEC 61966-2-1)."""
    c = np.clip(np.asarray(linear, np.float64), 0.0, 1.0)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)


def display_image(rgb, exposure: float = 1.0) -> np.ndarray:
    """Linear radiance `(H, W, 3)` → display-referred sRGB values in `[0, 1]` (float32)."""
    return srgb_encode(tone_map(rgb, exposure)).astype(np.float32)


def image_for(path, rgb, exposure: float = 1.0) -> np.ndarray:
    """What to write at `path`: linear data for EXR/HDR, tone-mapped sRGB otherwise."""
    if Path(path).suffix.lower() in LINEAR_SUFFIXES:
        return np.asarray(rgb, np.float32)
    return display_image(rgb, exposure)
