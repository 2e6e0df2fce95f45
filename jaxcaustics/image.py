"""Image files through OpenImageIO: float EXR, 8/16-bit PNG, anything OpenImageIO reads.

Writes are atomic and verified: the image goes to a temporary file beside the target, is read
back (size, shape and, for lossless formats, every value), and only then renamed over it, so a
failure (a full disk included) never leaves a partial file or replaces a good one. Also: the
conventional mappings of heights and caustic maps to image values, and figures (matplotlib)
saved the same way.
"""

from __future__ import annotations

import io
import os
import tempfile
from pathlib import Path

import numpy as np

from .files import atomic_path, check_output_dir, write_bytes

try:
    import OpenImageIO as oiio
except ImportError as e:  # pragma: no cover - a dependency
    raise ImportError("jaxcaustics needs OpenImageIO (pip install openimageio)") from e

_INTEGER_FORMATS = {8: ("uint8", np.uint8), 16: ("uint16", np.uint16)}
_FLOAT_EXTENSIONS = {".exr", ".hdr", ".tif", ".tiff"}
_LOSSLESS_EXTENSIONS = {".exr", ".png", ".tif", ".tiff"}  # read back value for value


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


def _probe_format(path: Path, channels: int, type_name: str) -> None:
    """Raise `ValueError` unless OpenImageIO can store `channels` of `type_name` as `path`'s
    format (a 1×1 image written to a scratch folder, not beside `path`)."""
    out = oiio.ImageOutput.create(str(path))
    if out is None:
        oiio.geterror()
        raise ValueError(f"unsupported image format {path.suffix.lower()!r} for {str(path)!r}")
    with tempfile.TemporaryDirectory(prefix="jaxcaustics-probe-") as d:
        probe = os.path.join(d, "probe" + path.suffix)
        if not out.open(probe, oiio.ImageSpec(1, 1, channels, type_name)):
            why = out.geterror() or oiio.geterror() or "not supported"
            raise ValueError(f"cannot write a {channels}-channel image as {str(path)!r}: {why}")
        dtype = np.float32 if type_name == "float" else np.dtype(type_name)
        out.write_image(np.zeros((1, 1, channels), dtype))
        out.close()


def check_writable(path, channels: int | None = None, *, bits: int = 8) -> Path:
    """Raise `ValueError` unless an image can be written at `path` (checked before work).

    Checks the extension, that OpenImageIO writes that format (with `channels` channels, when
    given), that the folder exists and is writable, and that `path` is not a folder.
    """
    path = Path(os.fspath(path))
    ext = path.suffix.lower()
    if not ext:
        raise ValueError(f"output path {str(path)!r} needs an extension (.png, .exr, ...)")
    if channels is None:
        if oiio.ImageOutput.create(str(path)) is None:
            oiio.geterror()
            raise ValueError(f"unsupported image format {ext!r} for {str(path)!r}")
    else:
        type_name = "float" if ext in _FLOAT_EXTENSIONS else _INTEGER_FORMATS.get(bits, ("uint8",))[0]
        _probe_format(path, int(channels), type_name)
    return check_output_dir(path)


def _verifier(pixels: np.ndarray, type_name: str, lossless: bool):
    """A check of a written temporary file: its shape, and (lossless formats) its values."""

    def verify(tmp):
        inp = oiio.ImageInput.open(tmp)
        if inp is None:
            raise OSError(f"the written file cannot be read back: {oiio.geterror()}")
        try:
            spec = inp.spec()
            got = (spec.height, spec.width, spec.nchannels)
            if got != pixels.shape:
                raise OSError(f"read back shape {got}, wrote {pixels.shape}")
            data = inp.read_image(format=type_name)
        finally:
            inp.close()
        if data is None:
            raise OSError(f"the written pixels cannot be read back: {oiio.geterror()}")
        data = np.asarray(data).reshape(pixels.shape)
        if lossless and not np.array_equal(data, pixels):
            raise OSError("the pixels read back differ from those written")

    return verify


def write_image(path, array, *, bits: int = 8) -> None:
    """Write `array` (`(H, W)` or `(H, W, C)`, C ≤ 4) to `path`, format by extension.

    EXR (and TIFF/HDR) store float32 values as given. Integer formats (PNG, …) store
    `clip(array, 0, 1)` quantised to `bits` = 8 or 16. The write is atomic and verified: the
    file is read back before it replaces `path`; failures raise `OSError` naming `path`.
    """
    path = Path(os.fspath(path))
    data = np.asarray(array)
    if data.ndim == 2:
        data = data[..., None]
    if data.ndim != 3 or not 1 <= data.shape[2] <= 4:
        raise ValueError(f"array must be (H, W) or (H, W, C) with C <= 4, got {np.shape(array)}")
    if data.shape[0] < 1 or data.shape[1] < 1:
        raise ValueError(f"array must be non-empty, got shape {np.shape(array)}")
    if not np.all(np.isfinite(data)):
        raise ValueError("array must be finite to be written as an image")
    check_writable(path, data.shape[2], bits=bits)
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
    pixels = np.ascontiguousarray(pixels)
    verify = _verifier(pixels, type_name, ext in _LOSSLESS_EXTENSIONS)
    with atomic_path(path, verify) as tmp:
        out = oiio.ImageOutput.create(tmp)
        if out is None or not out.open(tmp, spec):
            why = (out.geterror() if out is not None else "") or oiio.geterror()
            raise OSError(f"cannot open for writing: {why}")
        ok = out.write_image(pixels)
        closed = out.close()
        if not (ok and closed):
            raise OSError(f"OpenImageIO write failed: {out.geterror() or oiio.geterror()}")


def write_figure(path, figure, *, dpi: int | None = None) -> None:
    """Save a matplotlib `figure` to `path` (format by extension) atomically and verified.

    The figure is rendered into memory first, then written with `files.write_bytes`.
    """
    path = Path(os.fspath(path))
    check_output_dir(path)
    ext = path.suffix.lower().lstrip(".")
    if ext not in figure.canvas.get_supported_filetypes():
        raise ValueError(f"unsupported figure format {path.suffix!r} for {str(path)!r}")
    buf = io.BytesIO()
    figure.savefig(buf, format=ext, dpi=dpi)
    write_bytes(path, buf.getvalue())


def heights_to_image(height, path) -> np.ndarray:
    """Heights as image values for `path`: EXR keeps world units; other formats map
    `[-m, m]` to `[0, 1]` with `m = max |h|` (flat water is mid grey)."""
    height = np.asarray(height)
    if Path(os.fspath(path)).suffix.lower() in _FLOAT_EXTENSIONS:
        return height
    m = float(np.max(np.abs(height))) or 1.0
    return 0.5 + 0.5 * height / m


def caustics_to_image(irradiance, path) -> np.ndarray:
    """A caustic map as image values for `path`: EXR keeps relative irradiance; other formats
    show `[0, 2]` as `[0, 1]` (flat water is mid grey)."""
    irradiance = np.asarray(irradiance)
    if Path(os.fspath(path)).suffix.lower() in _FLOAT_EXTENSIONS:
        return irradiance
    return irradiance / 2.0
