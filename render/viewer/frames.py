"""Frame encodings for the page: tone map, JPEG for the live stream, PNG/EXR saves, GIF clips."""

from __future__ import annotations

import io
import os
import tempfile

import numpy as np
from PIL import Image

import jaxcaustics as jc

from ..output import WHITE, display_image


def to_srgb(rgb: np.ndarray) -> np.ndarray:
    """Linear RGB → display sRGB in `[0, 1]`: the renderer's tone map and sRGB encoding
    (`render.output.display_image`), so the page shows what `jaxcaustics render` writes."""
    return display_image(rgb)


_LEVELS = 16384  # linear input levels of the uint8 look-up table over [0, WHITE]
_LUT = np.round(to_srgb(np.arange(_LEVELS, dtype=np.float32) * (WHITE / (_LEVELS - 1))) * 255.0).astype(np.uint8)


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """Linear RGB `(H, W, 3)` → sRGB uint8, what the page shows (a table look-up)."""
    scaled = np.asarray(rgb, np.float32) * np.float32((_LEVELS - 1) / WHITE) + np.float32(0.5)
    index = np.clip(scaled, 0, _LEVELS - 1, out=scaled).astype(np.uint16)
    return _LUT[index]


def jpeg(pixels: np.ndarray, quality: int = 85) -> bytes:
    """uint8 `(H, W, 3)` → JPEG bytes (the live stream)."""
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, "JPEG", quality=quality)
    return buf.getvalue()


def saved_frame(rgb: np.ndarray, fmt: str) -> bytes:
    """The frame as a file: `"png"` (8-bit sRGB, as shown) or `"exr"` (float32 linear RGB),
    written with `jaxcaustics.write_image` (OpenImageIO)."""
    if fmt not in ("png", "exr"):
        raise ValueError(f"format must be 'png' or 'exr', got {fmt!r}")
    data = to_srgb(rgb) if fmt == "png" else np.asarray(rgb, np.float32)
    with tempfile.TemporaryDirectory(prefix="jaxcaustics-view-") as d:
        path = os.path.join(d, f"frame.{fmt}")
        jc.write_image(path, data)
        with open(path, "rb") as f:
            return f.read()


def gif(frames: list[np.ndarray], durations_ms: list[float]) -> bytes:
    """uint8 frames `(H, W, 3)` → an animated GIF (looping) with per-frame durations."""
    if not frames:
        raise ValueError("a recording needs at least one frame")
    images = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    images[0].save(buf, "GIF", save_all=True, append_images=images[1:], loop=0,
                   duration=[max(20, int(round(d))) for d in durations_ms], optimize=False)
    return buf.getvalue()


def decode_target(data: str) -> np.ndarray:
    """A base64 image (PNG/JPEG, optionally a `data:` URL) → float `(H, W)` luminance in
    `[0, 1]`, cropped to the centred square. `ValueError` if it does not decode."""
    import base64
    import binascii

    if data.startswith("data:"):
        data = data.split(",", 1)[-1]
    try:
        raw = base64.b64decode(data, validate=True)
        with Image.open(io.BytesIO(raw)) as im:
            im.load()
            grey = np.asarray(im.convert("L"), np.float64) / 255.0
    except (binascii.Error, OSError, ValueError) as e:
        raise ValueError(f"fit: the image does not decode as PNG/JPEG ({e})") from None
    h, w = grey.shape
    s = min(h, w)
    if s < 8:
        raise ValueError(f"fit: the image must be at least 8×8 pixels, got {w}×{h}")
    top, left = (h - s) // 2, (w - s) // 2
    return grey[top:top + s, left:left + s]


def png_base64(image: np.ndarray) -> str:
    """A greyscale/RGB float image in `[0, 1]` → base64 PNG (8-bit) for the page."""
    import base64

    pixels = np.round(np.clip(np.asarray(image, np.float64), 0, 1) * 255).astype(np.uint8)
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, "PNG")
    return base64.b64encode(buf.getvalue()).decode("ascii")
