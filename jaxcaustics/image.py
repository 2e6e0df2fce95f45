"""Image files through OpenImageIO: float EXR, 8/16-bit PNG, anything OpenImageIO reads.

Writes are atomic: the image goes to a temporary file beside the target, then is renamed over
it, so a failure never leaves a partial file.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .files import atomic_path, check_output_dir

try:
    import OpenImageIO as oiio
except ImportError as e:  # pragma: no cover - a dependency
    raise ImportError("jaxcaustics needs OpenImageIO (pip install openimageio)") from e

_INTEGER_FORMATS = {8: ("uint8", np.uint8), 16: ("uint16", np.uint16)}
_FLOAT_EXTENSIONS = {".exr", ".hdr", ".tif", ".tiff"}


def read_image(path) -> np.ndarray:
    """Read an image as float32, `(H, W)` for one channel or `(H, W, C)`.

    Integer formats are scaled to `[0, 1]`; float formats (EXR) are returned as stored.
    Raises `ValueError` naming the file if it is missing, unreadable or not an image.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ValueError(f"image file {path!r} does not exist")
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise ValueError(f"cannot read image {path!r}: {oiio.geterror() or 'unsupported format'}")
    try:
        pixels = inp.read_image(format="float")
    finally:
        inp.close()
    if pixels is None:
        raise ValueError(f"cannot read pixels of {path!r}: {oiio.geterror()}")
    pixels = np.asarray(pixels, dtype=np.float32)
    if pixels.ndim == 3 and pixels.shape[2] == 1:
        pixels = pixels[..., 0]
    return pixels


def check_writable(path) -> Path:
    """Raise `ValueError` unless an image can be written at `path` (checked before work)."""
    path = Path(os.fspath(path))
    ext = path.suffix.lower()
    if not ext:
        raise ValueError(f"output path {str(path)!r} needs an extension (.png, .exr, ...)")
    if oiio.ImageOutput.create(str(path)) is None:
        raise ValueError(f"unsupported image format {ext!r} for {str(path)!r}")
    return check_output_dir(path)


def write_image(path, array, *, bits: int = 8) -> None:
    """Write `array` (`(H, W)` or `(H, W, C)`, C ≤ 4) to `path`, format by extension.

    EXR (and TIFF/HDR) store float32 values as given. Integer formats (PNG, …) store
    `clip(array, 0, 1)` quantised to `bits` = 8 or 16. The write is atomic.
    """
    path = check_writable(path)
    data = np.asarray(array)
    if data.ndim == 2:
        data = data[..., None]
    if data.ndim != 3 or not 1 <= data.shape[2] <= 4:
        raise ValueError(f"array must be (H, W) or (H, W, C) with C <= 4, got {np.shape(array)}")
    if data.shape[0] < 1 or data.shape[1] < 1:
        raise ValueError(f"array must be non-empty, got shape {np.shape(array)}")
    if not np.all(np.isfinite(data)):
        raise ValueError("array must be finite to be written as an image")
    ext = path.suffix.lower()
    if ext in _FLOAT_EXTENSIONS:
        type_name, pixels = "float", data.astype(np.float32)
    else:
        if bits not in _INTEGER_FORMATS:
            raise ValueError(f"bits must be 8 or 16 for {ext} files, got {bits}")
        type_name, dtype = _INTEGER_FORMATS[bits]
        scale = np.iinfo(dtype).max
        pixels = np.round(np.clip(data, 0.0, 1.0) * scale).astype(dtype)
    h, w, c = pixels.shape
    spec = oiio.ImageSpec(w, h, c, type_name)
    with atomic_path(path) as tmp:
        out = oiio.ImageOutput.create(tmp)
        if out is None or not out.open(tmp, spec):
            raise OSError(f"cannot open {str(path)!r} for writing: {oiio.geterror()}")
        ok = out.write_image(np.ascontiguousarray(pixels))
        out.close()
        if not ok:
            raise OSError(f"cannot write {str(path)!r}: {oiio.geterror()}")
